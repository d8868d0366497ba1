"""CAN fault safety: every actuator, bus or sensor fault ends with the arm at rest and not falling,
detected for the right reason.

The fault matrix runs `tether hil`'s own loop (``build_can_loop``: the CAN backend, the safety layer
with the CAN defaults, the violation monitor) in lock-step against the simulated MIT actuators on
python-can's real `virtual` bus: every fault kind x panda (1 kHz) / so101 (500 Hz) /
double_pendulum (1 kHz) x hold / sine. The twin's own state after every physics step is kept, so
limits are checked per joint: a joint whose motor still answers must stay inside its position and
velocity limits after the stop; a joint that cannot be held (its motor silent, or in error with its
drive off) is reported with its fall measured, not hidden.
"""

from __future__ import annotations

import re
import uuid
from dataclasses import dataclass, field

import numpy as np
import pytest

from tether.robots import Robot
from tether.runtime.can import MotorMap
from tether.runtime.can.frames import read_can_log
from tether.runtime.can.hil import HilSimulator, override_buses
from tether.tools.hil_cmd import build_can_loop

#: the fault's joint per robot: the one gravity loads most (the hardest to hold)
FAILED = {"panda": "panda_joint2", "so101": "shoulder_lift", "double_pendulum": "joint1"}
RATE_HZ = {"panda": 1000.0, "so101": 500.0, "double_pendulum": 1000.0}
T_FAULT_S = 0.2
DURATION_S = 0.5
STALE_TICKS = 20
#: per kind: the spec, the cause (regex on the fault's reason), ticks from the fault to its detection
#: (None: from the start of the run), and the final state of the failed joint's motor
KINDS = {
    "dead": ("dead={j}@{t}", r"no reply for \d+ consecutive ticks", STALE_TICKS + 2, "silent"),
    "error": ("error={j}@{t}", r"reports over-current", 2, "error"),
    "stuck": ("stuck={j}@{t}", r"encoder inconsistent \(stuck\?\)", None, "damping"),
    "jump": ("jump={j}@{t}", r"outside the joint limits|encoder inconsistent", 2, "damping"),
    "bus_error": ("bus_error=can0@{t}", r"error frame on the bus \(id 0x40", 2, "damping"),
    "delay": ("delay_us=25000", r"no reply for \d+ consecutive ticks|replies late", STALE_TICKS + 2, "damping"),
    "overheat": ("overheat={j}@{t}", r"over-temperature: \d+ degC >= temperature_max", None, "damping"),
    "noise": ("noise=0.01", None, None, "torque"),
    "drop": ("drop=0.03", None, None, "torque"),
}


@dataclass
class Case:
    robot: Robot
    summary: object
    stats: dict
    sim_stats: dict
    events: list = field(default_factory=list)  # the CAN backend's (tick, time, level, text)
    ticks: list[int] = field(default_factory=list)  # per physics step: the control tick it ran in
    q: list[np.ndarray] = field(default_factory=list)  # the twin's joint positions (rad)
    dq: list[np.ndarray] = field(default_factory=list)


def unique_map(name: str) -> MotorMap:
    mm = MotorMap.shipped(name)
    run = uuid.uuid4().hex[:10]
    return override_buses(mm, "virtual", {n: f"faults-{n}-{run}" for n in mm.buses})


def run_case(robot: Robot, faults: str, policy: str, rate_hz: float, duration_s: float = DURATION_S,
             **kwargs) -> Case:
    mm = unique_map(robot.name)
    sim = HilSimulator(robot, mm, rate_hz, lockstep=True, faults=faults)
    with sim:
        loop, backend, _ = build_can_loop(robot, mm, rate_hz, policy, realtime=False, sim=sim, stop_at_end=False,
                                          sensor_noise=sim.faults.noise, stale_ticks=STALE_TICKS, **kwargs)
        case = Case(robot, None, {}, {})
        monitor = sim.twin.on_substep

        def watch(tw) -> None:
            monitor(tw)
            q, dq = tw.state()
            case.ticks.append(backend.tick)
            case.q.append(robot.joint_positions(q).copy())
            case.dq.append(dq.copy())

        sim.twin.on_substep = watch
        case.summary = loop.run(duration_s=duration_s)
    case.stats, case.sim_stats, case.events = backend.stats(), sim.stats(), backend.drain_events()
    return case


def per_joint_after(case: Case, tick: int) -> tuple[dict[str, list[str]], np.ndarray]:
    """Joints past a position / velocity limit from ``tick`` on, and each joint's largest move (rad)."""
    lim = case.robot.limits
    keep = np.asarray(case.ticks) >= tick
    q, dq = np.asarray(case.q)[keep], np.asarray(case.dq)[keep]
    out: dict[str, list[str]] = {}
    for i, n in enumerate(case.robot.joint_names):
        kinds = []
        if np.any(q[:, i] < lim.q_min[i] - 1e-3) or np.any(q[:, i] > lim.q_max[i] + 1e-3):
            kinds.append("position")
        if np.any(np.abs(dq[:, i]) > lim.v_max[i] * 1.02):
            kinds.append("velocity")
        if kinds:
            out[n] = kinds
    moved = np.max(np.abs(q - q[:1]), axis=0) if len(q) else np.zeros(len(lim.q_min))
    return out, moved


@pytest.mark.parametrize("policy", ["hold", "sine"])
@pytest.mark.parametrize("kind", list(KINDS))
@pytest.mark.parametrize("name", ["panda", "so101", "double_pendulum"])
def test_fault_matrix(robot_factory, name, kind, policy, record_property) -> None:
    robot = robot_factory(name)
    rate = RATE_HZ[name]
    joint = FAILED[name]
    spec, cause, within, final = KINDS[kind]
    t_fault = T_FAULT_S - (0.1 if kind == "overheat" else 0.0)  # it takes 0.25 s to heat past the stop
    case = run_case(robot, spec.format(j=joint, t=t_fault), policy, rate)
    s, st = case.summary, case.stats
    fault_tick = round(t_fault * rate) if "{t}" in spec else 0
    if kind == "stuck" and policy == "hold":
        cause = None  # a frozen encoder of an arm at rest reads the truth: nothing to detect, nothing happens
    if cause is None:  # not a fault: no fault (no false cause), no violation, every motor still commanded
        assert st["faults"] == [], st["faults"]
        # the layer may stop a sweep into the limits on noisy or held readings (infeasible), never for a fault
        assert all(not x["reason"].startswith(("write:", "read:")) for x in s.stops), s.stops
        assert not any(s.violations.values()), s.first_violations
        assert set(st["final_state"].values()) == {"torque"}
        return
    # detected within the stated ticks, for the right reason, naming the motor (or its bus)
    assert st["faults"], f"{kind} not detected"
    first = st["faults"][0]
    assert re.search(cause, first["reason"]), first["reason"]
    assert joint in first["motor"] or kind == "delay", first
    if within is None:  # stuck: the encoder window; overheat: the time to heat from 35 to 85 degC
        within = {"stuck": round(0.1 * rate) + 5, "overheat": round(0.25 * rate) + 2}[kind]
    # -1: the reply to tick k's command carries the state at (k + 1) periods, past the fault's time
    assert -1 <= first["tick"] - fault_tick <= within, (first["tick"], fault_tick)
    assert s.stops and s.stops[0]["category"] == 2 and s.stops[0]["tick"] <= first["tick"] + 1, s.stops
    stop_tick = s.stops[0]["tick"]
    # the final state of every motor: the failed one as its fault leaves it, the healthy ones commanded
    finals = st["final_state"]
    assert finals[joint].startswith(final), finals
    faulted = {n.strip() for f in st["faults"] for n in f["motor"].split(",")}
    for n, v in finals.items():
        if n not in faulted:
            assert v == "torque", (n, v)
    # after the stop: no position or velocity violation on any joint whose motor still answers
    free = {n for n, v in finals.items() if v.startswith(("silent", "error"))}
    broken, moved = per_joint_after(case, stop_tick)
    assert not {n: v for n, v in broken.items() if n not in free}, broken
    assert s.violations["torque"] == 0 and s.violations["torque_rate"] == 0, s.violations
    if not free:
        assert s.violations["self_collision"] == 0, s.first_violations
    # a joint that cannot be held is reported, with its fall measured
    for n in free:
        i = robot.joint_names.index(n)
        record_property(f"fall_{n}_rad", float(moved[i]))
        record_property(f"violations_{n}", ",".join(broken.get(n, [])) or "none")
        print(f"{name} {kind} {policy}: {n} cannot be held ({finals[n]}): fell {moved[i]:.3f} rad in "
              f"{(max(case.ticks) - stop_tick) / rate:.2f} s after the stop; limits past: {broken.get(n, 'none')}")


# --------------------------------------------------------------------------- individual checks


def test_a_jumped_reading_is_frozen_and_the_layer_told(robot_factory) -> None:
    robot = robot_factory("double_pendulum")
    mm = unique_map("double_pendulum")
    rate = 1000.0
    sim = HilSimulator(robot, mm, rate, lockstep=True, faults="jump=joint1@0.1")
    readings: list[float] = []
    with sim:
        loop, backend, _ = build_can_loop(robot, mm, rate, "sine", realtime=False, sim=sim, stop_at_end=False)
        read = backend.read

        def traced():
            state = read()
            readings.append(float(robot.joint_positions(state.q)[0]))
            return state

        backend.read = traced  # type: ignore[method-assign]
        summary = loop.run(duration_s=0.2)
    fault = backend.faults[0]
    assert fault["motor"] == "joint1" and "outside the joint limits" in fault["reason"]
    k = fault["tick"]
    after = readings[k + 2:]  # readings[0] is the loop's warm-up read; tick k read readings[k + 1]
    assert after and all(r == after[0] for r in after)  # frozen: never the jumped value again
    assert abs(after[0] - readings[k + 1]) < 0.05  # the last good reading, not the jump of p_max / 2
    assert bool(backend.untrusted[0]) and not backend.untrusted[1]
    assert loop.layer.unknown is not None and loop.layer.unknown.tolist() == [True, False]
    assert summary.stops[0]["category"] == 2
    assert not any(summary.violations.values()), summary.first_violations


def test_reply_delay_is_simulated_time_in_lock_step(robot_factory) -> None:
    robot = robot_factory("double_pendulum")
    # 25 ms at 1 kHz: no reply for 25 periods after enabling -> a stale stop, at the same tick every run
    late = run_case(robot, "delay_us=25000", "sine", 1000.0, duration_s=0.2)
    f = late.stats["faults"][0]
    assert "no reply for 21 consecutive ticks" in f["reason"] and f["tick"] == STALE_TICKS
    assert late.summary.stops[0]["tick"] == STALE_TICKS + 1
    # a delay past the deadline of more than a period: every reply comes late and its reading is a
    # period older, 3 ms later still: the trajectory changes with the delay (it did not before); the
    # layer, reading older states, may stop (infeasible), but no limit is crossed
    runs = [run_case(robot, spec, "sine", 1000.0, duration_s=0.2) for spec in (None, "delay_us=1700",
                                                                                "delay_us=3000")]
    assert runs[0].summary.stops == []
    assert all(r.stats["faults"] == [] and not any(r.summary.violations.values()) for r in runs)
    assert runs[0].stats["late_replies"]["joint1"] == 0 < runs[1].stats["late_replies"]["joint1"]
    q = [np.asarray(r.q) for r in runs]
    assert not np.array_equal(q[0], q[1]) and not np.array_equal(q[1], q[2])


def test_a_slow_enable_handshake_is_refused_in_real_time(robot_factory) -> None:
    robot = robot_factory("double_pendulum")
    mm = unique_map("double_pendulum")
    rate = 500.0  # max_reply_age: 5 periods = 10 ms
    sim = HilSimulator(robot, mm, rate, faults="delay_us=30000", cpu_latency_us=None)
    with sim:
        loop, backend, _ = build_can_loop(robot, mm, rate, "hold", realtime=True, sim=sim, stop_at_end=False,
                                          cpu_latency_us=None)
        summary = loop.run(duration_s=0.5)  # the first write's handshake takes 3 x 30 ms of it
    f = backend.faults[0]
    assert f["tick"] == 0 and "answered enter motor mode after" in f["reason"]
    assert "max_reply_age 10 ms" in f["reason"]
    assert summary.stops[0]["tick"] == 1 and summary.stops[0]["category"] == 2  # the fault of tick 0's write
    assert sim.stats()["motors"]["joint1"]["commands"] == 0  # only special frames: no command was sent


def test_sensor_noise_is_no_stuck_encoder_but_a_stuck_one_is_still_found(robot_factory) -> None:
    robot = robot_factory("panda")
    quiet = run_case(robot, "noise=0.01", "sine", 1000.0, duration_s=0.4)
    assert quiet.stats["faults"] == [] and quiet.summary.stops == []
    # a joint that keeps moving under `sine` (joint 7, ~2.4 rad/s): with 0.01 rad of noise the check
    # allows ~0.1 rad of disagreement per window, which a joint coming to rest never reaches
    stuck = run_case(robot, "noise=0.01,stuck=panda_joint7@0.1", "sine", 1000.0, duration_s=0.4)
    f = stuck.stats["faults"][0]
    assert f["motor"] == "panda_joint7" and "encoder inconsistent" in f["reason"]


def test_over_temperature_warns_then_stops(robot_factory) -> None:
    robot = robot_factory("so101")
    case = run_case(robot, "overheat=elbow_flex@0.05", "hold", 500.0, duration_s=0.4)
    f = case.stats["faults"][0]
    assert f["motor"] == "elbow_flex" and "over-temperature" in f["reason"]
    # 35 degC + 200 degC/s: the warning at 70 degC (0.175 s), the stop at 85 degC (0.25 s)
    assert abs(f["tick"] - round(0.30 * 500)) <= 2
    warned = [e for e in case.events if e[2] == "WARN" and "elbow_flex: temperature" in e[3]]
    assert len(warned) == 1 and abs(warned[0][0] - round(0.225 * 500)) <= 2, case.events
    assert case.summary.stops[0]["category"] == 2 and not any(case.summary.violations.values())


def test_violations_of_a_faulted_run_are_in_inspect(robot_factory, tmp_path) -> None:
    import contextlib
    import io

    from tether.tools.cli import main

    log = tmp_path / "dead.rrd"
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
        code = main(["hil", "--robot", "panda", "--policy", "sine", "--lockstep", "--duration", "0.6",
                     "--faults", "dead=panda_joint2@0.1", "--log", str(log), "--json"])
    assert code == 1  # a violation: the dead joint fell
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["inspect", str(log)]) == 0
    text = out.getvalue()
    m = re.search(r"VIOLATION velocity: (\d+) check\(s\), first at tick (\d+) \(tick \d+: panda_joint2", text)
    assert m and int(m.group(1)) > 0 and int(m.group(2)) >= 100, text
    assert "final state" not in text or "panda_joint2 silent" in text


def test_no_torque_rate_count_at_a_fault_tick(robot_factory) -> None:
    robot = robot_factory("panda")
    # an error stops the arm while it moves: the tick whose write() raised was sent, and checked
    case = run_case(robot, "error=panda_joint4@0.1", "sine", 1000.0, duration_s=0.3)
    assert case.summary.faults >= 1 and case.summary.stops
    assert case.summary.violations["torque_rate"] == 0 and case.summary.violations["torque"] == 0


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_an_error_frame_in_the_can_log_keeps_its_id(robot_factory, tmp_path, suffix) -> None:
    robot = robot_factory("double_pendulum")
    mm = unique_map("double_pendulum")
    log = tmp_path / f"traffic{suffix}"
    sim = HilSimulator(robot, mm, 1000.0, lockstep=True, faults="bus_error=can0@0.05")
    with sim:
        loop, backend, _ = build_can_loop(robot, mm, 1000.0, "hold", realtime=False, sim=sim, can_log=log,
                                          stop_at_end=False)
        loop.run(duration_s=0.1)
    errors = [m for m in read_can_log(log) if m.is_error_frame]
    assert len(errors) == 1 and errors[0].arbitration_id == 0x040 and bytes(errors[0].data) == bytes(8)
    assert "error frame on the bus (id 0x40" in backend.faults[0]["reason"]


# --------------------------------------------------------------------------- start-up map check


def wrong_map(mm: MotorMap, joint: str, **change) -> MotorMap:
    from dataclasses import replace

    joints = dict(mm.joints)
    joints[joint] = replace(joints[joint], **change)
    return MotorMap(robot_name=mm.robot_name, buses=mm.buses, joints=joints, source=mm.source)


def map_check(robot: Robot, controller_map, rate_hz: float, true_map: MotorMap) -> str | None:
    """Start-up (with the map check) of a controller using ``controller_map`` on motors that are
    ``true_map``: None if it starts, else the refusal."""
    from tether.tools.cli import CommandError

    sim = HilSimulator(robot, true_map, rate_hz, lockstep=True)
    with sim:
        try:
            loop, backend, _ = build_can_loop(robot, controller_map, rate_hz, "hold", realtime=False, sim=sim,
                                              map_check=True)
        except CommandError as exc:
            return str(exc)
        backend.stop()
    return None


@pytest.mark.parametrize(("joint", "change", "named"), [
    ("panda_joint2", {"direction": -1}, "ran"),
    ("panda_joint4", {"zero_offset": 0.3}, "zero offset of"),
    ("panda_joint2", {"zero_offset": -0.3}, "zero offset of"),
    # a gear error scales the reading and the torque alike: the step moves ~r^2 x the model's prediction
    ("panda_joint2", {"gear_ratio": 1.0}, "gear_ratio off"),
    ("panda_joint2", {"gear_ratio": 4.0}, "gear_ratio off"),
    ("panda_joint3", {"gear_ratio": 1.0}, "gear_ratio off"),  # no gravity through it at home: only motion shows it
])
def test_a_wrong_map_is_refused_at_start_up_naming_the_joint(robot_factory, joint, change, named) -> None:
    robot = robot_factory("panda")
    true_map = unique_map("panda")
    refused = map_check(robot, wrong_map(true_map, joint, **change), 1000.0, true_map)
    assert refused is not None and refused.startswith(f"start-up refused: motor map check: {joint}: "), refused
    assert named in refused


def test_the_right_map_passes_the_map_check(robot_factory) -> None:
    for name, rate in (("panda", 1000.0), ("so101", 500.0)):
        mm = unique_map(name)
        assert map_check(robot_factory(name), mm, rate, mm) is None


def test_a_sleeping_policy_is_late_in_lock_step(robot_factory) -> None:
    import time

    from tether.policies.builtin import make_policy
    from tether.runtime.can.backend import CanBackend
    from tether.runtime.loop import ControlLoop
    from tether.safety import SafetyLayer

    robot = robot_factory("double_pendulum")
    rate = 500.0
    hold = make_policy("hold", robot, rate)

    class Sleepy:
        name = "sleepy"

        def reset(self) -> None:
            pass

        def act(self, obs):  # noqa: ANN001, ANN202
            if obs.tick >= 50:
                time.sleep(0.03)  # no CPU time: 15 budgets of wall time
            return hold.act(obs)

    mm = unique_map("double_pendulum")
    sim = HilSimulator(robot, mm, rate, lockstep=True)
    with sim:
        backend = CanBackend(robot, mm, rate, sync=sim.sync)
        layer = SafetyLayer(backend.safety_robot, dt=1.0 / rate)
        summary = ControlLoop(backend, Sleepy(), layer, rate, policy_budget_s=0.002).run(duration_s=0.2)
    assert summary.policy_late >= 3
    stop = summary.stops[0]
    assert stop["tick"] == 52 and "waiting, not computing" in stop["reason"], summary.stops


def test_the_stop_controller_computes_no_barrier_from_an_unknown_joint(robot_factory) -> None:
    from tether.safety import SafetyLayer

    robot = robot_factory("panda")
    j = 3  # panda_joint4: its reading known bad, past its upper limit, frozen (at rest) as the backend gives it
    q = robot.home.copy()
    q[j] = robot.limits.q_max[j] + 0.3
    dq = np.zeros(robot.nv)
    taus = {}
    for unknown in (False, True):
        layer = SafetyLayer(robot, dt=0.001)
        layer.start(robot.home)
        layer.stop(2, "a faulted reading", "fault", now=0.0)
        if unknown:
            layer.mark_unknown([j])
        for k in range(300):
            cmd = layer.filter(q, dq, robot.gravity(q), now=0.001 * (k + 1))
        assert cmd.report.mode == "stopped"
        taus[unknown] = cmd.tau
    g = robot.gravity(q)
    # trusted, the reading has the hold pull joint 4 back inside its limit (the box on joint 2);
    # unknown, nothing is computed from it: the hold is the gravity compensation where it reads
    assert abs(taus[False][j] - g[j]) > 0.2 * layer.tau_max[j]
    np.testing.assert_allclose(taus[True], g, atol=1e-6)
    with pytest.raises(ValueError, match="outside"):
        layer.mark_unknown([robot.nv])
