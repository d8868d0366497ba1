"""The momentum observer (safety/observer.py), the declared payload and the model_mismatch stop.

Real components only: the Pinocchio model, the MuJoCo twin with a payload and mass error of its
own, the layer's ticks through runtime.tick, the independent violation monitor on the twin's state,
and Rerun recordings read back. The observer is checked against MuJoCo's own account of the torque
the nominal model misses; the layer with it against a hidden payload, a 3x overload and a right
and a wrong declaration, each compared with what happens without it where that is the claim.
"""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from tether.policies.builtin import make_policy
from tether.robots import load
from tether.runtime.fuzz import safe_start_state
from tether.runtime.monitor import ViolationMonitor
from tether.runtime.mujoco_backend import MujocoTwin, Perturbations
from tether.runtime.recording import read_recording
from tether.runtime.tick import Bookkeeping, ControlTick
from tether.safety import SafetyConfig, SafetyLayer
from tether.safety.kernels import FRICTION_SPEED
from tether.safety.observer import MomentumObserver
from tether.tools.cli import main


def tether(*argv: str) -> int:
    return main(list(argv))


def _mujoco_disturbance(twin: MujocoTwin, nominal) -> np.ndarray:  # noqa: ANN001
    """What the nominal model misses at the twin's state, by MuJoCo alone: d = M_n qdd + h_n - tau
    = -((M_twin - M_n) qdd + h_twin - h_n), qdd the twin's acceleration (its passive terms equal)."""
    mujoco.mj_forward(twin.model, twin.data)
    q, dq = twin.twin.state()
    nominal.set_state(q, dq)
    mujoco.mj_forward(nominal.model, nominal.data)
    qacc = twin.data.qacc[twin.twin.dof_adr]
    return -((twin.twin.mass_matrix() - nominal.mass_matrix()) @ qacc + twin.twin.bias() - nominal.bias())


def _observed_run(robot, rate_hz: float, perturbations: Perturbations, observer: MomentumObserver,  # noqa: ANN001
                  extra_torque=None) -> tuple[np.ndarray, ...]:  # noqa: ANN001
    """The twin with ``perturbations`` driven for 2 s by gravity held by the nominal model, a PD toward
    home, a 0.8 Hz sine of 5 % of the torque limit per joint and ``extra_torque(k, dt, phase)`` (the arm
    swings, a payload too), the observer fed every tick: (d, d_hat, bound, envelope) per tick after
    0.2 s (the estimate settled: its time constant is ~5 ms), d by MuJoCo's own account."""
    dt, tau_max = 1.0 / rate_hz, robot.limits.tau_max
    twin = MujocoTwin(robot, control_dt=dt, perturbations=perturbations)
    twin.start()
    nominal = robot.twin(timestep=0.001)
    data = robot.model.createData()
    phase = np.random.default_rng(1).uniform(0, 2 * np.pi, robot.nv)
    sent, rows = None, []
    for k in range(int(2.0 * rate_hz)):
        s = twin.read()
        pin.computeAllTerms(robot.model, data, s.q, s.dq)
        observer.update(data.M, data.nle, s.dq, sent)
        seen = (observer.d_hat.copy(), observer.bound.copy(), observer.envelope.copy())
        pos = robot.joint_positions(s.q)
        sent = (robot.gravity(s.q) - 0.2 * tau_max * (pos - robot.joint_positions(robot.home)) - 0.05 * tau_max * s.dq
                + 0.05 * tau_max * np.sin(2 * np.pi * 0.8 * k * dt + phase))
        if extra_torque is not None:
            sent = sent + extra_torque(k, dt, phase)
        twin.write(sent)
        if k * dt > 0.2:
            rows.append((_mujoco_disturbance(twin, nominal), *seen))
    return tuple(np.array(x) for x in zip(*rows, strict=True))


@pytest.mark.parametrize(("name", "rate_hz", "payload_kg", "mass_scale", "latency"), [
    ("panda", 250.0, 2.0, 1.2, 0), ("panda", 1000.0, 2.0, 0.8, 0), ("ur5", 500.0, 3.0, 1.25, 0),
    ("panda", 500.0, 2.0, 1.1, 1)])
def test_the_estimate_follows_mujocos_own_disturbance(name, rate_hz, payload_kg, mass_scale, latency,
                                                      robot_factory) -> None:
    robot = robot_factory(name)
    # the torque of a period is the one sent latency_ticks before it: the observer is told the delay
    observer = MomentumObserver(robot.nv, 1.0 / rate_hz, 30.0, robot.damping, robot.friction, FRICTION_SPEED,
                                latency_ticks=latency)
    true, est, _, _ = _observed_run(robot, rate_hz, Perturbations(payload_kg=payload_kg, mass_scale=mass_scale,
                                                                  latency_ticks=latency), observer)
    size = np.sqrt((true**2).mean(axis=0))
    error = np.sqrt(((est - true) ** 2).mean(axis=0))
    assert size.max() > 2.0  # the twin really differs (Nm)
    # within 5 % of the disturbance's size (plus 0.05 Nm) on every joint, at a 30 Hz bandwidth
    assert np.all(error <= 0.05 * size + 0.05), (error.round(3), size.round(3))
    # and without it the layer's model would miss all of it: the estimate is not zero by accident
    assert np.all(np.abs(est.mean(axis=0) - true.mean(axis=0)) <= 0.05 * size + 0.05)


@pytest.mark.parametrize(("name", "rate_hz"), [("panda", 250.0), ("panda", 1000.0), ("ur5", 500.0)])
def test_the_bound_covers_the_estimates_error_while_it_is_in_use(name, rate_hz, robot_factory) -> None:
    """d_hat is planned with until the next tick's estimate: its bound must cover |d - d_hat| at the
    end of that period. The arm is driven by sines and torque steps of 10 % of the limit twice a
    second; the ticks it may miss are those of a step (the mass error's share of an acceleration
    that no measurement has seen yet: the envelope's robust part, not the observer's)."""
    robot = robot_factory(name)
    tau_max = robot.limits.tau_max
    observer = MomentumObserver(robot.nv, 1.0 / rate_hz, 30.0, robot.damping, robot.friction, FRICTION_SPEED,
                                bound_floor=0.005 * tau_max)
    true, d_hat, bound, _ = _observed_run(
        robot, rate_hz, Perturbations(payload_kg=2.0, mass_scale=1.2), observer,
        lambda k, dt, phase: 0.1 * tau_max * np.sign(np.sin(2 * np.pi * 2.0 * k * dt + phase)))
    share = np.mean(np.abs(true - d_hat) <= bound, axis=0)
    assert np.all(share >= 0.95), share.round(3)
    assert np.all(np.median(observer.bound) < 0.1 * tau_max)  # a bound, not the whole torque range


@pytest.mark.parametrize(("name", "rate_hz"), [("panda", 250.0), ("panda", 1000.0), ("ur5", 250.0), ("ur5", 1000.0)])
@pytest.mark.parametrize("twin_latency", [0, 1])
def test_a_latency_known_only_to_its_range_leaves_the_envelope_holding_the_disturbance(name, rate_hz, twin_latency,
                                                                                         robot_factory) -> None:
    """The layer's observer is told the declared range (0 to latency_ticks), not the latency: a command
    that flips by +-10 % of the torque limit every tick is then no disturbance it chases, and
    [d_hat - bound - e, d_hat + bound + e] (what the barriers plan with) holds the true d on every tick
    of a twin 20 % heavier than the model (inside the envelope), with the latency 0 or 1; an observer
    told one exact latency on a twin with the other reads the command's change as d and its bound swells."""
    robot = robot_factory(name)
    dt, tau_max = 1.0 / rate_hz, robot.limits.tau_max

    def run(latency: int, least: int) -> tuple[np.ndarray, ...]:
        observer = MomentumObserver(robot.nv, dt, 30.0, robot.damping, robot.friction, FRICTION_SPEED,
                                    latency_ticks=latency, latency_min_ticks=least, floor=0.02 * tau_max,
                                    bound_floor=0.005 * tau_max)
        return _observed_run(robot, rate_hz, Perturbations(mass_scale=1.2, latency_ticks=twin_latency), observer,
                             lambda k, dt, phase: 0.1 * tau_max * (1 if k % 2 else -1))

    true, d_hat, bound, envelope = run(1, 0)
    assert np.all(np.abs(true) <= envelope)  # the twin is inside the envelope: the claim applies
    assert np.all(np.abs(true - d_hat) <= bound + envelope)
    assert np.all(np.median(bound, axis=0) < 0.1 * tau_max)  # the chatter did not become the bound
    wrong_bound = run(1 - twin_latency, 1 - twin_latency)[2]
    assert np.median(wrong_bound, axis=0).max() > 3 * np.median(bound, axis=0).max(), np.median(wrong_bound, axis=0)


def test_the_shipped_policy_on_a_twin_one_tick_late_is_not_stopped() -> None:
    """One tick of latency is inside the declared envelope (latency_ticks 1): the shielded reach policy
    reaches with no stop on such a twin (its observer chased the torque's change and stopped it)."""
    from pathlib import Path

    from tether.policies.artifact import load_artifact
    from tether.policies.deploy import task_config_of
    from tether.policies.evaluation import evaluate_policy
    from tether.policies.tasks import DomainRandomization, TetherEnv

    art = load_artifact(Path(__file__).resolve().parents[1] / "policies" / "pretrained" / "panda-reach")
    cfg = task_config_of(art).replace(shielded=True, randomization=DomainRandomization(latency_ticks=(1, 1)))
    env = TetherEnv(load("panda"), config=cfg)
    result = evaluate_policy(env, art.act, 4, 0)
    env.close()
    assert result["stops_per_episode"] == 0.0 and result["success_rate"] == 1.0, result


def _zero_torque_episodes(robot, rate_hz: float, twin_payload_kg: float, config: SafetyConfig, episodes: int,
                          seconds: float, seed: int = 0) -> tuple[dict[str, int], list[object], list[np.ndarray]]:  # noqa: ANN001
    """The ``zero`` policy (gravity drop) from random safe states on a twin carrying
    ``twin_payload_kg``: (violations the monitor saw, each episode's stop or None, each episode's
    last disturbance estimate)."""
    dt = 1.0 / rate_hz
    rng = np.random.default_rng(seed)
    total: dict[str, int] = {}
    stops, estimates = [], []
    for ep in range(episodes):
        twin = MujocoTwin(robot, control_dt=dt, perturbations=Perturbations(payload_kg=twin_payload_kg), seed=ep)
        twin.start()
        layer = SafetyLayer(robot, config, dt=dt)
        q0, dq0 = safe_start_state(robot, layer, rng)
        twin.reset_state(q0, dq0)
        monitor = ViolationMonitor.for_layer(layer)
        tick = ControlTick(twin, make_policy("zero", robot, rate_hz, 0), layer)
        book = Bookkeeping([], monitor=monitor, twin=twin.twin)
        book.watch(tick)
        for k in range(int(seconds * rate_hz)):
            tick.run(k, k * dt)
            book.check(tick, k)
        for kind, n in monitor.as_dict().items():
            total[kind] = total.get(kind, 0) + n
        stops.append(layer.stop_state)
        estimates.append(layer.disturbance_hat.copy())
    return total, stops, estimates


@pytest.mark.parametrize(("name", "rate_hz", "hidden_kg"), [
    ("panda", 250.0, 2.0), ("panda", 500.0, 2.0), ("panda", 1000.0, 2.0), ("ur5", 250.0, 3.0), ("z1", 250.0, 1.2)])
def test_a_hidden_payload_is_held_under_zero_torque_by_the_observer(name, rate_hz, hidden_kg, robot_factory) -> None:
    robot = robot_factory(name)
    violations, stops, _ = _zero_torque_episodes(robot, rate_hz, hidden_kg, SafetyConfig(), episodes=6, seconds=0.6)
    assert sum(violations.values()) == 0, violations
    # inside the rated payload: no model_mismatch (the envelope covers it), the observer just plans with it
    assert not [s for s in stops if s is not None and s.cause == "model_mismatch"]


def test_without_the_observer_the_same_hidden_payload_breaks_the_limits(panda) -> None:
    """The comparison: the same episodes as the panda 500 Hz case above, the observer off."""
    on, _, _ = _zero_torque_episodes(panda, 500.0, 2.0, SafetyConfig(), episodes=4, seconds=0.6)
    off, _, _ = _zero_torque_episodes(panda, 500.0, 2.0, SafetyConfig(observer_bandwidth_hz=0), episodes=4,
                                      seconds=0.6)
    assert sum(on.values()) == 0
    assert off["position"] > 0, off  # the declared envelope's robust barriers alone do not hold it


def test_a_correct_declaration_is_no_stop_and_no_violation(panda) -> None:
    declared = SafetyConfig(payload_kg=2.0)
    violations, stops, estimates = _zero_torque_episodes(panda, 500.0, 2.0, declared, episodes=4, seconds=0.6)
    assert sum(violations.values()) == 0 and stops == [None] * 4
    # the model carries the payload: what the observer still sees is small next to the payload's torque
    _, _, hidden = _zero_torque_episodes(panda, 500.0, 2.0, SafetyConfig(), episodes=4, seconds=0.6)
    assert max(np.abs(e).max() for e in estimates) < 0.2 * max(np.abs(e).max() for e in hidden)


def test_a_wrong_declaration_is_a_model_mismatch(panda) -> None:
    # declared 3 kg, the twin carries none: 3 kg less than declared, beyond the 25 % a declaration may be off
    violations, stops, _ = _zero_torque_episodes(panda, 500.0, 0.0, SafetyConfig(payload_kg=3.0), episodes=2,
                                                 seconds=0.4)
    assert [s.cause for s in stops] == ["model_mismatch"] * 2
    assert sum(violations.values()) == 0


def test_three_times_the_rated_payload_stops_as_model_mismatch_naming_the_joint(tmp_path, capsys) -> None:
    rated = load("panda").config.payload_kg
    assert rated == 3.0  # the Franka data sheet's
    log = tmp_path / "overload.rrd"
    code = tether("deploy", "--robot", "panda", "--policy", "zero", "--twin-payload", str(3 * rated), "--rate", "500",
                  "--duration", "0.6", "--log", str(log), "--json")
    run = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0 and not any(run["violations"].values())
    first = run["stops"][0]
    assert first["category"] == SafetyConfig().stop_category["model_mismatch"]
    reason = first["reason"]
    assert reason.startswith("model_mismatch: panda_joint") and " Nm, " in reason
    assert "% of the declared envelope" in reason
    share = float(reason.split(" Nm, ")[1].split("%")[0])
    assert share > 100 * (1 + SafetyConfig().mismatch_margin)
    assert first["tick"] < 0.2 * 500  # within 0.2 s of the start
    # recorded like every stop: the event carries its cause and reason
    stops = read_recording(log).stops
    assert stops and stops[0].cause == "model_mismatch" and stops[0].reason == reason


def test_the_same_overload_without_its_check_is_not_stopped(panda) -> None:
    """What makes the stop: the observer's estimate against the envelope (a layer without the
    observer carries on with a model it should no longer trust)."""
    _, stops, _ = _zero_torque_episodes(panda, 500.0, 9.0, SafetyConfig(observer_bandwidth_hz=0), episodes=2,
                                        seconds=0.2)
    assert not [s for s in stops if s is not None and s.cause == "model_mismatch"]
    _, stops, _ = _zero_torque_episodes(panda, 500.0, 9.0, SafetyConfig(), episodes=2, seconds=0.2)
    assert [s.cause for s in stops] == ["model_mismatch"] * 2


def test_a_declared_payload_is_the_twins_exactly(panda) -> None:
    carried = panda.with_payload(2.0)
    twin = MujocoTwin(panda, control_dt=0.002, perturbations=Perturbations(payload_kg=2.0))
    twin.start()
    rng = np.random.default_rng(3)
    for _ in range(3):
        q, dq = panda.random_configuration(rng), rng.normal(size=panda.nv)
        twin.twin.set_state(q, dq)
        mujoco.mj_forward(twin.model, twin.data)
        np.testing.assert_allclose(carried.nonlinear_effects(q, dq), twin.twin.bias(), atol=1e-9)
        np.testing.assert_allclose(carried.mass_matrix(q), twin.twin.mass_matrix(), atol=1e-9)
    assert panda.declared_payload_kg == 0.0 and np.abs(panda.gravity(q) - carried.gravity(q)).max() > 1.0


def test_a_declared_centre_of_mass_moves_the_payloads_gravity(panda) -> None:
    com = (0.02, -0.03, 0.08)  # m, end-effector frame
    q = panda.home
    extra = panda.with_payload(1.5, com).gravity(q) - panda.gravity(q)
    # the torque of 1.5 kg at that point, by the point's own Jacobian
    model, data = panda.model, panda.model.createData()
    pin.framesForwardKinematics(model, data, q)
    frame = model.frames[panda.ee_frame_id]
    point = frame.placement * pin.SE3(np.eye(3), np.array(com))
    probe = pin.Frame("probe", frame.parentJoint, frame.parentFrame, point, pin.FrameType.OP_FRAME)
    m2 = pin.Model(model)
    fid = m2.addFrame(probe)
    d2 = m2.createData()
    J = pin.computeFrameJacobian(m2, d2, q, fid, pin.LOCAL_WORLD_ALIGNED)[:3]
    np.testing.assert_allclose(extra, -J.T @ (1.5 * m2.gravity.linear), atol=1e-9)


@pytest.mark.parametrize(("toml", "message"), [
    ("payload_kg = -1.0", "'safety.payload_kg' in s.toml: -1.0 must be a non-negative finite number"),
    ("payload_kg = 1.0\npayload_com = [0.0, nan, 0.0]", "'safety.payload_com' in s.toml: (0.0, nan, 0.0) must be 3"),
    ("payload_com = [0.0, 0.1]", "'safety.payload_com' in s.toml"),
    ("payload_kgs = 1.0", "'safety.payload_kgs' in s.toml: unknown key"),
    ("payload_kg = 4.0", "--payload 4 kg exceeds panda's rated payload 3 kg"),
    ("mismatch_ticks = 0", "'safety.mismatch_ticks' in s.toml"),
    ("observer_bandwidth_hz = -5.0", "'safety.observer_bandwidth_hz' in s.toml: -5.0 must be a non-negative"),
])
def test_a_bad_payload_or_observer_setting_is_one_line_and_exit_2(toml, message, tmp_path, monkeypatch,
                                                                  capsys) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "s.toml").write_text(f"[safety]\n{toml}\n")
    code = tether("deploy", "--robot", "panda", "--policy", "zero", "--duration", "0.1", "--safety-config", "s.toml")
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and message in err and "Traceback" not in err, err
    assert not (tmp_path / "runs").exists()  # nothing recorded


def test_the_layer_refuses_a_declaration_above_the_rated_payload(panda) -> None:
    from tether.robots.errors import ConfigError

    with pytest.raises(ConfigError, match="safety.payload_kg"):
        SafetyLayer(panda, SafetyConfig(payload_kg=3.5), dt=0.002)


def test_the_twin_carries_the_declared_payload_unless_told_otherwise(tmp_path, capsys) -> None:
    for extra, twin_kg in ((("--payload", "1.5"), 1.5), (("--payload", "1.5", "--twin-payload", "0.5"), 0.5)):
        log = tmp_path / f"p{twin_kg}.rrd"
        assert tether("deploy", "--robot", "panda", "--policy", "hold", "--duration", "0.2", "--log", str(log),
                      "--json", *extra) == 0
        capsys.readouterr()
        assert read_recording(log).info["perturbations"] == {"payload_kg": twin_kg}
