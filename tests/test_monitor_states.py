"""The monitor's check of the twin's kept substep states (ViolationMonitor.check_states, after the
write) gives the verdicts of checking each state on its own with the plain formulas: counts, margins
and the first violation's joint, over random and limit-breaking states of a real twin."""

from __future__ import annotations

import numpy as np
import pytest

from tether.runtime.monitor import ViolationMonitor
from tether.runtime.mujoco_backend import MujocoTwin, SubstepStates
from tether.safety import SafetyLayer


def _reference(mon: ViolationMonitor, rows: list[tuple[np.ndarray, np.ndarray]]) -> tuple[int, int, float, float]:
    """Each state on its own: positions outside [q_min, q_max] by more than the tolerance, speeds over
    v_max by more than its tolerance; the smallest margins."""
    bad_p = bad_v = 0
    min_p = min_v = np.inf
    for pos, vel in rows:
        inside = np.minimum(pos - mon.q_min, mon.q_max - pos).min()
        vf = np.min(1.0 - np.abs(vel) / mon.v_max)
        bad_p += inside < -mon.position_tolerance
        bad_v += vf < -mon.velocity_tolerance
        min_p, min_v = min(min_p, inside), min(min_v, vf)
    return bad_p, bad_v, float(min_p), float(min_v)


@pytest.mark.parametrize("robot_name", ["panda", "ur5"])
def test_kept_states_are_checked_as_each_state_alone(robot_factory, robot_name: str) -> None:
    robot = robot_factory(robot_name)
    layer = SafetyLayer(robot, dt=0.002)
    backend = MujocoTwin(robot, control_dt=0.002)
    backend.start()
    twin = backend.twin
    rng = np.random.default_rng(0)
    lo, hi = layer.q_min, layer.q_max
    span = hi - lo
    batched, single = ViolationMonitor.for_layer(layer), ViolationMonitor.for_layer(layer)
    kept = SubstepStates(twin, capacity=2)  # grows past its capacity as an overrun's periods do
    rows = []
    for k in range(60):
        kept.clear()
        for _ in range(int(rng.integers(1, 6))):
            # mostly inside, some past a limit by up to 10 % of the range, some too fast
            pos = rng.uniform(lo - 0.1 * span * (rng.random() < 0.3), hi + 0.1 * span * (rng.random() < 0.3))
            vel = rng.uniform(-1.2, 1.2, robot.nv) * layer.v_max * (1.5 if rng.random() < 0.3 else 0.9)
            twin.data.qpos[twin.qpos_adr] = pos
            twin.data.qvel[twin.dof_adr] = vel
            kept.keep()
            single.check_state(twin, k)
            rows.append((pos.copy(), vel.copy()))
        batched.check_states(kept, k)
    bad_p, bad_v, min_p, min_v = _reference(batched, rows)
    assert bad_p > 0 and bad_v > 0  # the campaign did break both limits
    for mon in (batched, single):
        assert mon.counts["position"] == bad_p and mon.counts["velocity"] == bad_v
        assert mon.margins.position_rad == min_p and mon.margins.velocity_fraction == min_v
    assert batched.first["position"] == single.first["position"]
    assert batched.first["velocity"] == single.first["velocity"]


def test_command_checks_name_the_joint_and_the_step(panda) -> None:
    layer = SafetyLayer(panda, dt=0.001)
    mon = ViolationMonitor.for_layer(layer)
    tau = np.zeros(panda.nv)
    mon.check_command(tau, 0)
    over = tau.copy()
    over[3] = layer.tau_max[3] * 1.01  # over tau_max and, from zero, over the rate bound
    mon.check_command(over, 1)
    assert mon.counts["torque"] == 1 and mon.counts["torque_rate"] == 1
    assert mon.first["torque"].startswith(f"tick 1: {panda.joint_names[3]}")
    assert mon.first["torque_rate"].startswith(f"tick 1: {panda.joint_names[3]} step {over[3]:.4f} Nm")
    assert mon.margins.torque_fraction == pytest.approx(-0.01)
    mon.check_command(np.full(panda.nv, np.nan), 2)
    assert mon.counts["non_finite"] == 1
    mon.check_command(tau, 3, powered=False)  # the motor off: no rate reference afterwards
    mon.check_command(over, 4)
    assert mon.counts["torque_rate"] == 1 and mon.counts["torque"] == 2
