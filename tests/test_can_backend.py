"""CanBackend on python-can's real `virtual` bus, against the HIL simulated actuators (real threads).

Runs are short and use the deterministic lock-step mode (simulated-time deadlines), so that nothing
here depends on the load of the machine. A "sniffer" is one more real virtual bus on the channel: it
sees every frame the backend and the simulated motors put on the wire.
"""

from __future__ import annotations

import threading
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from tether.policies.builtin import make_policy
from tether.runtime.backend import BackendFault, BackendStateError
from tether.runtime.can import (
    BusLoadError,
    MotorMap,
    MotorMapError,
    SpecialFrame,
    classify_special,
    decode_command,
    special_frame,
)
from tether.runtime.can.backend import CanBackend, CanBackendError, CanStartupError
from tether.runtime.can.hil import HilSimulator, override_buses
from tether.runtime.loop import ControlLoop
from tether.runtime.monitor import ViolationMonitor
from tether.safety import SafetyLayer

RATE = 500.0


def unique(mm: MotorMap) -> MotorMap:
    """The map on virtual channels nobody else in this process uses."""
    run = uuid.uuid4().hex[:10]
    return override_buses(mm, "virtual", {n: f"test-{n}-{run}" for n in mm.buses})


def dp_map(**joint_edits: str) -> MotorMap:
    """The double pendulum's shipped map, with TOML lines replaced per joint (``joint1="zero_offset = 3.0"``)."""
    text = Path(MotorMap.shipped("double_pendulum").source).read_text()
    for joint, line in joint_edits.items():
        key = line.split("=")[0].strip()
        head, sep, tail = text.partition(f"[joints.{joint}]")
        body, nxt, rest = tail.partition("[joints.")
        body = "\n".join(line if ln.strip().startswith(key) else ln for ln in body.split("\n"))
        text = head + sep + body + nxt + rest
    return unique(MotorMap.from_toml(text, source="edited"))


class Sniffer:
    """A real virtual bus per channel of the map, reading every frame on it afterwards."""

    def __init__(self, mm: MotorMap) -> None:
        self.buses = [can.Bus(interface="virtual", channel=b.channel) for b in mm.buses.values()]

    def frames(self) -> list[can.Message]:
        out = []
        for b in self.buses:
            while (msg := b.recv(0.0)) is not None:
                out.append(msg)
        return out

    def close(self) -> None:
        for b in self.buses:
            b.shutdown()


def run_loop(robot, backend: CanBackend, policy: str = "hold", ticks: int = 100, rate: float = RATE,
             monitor: bool = True):
    layer = SafetyLayer(backend.safety_robot, dt=1.0 / rate)
    mon = ViolationMonitor.for_layer(layer) if monitor else None
    loop = ControlLoop(backend, make_policy(policy, robot, rate), layer, rate, monitor=mon)
    return loop.run(ticks=ticks), layer, mon


# --------------------------------------------------------------------------- refusals before anything opens


def test_map_for_another_robot_is_refused(robot_factory) -> None:
    with pytest.raises(MotorMapError, match="map is for 'panda', robot is 'ur5'"):
        CanBackend(robot_factory("ur5"), MotorMap.shipped("panda"), RATE)
    text = Path(MotorMap.shipped("double_pendulum").source).read_text()
    text = text[:text.index("[joints.joint2]")]
    with pytest.raises(MotorMapError, match="robot joints not mapped: joint2"):
        CanBackend(robot_factory("double_pendulum"), MotorMap.from_toml(text), RATE)


def overloaded_panda_map() -> str:
    """Panda's seven motors on one classic CAN bus: 189 % at 1 kHz."""
    text = Path(MotorMap.shipped("panda").source).read_text()
    head = text[:text.index("[[bus]]")]
    joints = text[text.index("[joints."):].replace('bus = "can1"', 'bus = "can0"')
    bus = '[[bus]]\nname = "can0"\ninterface = "virtual"\nchannel = "overloaded"\nbitrate = 1000000\nrate_hz = 250\n\n'
    return head + bus + joints


def test_bus_load_refused_with_the_load_and_what_fits(panda) -> None:
    mm = MotorMap.from_toml(overloaded_panda_map())
    with pytest.raises(BusLoadError) as exc:
        CanBackend(panda, mm, 1000.0)
    msg = str(exc.value)
    assert "7 motors at 1000 Hz on classic CAN 1 Mbit/s: 189 % (limit 80 %)" in msg
    assert "at most 2 motors fit at 1000 Hz, or 7 motors at <= 423 Hz" in msg
    CanBackend(panda, mm, 250.0)  # 47 %: fits


def test_bad_arguments(robot_factory) -> None:
    dp = robot_factory("double_pendulum")
    mm = MotorMap.shipped("double_pendulum")
    for kwargs, phrase in [({"stale_ticks": 0}, "stale_ticks"), ({"reply_deadline_fraction": 1.0}, "reply_deadline"),
                           ({"mode": "position"}, "mode must be"), ({"can_log": "x.txt"}, "must end in .blf or .asc"),
                           ({"stiffness": 5.0}, "need mode='impedance'")]:
        with pytest.raises(CanBackendError, match=phrase):
            CanBackend(dp, mm, RATE, **kwargs)
    b = CanBackend(dp, mm, RATE)
    with pytest.raises(BackendStateError):
        b.read()
    with pytest.raises(BackendStateError):
        b.write(np.zeros(2))
    b.stop()  # never started: nothing to do, no error


# --------------------------------------------------------------------------- reduced torque limits


def test_reduced_tau_max_reaches_the_safety_layer(robot_factory) -> None:
    dp = robot_factory("double_pendulum")
    text = Path(MotorMap.shipped("double_pendulum").source).read_text()
    head, _, rest = text.partition("[joints.joint2]")
    head = head.replace('model = "AK80-9"', 'model = "custom"')  # a weaker motor on joint1: 1.5 Nm
    custom = '[joints.joint1.custom]\nmaker = "cubemars"\nv_max = 50.0\nt_max = 1.5\n\n'
    mm = unique(MotorMap.from_toml(head + custom + "[joints.joint2]" + rest))
    sim = HilSimulator(dp, mm, RATE, lockstep=True)
    backend = CanBackend(dp, mm, RATE, sync=sim.sync)
    assert backend.reduced and backend.tau_max.tolist() == [1.5, 3.0]
    assert any("tau_max reduced to 1.5 Nm" in w for w in backend.warnings)
    assert backend.safety_robot.limits.tau_max.tolist() == [1.5, 3.0]
    assert dp.limits.tau_max.tolist() == [3.0, 3.0]  # the robot itself is untouched
    with pytest.raises(CanBackendError, match="allows joint1 3 Nm, its motor gives 1.5 Nm"):
        backend.check_layer(SafetyLayer(dp, dt=1.0 / RATE))
    sent: list[np.ndarray] = []
    write = backend.write

    def traced(tau: np.ndarray, brake: bool = False) -> None:
        sent.append(np.array(tau))
        write(tau, brake)

    backend.write = traced  # type: ignore[method-assign]
    with sim:
        summary, layer, mon = run_loop(dp, backend, "pd:0.6,-0.5", ticks=200)
    backend.check_layer(layer)
    assert layer.tau_max.tolist() == [1.5, 3.0]
    assert np.abs(np.array(sent)[:, 0]).max() <= 1.5 + 1e-12
    # the policy asks joint1 for more than its motor gives (at the start, at rest); the layer's plans
    # brake within 1.5 Nm, so its position barrier already holds the approach back
    from tether.runtime.policy import Observation

    asked = make_policy("pd:0.6,-0.5", dp, RATE).act(Observation(dp.home, np.zeros(2), np.zeros(2), 0.0, 0, dp))
    assert abs(asked[0]) > 1.5 and summary.interventions
    assert mon.counts["torque"] == 0


# --------------------------------------------------------------------------- start-up


def test_silent_motor_refused_and_nothing_enabled(robot_factory) -> None:
    dp = robot_factory("double_pendulum")
    mm = unique(MotorMap.shipped("double_pendulum"))
    sniff = Sniffer(mm)
    with HilSimulator(dp, mm, RATE, lockstep=True, faults="dead=joint2") as sim:
        backend = CanBackend(dp, mm, RATE, sync=sim.sync, startup_timeout_s=0.05)
        with pytest.raises(CanStartupError) as exc:
            backend.start()
        frames = sniff.frames()
        motors = sim.stats()["motors"]
    sniff.close()
    assert exc.value.motor == "joint2"
    assert "no reply to 3 state queries" in str(exc.value) and "nothing was enabled" in str(exc.value)
    assert not backend.started
    commands = [bytes(f.data) for f in frames if f.arbitration_id in (0x01, 0x02)]
    assert len(commands) == 4  # both motors asked once, then the silent one twice more
    assert all(classify_special(d) is SpecialFrame.EXIT_MOTOR_MODE for d in commands)  # torque off only
    assert not any(m["enabled"] for m in motors.values())


@pytest.mark.parametrize(("faults", "edits", "motor", "phrase"), [
    ("error=joint1", {}, "joint1", "reports over-current (status 0x2)"),
    (None, {"joint2": "zero_offset = 3.0"}, "joint2", "outside its joint limits [-2.5000, 2.5000]"),
])
def test_startup_refuses_error_or_outside_limits(robot_factory, faults, edits, motor, phrase) -> None:
    dp = robot_factory("double_pendulum")
    mm = unique(MotorMap.shipped("double_pendulum"))
    # the controller's map may be wrong (a bad zero_offset) while the motors are what they are
    ctrl = override_buses(dp_map(**edits), "virtual", {n: b.channel for n, b in mm.buses.items()}) if edits else mm
    sniff = Sniffer(mm)
    with HilSimulator(dp, mm, RATE, lockstep=True, faults=faults) as sim:
        backend = CanBackend(dp, ctrl, RATE, sync=sim.sync)
        with pytest.raises(CanStartupError) as exc:
            backend.start()
        frames = sniff.frames()
    sniff.close()
    assert exc.value.motor == motor and phrase in str(exc.value), str(exc.value)
    sent = [bytes(f.data) for f in frames if f.arbitration_id in (0x01, 0x02)]
    assert sent and all(d == special_frame(SpecialFrame.EXIT_MOTOR_MODE) for d in sent)


# --------------------------------------------------------------------------- a run, its log, its shutdown


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_can_log_is_readable_and_shutdown_is_zero_torque_then_exit(robot_factory, tmp_path, suffix) -> None:
    dp = robot_factory("double_pendulum")
    mm = unique(MotorMap.shipped("double_pendulum"))
    log = tmp_path / f"traffic{suffix}"
    sniff = Sniffer(mm)
    with HilSimulator(dp, mm, RATE, lockstep=True) as sim:
        backend = CanBackend(dp, mm, RATE, sync=sim.sync, can_log=log)
        summary, _, mon = run_loop(dp, backend, ticks=60)
        motors = sim.stats()["motors"]
    frames = sniff.frames()
    sniff.close()
    st = backend.stats()
    assert summary.ticks == 60 and summary.stops == [] and not any(mon.counts.values())
    assert st["missed_replies"] == {"joint1": 0, "joint2": 0} and st["command_ticks"] == 60
    logged = list(can.LogReader(str(log)))
    total = sum(st["frames_sent"].values()) + sum(st["frames_received"].values())
    assert len(logged) == st["logged_frames"] == total == len(frames)
    # sent: query (exit) + enter + 60 commands + the shutdown's zero torque + exit, per motor
    assert st["frames_sent"] == {"joint1": 64, "joint2": 64}
    assert sum(not m.is_rx for m in logged) == 128
    model = mm.joints["joint1"].model
    cmd = [bytes(f.data) for f in frames if f.arbitration_id == 0x01]
    kinds = [classify_special(d) for d in cmd]
    assert kinds[:2] == [SpecialFrame.EXIT_MOTOR_MODE, SpecialFrame.ENTER_MOTOR_MODE]
    assert kinds[-1] is SpecialFrame.EXIT_MOTOR_MODE and all(k is None for k in kinds[2:-1])
    torques = [decode_command(model, d) for d in cmd[2:-1]]
    assert all(c.kp == 0 and c.kd == 0 and abs(c.position) <= model.step("p") and abs(c.velocity) <= model.step("v")
               for c in torques)  # torque mode
    assert abs(torques[-1].torque) <= model.step("t")  # the shutdown's zero torque, before exit motor mode
    assert not any(m["enabled"] for m in motors.values())
    assert st["shutdown"] == {"zero_torque": True, "exit_motor_mode": 2, "confirmed": 2}
    assert not [t for t in threading.enumerate() if t.name.startswith("hil-")]


def test_positions_unwrap_across_the_motor_window(robot_factory) -> None:
    """UR5's shoulder behind a 2.5:1 gear: the motor's +-12.5 rad reading covers +-5 rad of the joint;
    driving it from 4.9 to 5.4 rad crosses the wrap, and the reading must stay continuous."""
    ur5 = robot_factory("ur5")
    mm = unique(MotorMap.shipped("ur5"))
    q0 = ur5.joint_positions(ur5.home).copy()
    q0[0] = 4.9
    target = q0.copy()
    target[0] = 5.4
    with HilSimulator(ur5, mm, RATE, lockstep=True, q0=ur5.configuration(q0)) as sim:
        backend = CanBackend(ur5, mm, RATE, sync=sim.sync)
        seen: list[float] = []
        read = backend.read

        def traced():
            s = read()
            seen.append(float(s.q[0]))
            return s

        backend.read = traced  # type: ignore[method-assign]
        summary, _, _ = run_loop(ur5, backend, "pd:" + ",".join(f"{x:.6f}" for x in target), ticks=400,
                                 monitor=False)
        truth = sim.joint_positions()[0]
    assert summary.stops == [] and backend.faults == []
    assert seen[0] == pytest.approx(4.9, abs=1e-3) and max(seen) > 5.2  # beyond the +-5 rad window
    assert np.abs(np.diff(seen)).max() < 0.05  # continuous: no 10 rad jump at the wrap
    assert seen[-1] == pytest.approx(truth, abs=1e-3)


def test_impedance_mode_sends_the_gains(robot_factory) -> None:
    dp = robot_factory("double_pendulum")
    mm = unique(MotorMap.shipped("double_pendulum"))
    sniff = Sniffer(mm)
    with HilSimulator(dp, mm, RATE, lockstep=True) as sim:
        backend = CanBackend(dp, mm, RATE, sync=sim.sync, mode="impedance", stiffness=5.0, damping=0.2)
        summary, _, mon = run_loop(dp, backend, ticks=100)
    frames = sniff.frames()
    sniff.close()
    assert summary.stops == [] and not any(mon.counts.values())
    model = mm.joints["joint1"].model
    cmds = [decode_command(model, bytes(f.data)) for f in frames
            if f.arbitration_id == 0x01 and classify_special(bytes(f.data)) is None]
    assert len(cmds) == 101
    assert all(abs(c.kp - 5.0) <= model.step("kp") and abs(c.kd - 0.2) <= model.step("kd") for c in cmds[:-1])
    assert cmds[-1].kp == 0 and cmds[-1].kd == 0  # shutdown: zero torque, no gains


def test_enabling_fails_at_the_first_write_and_nothing_is_commanded(robot_factory) -> None:
    """Motors that answered the start-up query but not enter motor mode: exit motor mode again, a fault
    naming the motor, and no command frame ever."""
    dp = robot_factory("double_pendulum")
    mm = unique(MotorMap.shipped("double_pendulum"))
    sniff = Sniffer(mm)
    sim = HilSimulator(dp, mm, RATE, lockstep=True)
    sim.start()
    backend = CanBackend(dp, mm, RATE, sync=sim.sync, startup_timeout_s=0.05)
    backend.start()
    state = backend.read()
    sim.stop()  # the motors lose power between the query and the first command
    with pytest.raises(BackendFault) as exc:
        backend.write(dp.gravity(state.q))
    assert exc.value.motor == "joint1" and "no reply to enter motor mode" in str(exc.value)
    assert "no command was sent" in str(exc.value) and not backend.enabled
    backend.write(dp.gravity(state.q))  # the loop keeps calling: nothing is sent any more
    backend.read()
    backend.stop()
    sent = [bytes(f.data) for f in sniff.frames() if f.arbitration_id in (0x01, 0x02)]
    sniff.close()
    kinds = [classify_special(d) for d in sent]
    assert None not in kinds  # only special frames: never a command
    assert kinds.count(SpecialFrame.ENTER_MOTOR_MODE) == 2 and kinds[-1] is SpecialFrame.EXIT_MOTOR_MODE
