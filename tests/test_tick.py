"""One tick for every caller: the loop, the gymnasium env and the attack campaign write what the same
:class:`~tether.runtime.tick.ControlTick` computes (real Pinocchio model, real MuJoCo twin)."""

from __future__ import annotations

import numpy as np
import pytest

from tether.policies.builtin import make_policy
from tether.policies.tasks import TetherEnv
from tether.runtime import recorder, tick
from tether.runtime.loop import ControlLoop, make_recorder_stages
from tether.runtime.mujoco_backend import MujocoTwin
from tether.runtime.policy import Observation, Policy
from tether.safety import SafetyLayer

TICKS = 120


class WrittenTwin(MujocoTwin):
    """The twin, keeping every torque written to it."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.written: list[np.ndarray] = []

    def write(self, tau, brake=False):
        self.written.append(np.array(tau, dtype=float))
        return super().write(tau, brake=brake)


class ActionReplay(Policy):
    """Tick k's action of a fixed sequence through an env's action adapter (the env's own policy)."""

    def __init__(self, env: TetherEnv, actions: np.ndarray) -> None:
        self.model, self.actions = env.model, actions

    def act(self, obs: Observation) -> np.ndarray:
        return self.model.torque(self.actions[obs.tick], obs.q, obs.dq)


@pytest.mark.parametrize("action_mode", ["gravity_residual", "torque"])
def test_the_shielded_env_and_the_loop_write_the_same_torques(panda, action_mode) -> None:
    """Shielded training is deployment: the same actions from the same state give the same safe
    torques, bit for bit, whether the env's step or the control loop runs the tick."""
    env = TetherEnv(panda, "reach", action_mode=action_mode, shielded=True, residual_scale=1.0)
    actions = np.random.default_rng(4).uniform(-1.0, 1.0, (TICKS, panda.nv))
    env.reset(seed=1, options={"q0": panda.home})
    env_tau, modes = [], []
    for a in actions:
        _, _, terminated, truncated, info = env.step(a)
        env_tau.append(info["tau"])
        modes.append(info["safety_mode"])
        if terminated or truncated:
            break
    cfg = env.config
    twin = WrittenTwin(panda, physics_dt=cfg.physics_dt, q0=panda.home)
    layer = SafetyLayer(panda, env.safety_config, dt=cfg.control_dt)
    ControlLoop(twin, ActionReplay(env, actions), layer, cfg.control_hz, handle_signals=False).run(ticks=len(env_tau))
    assert "filtered" in modes  # the shield acted: the comparison covers its QP, not only pass-through
    np.testing.assert_array_equal(np.array(twin.written), np.array(env_tau))


def test_an_unshielded_env_writes_the_adapters_torque(panda) -> None:
    env = TetherEnv(panda, "reach", action_mode="torque")
    env.reset(seed=2)
    a = np.full(panda.nv, 0.5)
    _, _, _, _, info = env.step(a)
    np.testing.assert_array_equal(info["tau"], 0.5 * env.model.tau_max)
    np.testing.assert_array_equal(info["tau"], env.backend.applied_torque)


def test_a_policy_error_in_the_tick_is_the_invalid_command_stop_with_the_last_good_command(panda) -> None:
    """The tick's own guard, outside any loop: a raising policy stops the robot; the layer filters
    the last good command (as the loop and the env see it)."""

    class RaisesAtTwo(Policy):
        def __init__(self) -> None:
            self.hold = make_policy("hold", panda, 500.0)

        def act(self, obs: Observation) -> np.ndarray:
            if obs.tick == 2:
                raise RuntimeError("boom")
            return self.hold.act(obs)

    backend = MujocoTwin(panda, control_dt=1.0 / 500.0)
    backend.start()
    layer = SafetyLayer(panda, dt=1.0 / 500.0)
    t = tick.ControlTick(backend, RaisesAtTwo(), layer)
    for k in range(3):
        cmd = t.run(k, k / 500.0)
    assert t.policy_errors == 1 and layer.stop_state.cause == "invalid_command"
    assert [e[0] for e in t.events] == ["policy"] and "boom" in t.events[0][2]
    assert t.tau_cmd is t.last_good is t.tau_cmd_valid
    assert cmd.report.mode in ("stopping", "stopped")
    assert t.stamps == sorted(t.stamps)  # the stages ran in their order


def test_stage_names_and_order_are_the_ticks() -> None:
    assert tick.CONTROL_STAGES == ("read", "policy", "safety", "write")
    assert recorder.STAGES is tick.STAGES
    assert tuple(make_recorder_stages(True)) == tick.stages(True) == (*tick.STAGES, "monitor")


def test_the_campaign_runs_the_loops_tick_and_its_attacks_are_one_registry(panda) -> None:
    from tether.runtime import fuzz

    assert tuple(fuzz._ATTACK_COMMANDS) == fuzz.ATTACKS  # adding one is one registered method
    res = fuzz.run_campaign(panda, "limits", ticks=200, rate_hz=500.0, seed=1)
    assert res.total_violations == 0 and res.interventions > 0
