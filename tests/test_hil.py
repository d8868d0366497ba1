"""Hardware in the loop: the CAN backend, control loop and safety layer drive simulated MIT actuators
on python-can's real `virtual` bus (real threads, the real MuJoCo twin, the real Pinocchio model).

Fault scenarios run in lock-step (simulated-time deadlines: deterministic whatever the machine load);
one short real-time run checks that the threads work on the wall clock too. Timing is never asserted.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from tether.policies.builtin import make_policy
from tether.runtime.can import MotorMap
from tether.runtime.can.backend import CanBackend
from tether.runtime.can.hil import Faults, FaultSpecError, HilSimulator, override_buses
from tether.runtime.loop import ControlLoop
from tether.runtime.monitor import ViolationMonitor
from tether.runtime.mujoco_backend import MujocoTwin
from tether.runtime.recording import read_recording
from tether.safety import SafetyConfig, SafetyLayer
from tether.tools.cli import main

#: the comparisons of HIL with the direct twin compare the transport (16/12-bit MIT frames): the
#: momentum observer differentiates the quantised velocity, and its estimate's noise would make
#: the two runs differ by more than the quantisation (on a chaotic double pendulum, without bound)
WITHOUT_OBSERVER = SafetyConfig(observer_bandwidth_hz=0)

DEPLOY_KEYS = {"ticks", "rate_hz", "overruns", "tick_us", "stage_us", "interventions", "stops", "violations", "log",
               "control_us", "bookkeeping_us", "preflight",
               "log_bytes_per_tick"}
CAN_KEYS = {"frames_sent", "frames_received", "missed_replies", "missed_reply_fraction", "cycle_us", "bus_load"}


def unique(name: str) -> MotorMap:
    mm = MotorMap.shipped(name)
    run = uuid.uuid4().hex[:10]
    return override_buses(mm, "virtual", {n: f"hil-{n}-{run}" for n in mm.buses})


def hil(robot, faults: str | None = None, policy: str = "hold", rate: float = 500.0, duration: float = 1.0,
        name: str = "double_pendulum", config: SafetyConfig | None = None, **sim_kwargs):
    """One lock-step HIL run: (summary, backend, simulator, the states the controller read)."""
    mm = unique(name)
    sim = HilSimulator(robot, mm, rate, lockstep=True, faults=faults, **sim_kwargs)
    backend = CanBackend(robot, mm, rate, sync=sim.sync)
    layer = SafetyLayer(backend.safety_robot, config, dt=1.0 / rate)
    mon = ViolationMonitor.for_layer(layer)
    sim.twin.on_substep = lambda tw: mon.check_state(tw, backend.tick)
    states: list[np.ndarray] = []
    read = backend.read

    def traced():
        s = read()
        states.append(robot.joint_positions(s.q).copy())
        return s

    backend.read = traced  # type: ignore[method-assign]
    with sim:
        pol = make_policy(policy, robot, rate) if isinstance(policy, str) else policy
        summary = ControlLoop(backend, pol, layer, rate, monitor=mon).run(duration_s=duration)
    assert not [t for t in threading.enumerate() if t.name.startswith("hil-")]  # the threads are gone
    return summary, backend, sim, np.array(states[1:])  # states[0] is the loop's warm-up read


def tether(*argv: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(argv))
    return code, out.getvalue(), err.getvalue()


# --------------------------------------------------------------------------- fault specs


def test_fault_spec_parses_and_names_bad_items() -> None:
    f = Faults.parse("drop=0.02, delay_us=300,jitter_us=100,dead=joint4@2.0,error=joint2@1.5,stuck=joint3@1,"
                     "noise=0.001,dead=joint1")
    assert f.drop == 0.02 and f.delay_us == 300 and f.jitter_us == 100 and f.noise == 0.001
    assert f.dead == (("joint4", 2.0), ("joint1", 0.0)) and f.error == (("joint2", 1.5),)
    assert f.stuck == (("joint3", 1.0),) and Faults.parse(None) == Faults() and not Faults.parse("").any
    assert f.as_dict()["dead"] == ["joint4@2", "joint1@0"]
    for spec, phrase in [("boom=1", "unknown fault 'boom'"), ("drop=1.5", "probability in [0, 1)"),
                         ("drop=x", "is not a number"), ("dead=@1", "expected dead=JOINT@TIME_S"),
                         ("dead=j1@-1", "time must be >= 0"), ("drop=0.1,drop=0.2", "given twice"),
                         ("delay_us", "expected KEY=VALUE")]:
        with pytest.raises(FaultSpecError, match=re.escape(phrase)):
            Faults.parse(spec)
    with pytest.raises(FaultSpecError, match="no joint 'joint9' in the motor map"):
        Faults.parse("stuck=joint9@1").check(MotorMap.shipped("double_pendulum"))
    with pytest.raises(FaultSpecError, match="no bus 'can7'"):
        Faults.parse("bus_error=can7@1").check(MotorMap.shipped("double_pendulum"))


# --------------------------------------------------------------------------- nominal and equivalence


def test_nominal_hil_run_of_panda_from_the_command_line() -> None:
    code, out, err = tether("hil", "--robot", "panda", "--policy", "hold", "--rate", "500", "--duration", "1",
                            "--lockstep", "--json")
    assert code == 0, err
    run = json.loads(out)
    assert set(run) == DEPLOY_KEYS | {"can"} and set(run["can"]) >= CAN_KEYS
    c = run["can"]
    assert not any(run["violations"].values())
    assert [s["reason"] for s in run["stops"]] == ["end of run"]  # a CAN run ends with a controlled stop
    assert c["missed_reply_fraction"] == 0.0 and c["faults"] == []
    assert set(c["bus_load"]) == {"can0", "can1"} and 0.1 < c["bus_load"]["can0"] < 0.8  # FD, 500 Hz: 22 %
    assert set(c["frames_sent"]) == {f"panda_joint{i}" for i in range(1, 8)}
    assert all(v == c["frames_received"]["panda_joint1"] for v in c["frames_received"].values())


@pytest.mark.parametrize(("name", "policy", "rate", "duration", "offset"), [
    ("panda", "hold", 500.0, 1.0, 0.1),  # from a perturbed start back home
    ("double_pendulum", "sine", 250.0, 2.0, 0.0),  # sweeps into every limit: the safety layer acts
])
def test_hil_follows_the_direct_twin_within_quantisation(robot_factory, name, policy, rate, duration, offset) -> None:
    robot = robot_factory(name)
    q0 = robot.configuration(robot.joint_positions(robot.home) + offset)
    twin = MujocoTwin(robot, physics_dt=0.001, control_dt=1.0 / rate, q0=q0)
    direct: list[np.ndarray] = []
    read = twin.read

    def traced():
        s = read()
        direct.append(robot.joint_positions(s.q).copy())
        return s

    twin.read = traced  # type: ignore[method-assign]
    s_twin = ControlLoop(twin, make_policy(policy, robot, rate), SafetyLayer(robot, WITHOUT_OBSERVER, dt=1.0 / rate),
                         rate).run(duration_s=duration)
    s_hil, backend, sim, through_can = hil(robot, policy=policy, rate=rate, duration=duration, name=name, q0=q0,
                                           config=WITHOUT_OBSERVER)
    assert sim.serving_threads == 1  # panda's two virtual buses too: one queue, one thread
    a = np.array(direct[1:])
    assert a.shape == through_can.shape
    step = np.array([j.model.step("p") / j.gear_ratio for j in backend.validation.joints])  # rad, joint side
    err = np.abs(a - through_can).max(axis=0)
    assert (err <= 10 * step).all(), f"{err} vs quantisation step {step}"
    assert s_hil.stops == s_twin.stops == []
    assert abs(s_hil.interventions["total"] - s_twin.interventions["total"]) <= 0.02 * s_twin.ticks
    assert not any(s_hil.violations.values())


def test_the_pretrained_policy_reaches_the_same_targets_through_hil_as_on_the_twin(robot_factory) -> None:
    """A policy trained on the twin, deployed through the CAN bus (quantised 16/12-bit frames, the
    simulated actuators' MIT law): the same episodes (same seed) end at the same distances from
    their targets, and succeed alike."""
    import tether.policies

    robot = robot_factory("panda")
    spec = str(Path(tether.policies.__file__).parent / "pretrained" / "panda-reach")
    rate, duration = 100.0, 8.05  # four 2 s reach episodes (each is scored when the next one starts)
    on_twin = make_policy(spec, robot, rate, seed=7)
    twin = MujocoTwin(robot, physics_dt=0.001, control_dt=1.0 / rate)
    s_twin = ControlLoop(twin, on_twin, SafetyLayer(robot, WITHOUT_OBSERVER, dt=1.0 / rate), rate).run(
        duration_s=duration)
    through_can = make_policy(spec, robot, rate, seed=7)
    s_hil, _, _, _ = hil(robot, policy=through_can, rate=rate, duration=duration, name="panda",
                         config=WITHOUT_OBSERVER)
    d_twin = np.array([e["distance_m"] for e in on_twin.history])
    d_hil = np.array([e["distance_m"] for e in through_can.history])
    assert len(d_twin) == len(d_hil) == 4
    np.testing.assert_allclose([e["target"] for e in through_can.history], [e["target"] for e in on_twin.history])
    tolerance = on_twin.config.success_tolerance_m
    assert ((d_twin <= tolerance) == (d_hil <= tolerance)).all(), (d_twin, d_hil)
    assert (d_twin <= tolerance).sum() >= 3  # the policy does reach
    print("final distances (m), twin", d_twin, "HIL", d_hil)
    assert np.abs(d_twin - d_hil).max() < 0.005, (d_twin, d_hil)
    assert s_hil.stops == s_twin.stops == [] and not any(s_hil.violations.values())


# --------------------------------------------------------------------------- faults


def test_a_few_lost_frames_hold_the_last_reading_without_a_stop(robot_factory) -> None:
    summary, backend, sim, _ = hil(robot_factory("double_pendulum"), "drop=0.03")
    st = backend.stats()
    assert summary.stops == [] and st["faults"] == [] and not any(summary.violations.values())
    missed = sum(st["missed_replies"].values())
    assert 0.02 < missed / (2 * st["command_ticks"]) < 0.12  # command or reply lost, 3 % each
    assert 1 <= max(st["max_stale_ticks"].values()) <= 5
    assert any("held its last reading" in e[3] for e in backend.drain_events())


DP_FAULTS = [  # (spec, policy, rate, motor, phrase, ticks after the fault time within which the stop comes)
    ("dead=joint2@0.5", "hold", 500.0, "joint2", "no reply for 21 consecutive ticks (stale_ticks 20)", 22),
    ("error=joint1@0.5", "hold", 500.0, "joint1", "reports over-current (status 0x2)", 2),
    ("jump=joint1@0.5", "hold", 500.0, "joint1", "reply outside the joint limits", 2),
    ("stuck=joint2@0.5", "sine", 250.0, "joint2", "encoder inconsistent (stuck?)", 40),
    ("bus_error=can0@0.5", "hold", 500.0, "joint1, joint2", "error frame on the bus", 2),
]


@pytest.mark.parametrize(("spec", "policy", "rate", "motor", "phrase", "within"), DP_FAULTS)
def test_fault_stops_the_robot_naming_the_motor(robot_factory, spec, policy, rate, motor, phrase, within) -> None:
    summary, backend, sim, _ = hil(robot_factory("double_pendulum"), spec, policy, rate, duration=1.0)
    fault_tick = round(0.5 * rate)
    stops = [s for s in summary.stops if s["reason"].startswith("write: ")]
    assert len(stops) == 1, summary.stops
    st = stops[0]
    assert st["reason"].startswith(f"write: {motor}: ") and phrase in st["reason"], st["reason"]
    assert st["category"] == 1  # the safety layer's configured stop for a fault
    # the reply to the command of tick k carries the state at (k + 1) / rate: a fault at 0.5 s can be seen at tick
    # 0.5 rate - 1, and the stop latched there is reported by the next tick's filter
    assert fault_tick <= st["tick"] <= fault_tick + within, (st["tick"], fault_tick)
    assert backend.faults[0]["motor"] == motor
    assert summary.ticks == round(rate)  # the loop went on (controlled stop), the run ended normally
    assert not backend.started and sim.stats()["errors"] == []


def test_sensor_noise_does_not_trip_the_encoder_check(robot_factory) -> None:
    """1 mrad of position noise on a fast move (~4 rad/s) and at rest: the stuck-encoder check stays quiet."""
    summary, backend, _, states = hil(robot_factory("double_pendulum"), "noise=0.001", "pd:0.8,-0.8", 250.0,
                                      duration=1.0)
    assert backend.faults == [] and summary.stops == []
    assert np.abs(np.diff(states, axis=0)).max() * 250.0 > 2.0  # it did move fast


def test_late_replies_are_used_at_the_next_tick(robot_factory) -> None:
    """Every reply 1.5 ms late at 500 Hz (deadline 1.2 ms): each misses its deadline, arrives before the
    next tick and is used then; the motor is never stale for long, so nothing stops."""
    summary, backend, _, _ = hil(robot_factory("double_pendulum"), "delay_us=1500", duration=0.5)
    st = backend.stats()
    n = st["command_ticks"]
    assert st["missed_replies"] == {"joint1": n, "joint2": n}
    assert st["late_replies"] == {"joint1": n - 1, "joint2": n - 1}  # the last one comes after the run
    assert max(st["max_stale_ticks"].values()) == 1 and summary.stops == []


def test_a_fault_is_in_the_recording_and_the_can_log(tmp_path) -> None:
    log, traffic = tmp_path / "dead.rrd", tmp_path / "dead.blf"
    code, out, err = tether("hil", "--robot", "double_pendulum", "--policy", "hold", "--rate", "500", "--duration",
                            "0.6", "--lockstep", "--faults", "dead=joint2@0.3,drop=0.05", "--log", str(log),
                            "--can-log", str(traffic), "--json")
    run = json.loads(out)
    assert code == 0, err
    reason = next(s["reason"] for s in run["stops"] if "joint2" in s["reason"])
    data = read_recording(log)
    assert any(s.reason == reason for s in data.stops)
    assert any(e.level == "ERROR" and "joint2: no reply" in e.text for e in data.events)
    assert any(e.level == "WARN" and "joint1" in e.text and "held its last reading" in e.text
               for e in data.events)  # the backend's own events
    assert len(list(can.LogReader(str(traffic)))) == run["can"]["logged_frames"] > 0


# --------------------------------------------------------------------------- the command lines


def overloaded(tmp_path: Path) -> Path:
    text = Path(MotorMap.shipped("panda").source).read_text()
    text = text[:text.index("[[bus]]")] + ('[[bus]]\nname = "can0"\ninterface = "virtual"\nchannel = "x"\n'
                                          'bitrate = 1000000\nrate_hz = 250\n\n') + \
        text[text.index("[joints."):].replace('bus = "can1"', 'bus = "can0"')
    path = tmp_path / "overloaded.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(("argv", "message"), [
    (["--faults", "boom=1"], "--faults: unknown fault 'boom'"),
    (["--faults", "dead=joint9@1"], "no joint 'joint9'"),
    (["--channel", "a,b"], "the motor map has 1 bus (can0)"),
    (["--interface", "nope"], "--interface 'nope' is not a python-can interface"),
    (["--interface", "socketcan"], "--interface socketcan needs --channel"),
    (["--can-log", "x.txt"], "--can-log 'x.txt': must end in .blf or .asc"),
    (["--motors", "missing.toml"], "--motors 'missing.toml': no such file"),
    (["--motors", "panda"], "map is for 'panda', robot is 'double_pendulum'"),
    (["--rate", "5000"], "outside 100-1000 Hz"),
    (["--duration", "0"], "--duration must be > 0"),
    (["--policy", "dance"], "unknown policy 'dance'"),
    (["--faults", "error=joint1"], "start-up refused: joint1: reports over-current"),
])
def test_hil_bad_input_exits_2_with_one_line(argv, message, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    args = {"--robot": "double_pendulum", "--policy": "hold", "--duration": "0.2", "--lockstep": None}
    for k, v in zip(argv[::2], argv[1::2], strict=True):
        args[k] = v
    flat = [x for k, v in args.items() for x in ([k] if v is None else [k, v])]
    code, out, err = tether("hil", *flat)
    err = err.strip()
    assert code == 2 and out == ""
    assert len(err.splitlines()) == 1 and err.startswith("tether hil: error: ") and message in err, err
    assert not list(tmp_path.rglob("*.rrd")) and not list(tmp_path.rglob("*.blf"))


def test_hil_refuses_an_overloaded_bus(tmp_path) -> None:
    code, _, err = tether("hil", "--robot", "panda", "--policy", "hold", "--rate", "1000", "--motors",
                          str(overloaded(tmp_path)), "--lockstep")
    assert code == 2 and "7 motors at 1000 Hz on classic CAN 1 Mbit/s: 189 % (limit 80 %)" in err


def test_hil_in_real_time(tmp_path) -> None:
    """The threads on the wall clock (what `tether hil` does by default). Generous limits: only that it
    runs and ends cleanly is checked, never how fast."""
    cfg = tmp_path / "safety.toml"
    cfg.write_text("[safety.stop_category]\n" + "".join(f"{c} = 2\n" for c in (
        "invalid_command", "invalid_state", "watchdog", "infeasible", "outside_safe_set", "fault", "user")))
    code, out, err = tether("hil", "--robot", "double_pendulum", "--policy", "hold", "--rate", "250", "--duration",
                            "0.6", "--stale-ticks", "1000", "--policy-budget", "0.004", "--safety-config", str(cfg),
                            "--no-preflight", "--overrun-stop", "off", "--json")
    assert code == 0, err
    run = json.loads(out)
    c = run["can"]
    assert run["ticks"] > 50 and c["deterministic"] is False and sum(c["frames_received"].values()) > 100
    assert c["cycle_us"] is not None and c["simulator"]["physics_steps"] > 0
    assert set(c["reply_us"]) == {"joint1", "joint2"} and all(v is not None for v in c["reply_us"].values())


def test_can_sim_arguments_and_a_run_on_the_virtual_bus(robot_factory) -> None:
    for argv, message in [(["--interface", "socketcan"], "needs --channel"), (["--robot", "nobot"], "unknown robot"),
                          (["--faults", "stuck"], "expected KEY=VALUE"), (["--duration", "-1"], "must be > 0"),
                          (["--channel", "a,b"], "the motor map has 1 bus"),
                          (["--interface", "socketcan", "--channel", "tether-no-such-vcan"],
                           "cannot open bus 'can0' (socketcan channel 'tether-no-such-vcan')")]:
        args = {"--robot": "double_pendulum", **dict(zip(argv[::2], argv[1::2], strict=True))}
        code, _, err = tether("can-sim", *[x for kv in args.items() for x in kv])
        assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    channel = f"can-sim-{uuid.uuid4().hex[:8]}"
    result: dict[str, tuple[int, str, str]] = {}
    t = threading.Thread(target=lambda: result.setdefault("sim", tether(
        "can-sim", "--robot", "double_pendulum", "--channel", channel, "--duration", "2.5", "--json")))
    t.start()
    dp = robot_factory("double_pendulum")
    mm = override_buses(MotorMap.shipped("double_pendulum"), channels={"can0": channel})
    backend = CanBackend(dp, mm, 250.0, startup_timeout_s=0.3, stale_ticks=1000)
    time.sleep(0.5)  # the simulator is up
    backend.start()
    for _ in range(20):
        backend.read()
        backend.write(dp.gravity(dp.home))
        time.sleep(0.004)
    backend.stop()
    t.join(timeout=10)
    code, out, _ = result["sim"]
    stats = json.loads(out)
    assert code == 0 and stats["buses"]["can0"]["channel"] == channel
    assert stats["motors"]["joint1"]["commands"] == 21  # 20 ticks + the shutdown's zero torque
    assert sum(backend.stats()["frames_received"].values()) >= 40


def test_deploy_drives_can_sim(tmp_path) -> None:
    """`tether can-sim` and `tether deploy --backend can` on one bus (in one process: the virtual bus)."""
    channel = f"deploy-{uuid.uuid4().hex[:8]}"
    result: dict[str, tuple[int, str, str]] = {}
    t = threading.Thread(target=lambda: result.setdefault("sim", tether(
        "can-sim", "--robot", "double_pendulum", "--channel", channel, "--duration", "3.5")))
    t.start()
    time.sleep(0.5)
    code, out, err = tether("deploy", "--robot", "double_pendulum", "--backend", "can", "--motors", "double_pendulum",
                            "--channel", channel, "--policy", "hold", "--rate", "250", "--duration", "0.5",
                            "--stale-ticks", "1000", "--policy-budget", "0.004", "--no-log", "--json",
                            "--no-preflight", "--overrun-stop", "off")
    t.join(timeout=15)
    assert code == 0, err
    run = json.loads(out)
    assert set(run) == DEPLOY_KEYS | {"can"} and run["ticks"] > 20
    assert run["can"]["shutdown"]["confirmed"] == 2 and result["sim"][0] == 0


class _OwnBus(can.BusABC):
    """A user's own bus class over a virtual bus (not python-can's VirtualBus: no shared queue)."""

    def __init__(self, channel: str) -> None:
        self._bus = can.Bus(interface="virtual", channel=channel)
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self._bus.recv(timeout), False

    def shutdown(self) -> None:
        self._bus.shutdown()
        super().shutdown()


def test_virtual_buses_share_one_receive_queue_and_keep_their_wires_apart() -> None:
    from tether.runtime.can.hil import _share_virtual_queue

    run = uuid.uuid4().hex[:8]
    a, b = f"share-a-{run}", f"share-b-{run}"
    sim_a, sim_b = can.Bus(interface="virtual", channel=a), can.Bus(interface="virtual", channel=b)
    ctl_a, ctl_b = can.Bus(interface="virtual", channel=a), can.Bus(interface="virtual", channel=b)
    same = can.Bus(interface="virtual", channel=a)
    try:
        assert not _share_virtual_queue([sim_a, same])  # one channel twice: refused, nothing changed
        assert sim_a.queue is not same.queue
        assert _share_virtual_queue([sim_a, sim_b]) and sim_a.queue is sim_b.queue
        ctl_a.send(can.Message(arbitration_id=1, data=b"a", is_extended_id=False))
        ctl_b.send(can.Message(arbitration_id=2, data=b"b", is_extended_id=False))
        got = [sim_a.recv(1.0), sim_a.recv(1.0)]
        assert [(m.channel, m.arbitration_id) for m in got] == [(a, 1), (b, 2)]
        same.recv(1.0)  # a's other instance saw ctl_a's frame as well
        sim_b.send(can.Message(arbitration_id=3, data=b"r", is_extended_id=False))  # a reply on wire b
        assert ctl_b.recv(1.0).arbitration_id == 3
        assert ctl_a.recv(0.05) is None and same.recv(0.05) is None and sim_a.recv(0.05) is None
    finally:
        for h in (sim_a, sim_b, ctl_a, ctl_b, same):
            h.shutdown()


def test_buses_of_another_class_get_a_thread_each(robot_factory) -> None:
    robot = robot_factory("panda")
    summary, backend, sim, _ = hil(robot, name="panda", duration=0.3, bus_factory=lambda b: _OwnBus(b.channel))
    assert sim.serving_threads == 2
    st = backend.stats()
    assert summary.stops == [] and st["missed_reply_fraction"] == 0.0 and st["faults"] == []
    assert all(n >= summary.ticks for n in st["frames_received"].values())


def test_real_time_simulated_motors_hold_the_cpu_latency_request_while_started(robot_factory) -> None:
    """Every frame wakes a simulator thread: in real time the simulator keeps idle CPUs polling from
    start to stop (as the control loop's clock does), where the device lets it; lock-step needs none."""
    import os

    from tether.runtime.cpu_latency import DEVICE, current_latency_us

    robot = robot_factory("double_pendulum")
    before = current_latency_us()
    sim = HilSimulator(robot, unique("double_pendulum"), 500.0)
    with sim:
        status, during = sim.cpu_latency.status, current_latency_us()
    if os.access(DEVICE, os.W_OK):
        assert status == "held: CPU wake-up latency <= 0 us" and during == 0
        assert current_latency_us() == before and sim.cpu_latency.status.startswith("released")
    else:
        assert status.startswith("not held") and DEVICE in status
    assert HilSimulator(robot, unique("double_pendulum"), 500.0, lockstep=True).cpu_latency is None
    assert HilSimulator(robot, unique("double_pendulum"), 500.0, cpu_latency_us=None).cpu_latency is None
