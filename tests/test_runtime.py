"""Runtime: the control loop on the real MuJoCo twin, the real safety layer and real Rerun files (no mocks).

Runs are short (a few simulated seconds, simulated clock) so the whole file stays well under a minute.
Fault injection uses real subclasses of the real backend and policies, not stand-ins.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from tether.policies.builtin import (
    BUILTIN_SPECS,
    PDPolicy,
    PolicySpecError,
    RandomPolicy,
    SinePolicy,
    make_policy,
)
from tether.robots import SUPPORTED
from tether.runtime.backend import BackendFault, JointState
from tether.runtime.cpu_latency import DEVICE, CpuLatencyRequest, current_latency_us
from tether.runtime.loop import (
    ControlLoop,
    LoopConfigError,
    RealTimeClock,
    SimulatedClock,
    make_recorder_stages,
)
from tether.runtime.monitor import ViolationMonitor
from tether.runtime.mujoco_backend import BackendConfigError, MujocoTwin, Perturbations
from tether.runtime.policy import Observation, Policy
from tether.runtime.recorder import Recorder
from tether.runtime.recording import read_recording, summarize, verify_rrd
from tether.safety import SafetyLayer

RATE = 500.0
SINE_RATE = 250.0  # the layer reaches every limit here; at 500 Hz and 1 kHz it currently stops (infeasible) first


def make_run(robot, policy: Policy, rate: float = RATE, path: Path | None = None, monitor: bool = True,
             backend: MujocoTwin | None = None, **loop_kwargs) -> ControlLoop:
    layer = SafetyLayer(robot, dt=1.0 / rate)
    mon = ViolationMonitor.for_layer(layer) if monitor else None
    rec = None
    if path is not None:
        rec = Recorder(robot, rate_hz=rate, constraint_names=layer.constraint_names, path=path, deferred_send=True,
                       stages=make_recorder_stages(monitor), run_info={"policy": policy.name})
    return ControlLoop(backend or MujocoTwin(robot), policy, layer, rate, recorder=rec, monitor=mon, **loop_kwargs)


class RaisesAt(Policy):
    """Hold, but raise at one tick (a policy bug mid-run)."""

    name = "raises"

    def __init__(self, robot, tick: int, bad: str = "raise") -> None:
        self.inner = make_policy("hold", robot, RATE)
        self.tick, self.bad, self.nv = tick, bad, robot.nv
        self.budget_s = 0.0

    def act(self, obs: Observation) -> np.ndarray:
        if obs.tick == self.tick or (self.bad == "slow3" and self.tick <= obs.tick < self.tick + 3):
            if self.bad == "raise":
                raise RuntimeError("boom")
            if self.bad == "nan":
                return np.full(self.nv, np.nan)
            if self.bad == "shape":
                return np.zeros(self.nv + 1)
            if self.bad == "complex":  # would be cast to its real part
                return np.full(self.nv, 1.0 + 1.0j)
            if self.bad == "str":  # would be parsed as numbers
                return np.array(["1.0"] * self.nv)
            if self.bad == "bool":
                return np.ones(self.nv, dtype=bool)
            if self.bad.startswith("slow"):  # CPU-bound: the simulated clock's budget is CPU time
                end = time.thread_time() + 3 * self.budget_s
                while time.thread_time() < end:
                    pass
        return self.inner.act(obs)


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def sine_run(panda, tmp_path_factory):
    path = tmp_path_factory.mktemp("sine") / "sine.rrd"
    loop = make_run(panda, SinePolicy(panda), rate=SINE_RATE, path=path)
    return loop.run(duration_s=3.0), path


def test_sine_hits_every_joint_limit_with_zero_violations(panda, sine_run) -> None:
    summary, _ = sine_run
    assert summary.ticks == 750 and summary.rate_hz == pytest.approx(SINE_RATE)
    hit = {name.split(":")[1] for name in summary.interventions if name.startswith("position:")}
    assert hit == set(panda.joint_names), f"never at a position limit: {set(panda.joint_names) - hit}; {summary.stops}"
    assert summary.interventions["total"] > 500
    assert summary.violations == dict.fromkeys(summary.violations, 0), summary.first_violations


def test_sine_sweeps_keep_going_without_an_infeasible_stop(panda) -> None:
    """Regression: the sweeps used to end in an "infeasible" stop after 4.7 s (a pair parked at its
    clearance while the arm slid along it: the hull's closest feature switched, its approach speed
    jumped, and meeting the planned collision row cost the joints' velocity rows). The least-miss
    QP now keeps the full-braking bounds hard and misses only planned headroom: 12 s of sweeps,
    constraints active throughout, no stop, no violation."""
    summary = make_run(panda, SinePolicy(panda), rate=500.0).run(duration_s=12.0)
    assert summary.stops == [], summary.stops
    assert summary.interventions["total"] > 3000
    assert summary.violations == dict.fromkeys(summary.violations, 0), summary.first_violations


def test_ur5_sweeps_go_on_past_a_far_pair_whose_approach_they_cannot_reverse_at_once(robot_factory) -> None:
    """Regression: UR5 sweeps at 1 kHz stopped ("infeasible") after 1.27 s. The missed row was the
    full-braking row of forearm~ee_link, 48 mm apart (10 mm clearance), barely approaching (4 mm/s),
    whose torque authority (0.35 m/s^2) cannot reverse the approach acceleration that the arm's own
    speed gives it within the jerk-limited plan: short by 0.2 m/s^2 for a tick, which can cost at
    most 23 um of its 43 mm of room. Such a miss (under 1 % of the room) is no reason to stop now."""
    ur5 = robot_factory("ur5")
    summary = make_run(ur5, SinePolicy(ur5), rate=1000.0).run(duration_s=4.0)
    assert summary.stops == [], summary.stops
    assert summary.violations == dict.fromkeys(summary.violations, 0), summary.first_violations


def test_recording_verifies_and_has_one_row_per_tick(panda, sine_run) -> None:
    summary, path = sine_run
    ok, message = verify_rrd(path)
    assert ok, message
    data = read_recording(path)
    assert data.has_footer and data.joint_names == list(panda.joint_names)
    ticks = np.arange(summary.ticks)
    for j in panda.joint_names:
        for quantity in ("q", "dq", "tau_cmd", "tau_safe"):
            s = data.joint(j, quantity)
            np.testing.assert_array_equal(s.tick, ticks)
        np.testing.assert_allclose(data.joint(j, "q").time_s, ticks / SINE_RATE, atol=1e-9)  # sim time, s
    # the recording alone gives the loop's own summary back
    rs = summarize(data)
    assert rs["ticks"] == summary.ticks and rs["rate_hz"] == pytest.approx(SINE_RATE)
    assert {k: v for k, v in rs["interventions"].items() if v} == {
        k: v for k, v in summary.interventions.items() if k != "total"}
    assert [(s["category"], s["reason"], s["tick"]) for s in rs["stops"]] == [
        (s["category"], s["reason"], s["tick"]) for s in summary.stops]
    assert set(rs["stage_us"]) == {"read", "policy", "safety", "write", "record", "monitor"}


def test_hold_produces_no_intervention(panda) -> None:
    backend = MujocoTwin(panda)
    summary = make_run(panda, make_policy("hold", panda, RATE), backend=backend).run(duration_s=1.5)
    assert summary.interventions == {"total": 0}
    assert summary.stops == []
    assert not any(summary.violations.values())
    assert np.abs(backend.twin.positions() - panda.joint_positions(panda.home)).max() < 1e-3


def test_policy_raising_mid_run_is_a_logged_stop(panda, tmp_path) -> None:
    path = tmp_path / "raise.rrd"
    loop = make_run(panda, RaisesAt(panda, 100), path=path)
    summary = loop.run(ticks=400)
    assert summary.ticks == 400  # the loop went on
    cat = loop.layer.config.stop_category["invalid_command"]
    assert summary.stops == [{"category": cat, "cause": "invalid_command",
                              "reason": "policy raised RuntimeError('boom')", "tick": 100}]
    assert summary.policy_errors == 1 and not any(summary.violations.values())
    data = read_recording(path)
    assert [(s.category, s.reason, s.tick) for s in data.stops] == [(cat, "policy raised RuntimeError('boom')", 100)]
    assert any(e.level == "ERROR" and "boom" in e.text for e in data.events)
    assert data.stop_state_names[int(data.safety("stop_state").values[-1])] in ("stopping", "stopped")


@pytest.mark.parametrize(("bad", "reason"), [("nan", "invalid command"),
                                             ("shape", "invalid command"),
                                             ("complex", "invalid command: not a real numeric vector"),
                                             ("str", "invalid command: not a real numeric vector"),
                                             ("bool", "invalid command: not a real numeric vector"),
                                             ("slow3", "policy overran its budget on 3 ticks in a row")])
def test_bad_policy_output_is_a_stop(panda, bad, reason) -> None:
    policy = RaisesAt(panda, 20, bad)
    loop = make_run(panda, policy, monitor=False, policy_budget_s=0.01)
    policy.budget_s = loop.policy_budget_s
    summary = loop.run(ticks=60)
    stop_tick = 22 if bad == "slow3" else 20
    assert summary.ticks == 60 and len(summary.stops) == 1
    assert summary.stops[0]["tick"] == stop_tick and summary.stops[0]["reason"].startswith(reason), summary.stops
    assert summary.policy_late == (3 if bad == "slow3" else 0)


def test_a_policy_writing_into_its_observation_changes_nothing_the_layer_filters_with(panda, tmp_path) -> None:
    """A policy gets copies of the state: one that writes into its q and dq in place (a common numpy
    slip; here: home, at rest) and pushes every joint at full torque still meets the barriers of the
    state the twin is in."""

    class Scribbler(Policy):
        name = "scribbler"

        def act(self, obs: Observation) -> np.ndarray:
            obs.q[:] = panda.home
            obs.dq[:] = 0.0
            return panda.limits.tau_max.copy()

    path = tmp_path / "scribble.rrd"
    loop = make_run(panda, Scribbler(), path=path)
    summary = loop.run(duration_s=2.0)
    assert summary.interventions["total"] > 0 and not any(summary.violations.values()), summary.violations
    data = read_recording(path)
    q = np.array([data.joint(j, "q").values for j in panda.joint_names])
    assert np.abs(q - panda.home[:, None]).max() > 0.5  # the arm where it is, not where the policy wrote


def test_a_policy_whose_reset_raises_is_stopped_from_the_first_tick(panda) -> None:
    class BadReset(Policy):
        name = "bad-reset"

        def __init__(self) -> None:
            self.inner = make_policy("hold", panda, RATE)

        def reset(self) -> None:
            raise RuntimeError("no weights")

        def act(self, obs: Observation) -> np.ndarray:
            return self.inner.act(obs)

    summary = make_run(panda, BadReset(), monitor=False).run(ticks=50)
    assert summary.ticks == 50 and summary.policy_errors == 1
    assert summary.stops[0]["tick"] == 0
    assert summary.stops[0]["reason"] == "policy reset raised RuntimeError('no weights')"


def test_a_stop_asked_for_during_warm_up_is_not_lost(panda) -> None:
    """SIGINT while the loop warms up (the policy's first call, a lazy load): a controlled stop from
    the first tick, not a run to the end."""
    import signal as _signal

    class InterruptsWarmUp(Policy):
        name = "interrupts-warm-up"

        def __init__(self) -> None:
            self.inner, self.calls = make_policy("hold", panda, RATE), 0

        def act(self, obs: Observation) -> np.ndarray:
            self.calls += 1
            if self.calls == 1:  # the warm-up call
                os.kill(os.getpid(), _signal.SIGINT)
            return self.inner.act(obs)

    loop = make_run(panda, InterruptsWarmUp(), monitor=False, stop_timeout_s=1.0)
    summary = loop.run(duration_s=5.0)
    assert summary.interrupted == "SIGINT" and summary.ticks < 5.0 * RATE
    assert summary.stops[0] == {"category": loop.layer.config.stop_category["user"], "cause": "user",
                                "reason": "interrupted by SIGINT", "tick": 0}


def test_two_signals_before_one_tick_escalate_to_an_immediate_stop(panda) -> None:
    import signal as _signal

    class TwoAt(Policy):
        name = "two-at"

        def __init__(self) -> None:
            self.inner = make_policy("hold", panda, RATE)

        def act(self, obs: Observation) -> np.ndarray:
            if obs.tick == 40:
                loop.request_stop(_signal.SIGINT)
                loop.request_stop(_signal.SIGTERM)
            return self.inner.act(obs)

    loop = make_run(panda, TwoAt(), monitor=False)
    summary = loop.run(duration_s=5.0)
    assert summary.interrupted == "SIGINT"
    assert summary.stops[-1]["category"] == 0 and summary.stops[-1]["tick"] == 41
    assert summary.stops[-1]["reason"] == "second SIGTERM: immediate stop"


def test_one_late_policy_answer_is_counted_not_a_stop(panda) -> None:
    # one late answer is what a single preemption by the OS looks like: the answer still goes through
    # the safety layer, the lateness is counted, the robot keeps moving
    policy = RaisesAt(panda, 20, "slow")
    loop = make_run(panda, policy, monitor=False, policy_budget_s=0.01)
    policy.budget_s = loop.policy_budget_s
    summary = loop.run(ticks=60)
    assert summary.stops == [] and summary.policy_late == 1 and summary.policy_errors == 0


class FaultyTwin(MujocoTwin):
    """The real twin whose bus 'loses' a motor at one tick (read raises, as a CAN backend would)."""

    def __init__(self, robot, fault_tick: int) -> None:
        super().__init__(robot)
        self.fault_tick, self.reads = fault_tick, 0

    def read(self) -> JointState:
        self.reads += 1
        if self.reads == self.fault_tick + 2:  # +1: the loop's warm-up read
            raise BackendFault("no reply for 3 cycles", motor="panda_joint3")
        return super().read()


def test_backend_fault_becomes_a_fault_stop(panda) -> None:
    backend = FaultyTwin(panda, 50)
    loop = make_run(panda, make_policy("hold", panda, RATE), backend=backend)
    summary = loop.run(ticks=200)
    assert summary.ticks == 200 and summary.faults == 1
    assert summary.stops[0]["tick"] == 50 and "panda_joint3: no reply" in summary.stops[0]["reason"]
    assert summary.stops[0]["category"] == loop.layer.config.stop_category["fault"]
    assert loop.layer.stop_state.cause == "fault"
    assert not any(summary.violations.values())


def test_a_safety_layer_that_raises_turns_torque_off_brakes_and_leaves_a_complete_recording(panda, tmp_path) -> None:
    """No safe torque exists when the layer itself fails: zero torque with the brakes on, a category-0
    stop and the tick's queued events in the recording, the file closed, the error raised."""

    class BrokenLayer(SafetyLayer):
        def filter(self, q, dq, tau_cmd, now=None):
            if self.ticks_seen == 30:
                raise RuntimeError("layer bug")
            self.ticks_seen += 1
            return super().filter(q, dq, tau_cmd, now=now)

    class WatchedTwin(MujocoTwin):
        def write(self, tau, brake=False):
            self.last_write = (np.array(tau, dtype=float), brake)
            return super().write(tau, brake=brake)

    layer = BrokenLayer(panda, dt=1.0 / RATE)
    layer.ticks_seen = 0
    policy = RaisesAt(panda, 30)  # this tick's policy error is queued when the layer fails
    path = tmp_path / "broken.rrd"
    rec = Recorder(panda, rate_hz=RATE, constraint_names=layer.constraint_names, path=path, deferred_send=True,
                   stages=make_recorder_stages(False), run_info={"policy": policy.name})
    twin = WatchedTwin(panda)
    loop = ControlLoop(twin, policy, layer, RATE, recorder=rec)
    with pytest.raises(RuntimeError, match="layer bug"):
        loop.run(ticks=100)
    tau, brake = twin.last_write
    assert brake and not np.any(tau)
    assert verify_rrd(path)
    data = read_recording(path)
    assert [(s.category, s.tick) for s in data.stops] == [(0, 30)]
    assert "safety layer raised RuntimeError('layer bug')" in data.stops[0].reason
    assert any(e.level == "ERROR" and "policy raised RuntimeError('boom')" in e.text for e in data.events)


def test_a_tick_without_a_state_records_no_state(panda, tmp_path) -> None:
    """The read fault's tick: q and dq unknown (NaN), not the tick before's values."""
    path = tmp_path / "fault.rrd"
    make_run(panda, make_policy("hold", panda, RATE), backend=FaultyTwin(panda, 50), path=path).run(ticks=60)
    data = read_recording(path)
    for quantity in ("q", "dq"):
        x = data.joint(panda.joint_names[0], quantity)
        at = {int(t): v for t, v in zip(x.tick, x.values, strict=True)}
        assert np.isnan(at[50]) and np.isfinite(at[49]) and np.isfinite(at[51]), quantity


def test_request_stop_is_a_controlled_stop_that_reaches_rest(panda) -> None:
    """The SIGINT path without a signal: stop latched, ticks until at rest, interruption noted."""

    class StopAt(Policy):
        name = "stop-at"

        def __init__(self) -> None:
            self.inner = SinePolicy(panda)

        def act(self, obs: Observation) -> np.ndarray:
            if obs.tick == 300:
                loop.request_stop()
            return self.inner.act(obs)

    loop = make_run(panda, StopAt(), stop_timeout_s=3.0)
    summary = loop.run(duration_s=10.0)
    assert summary.interrupted == "SIGINT" and summary.stop_reached_rest is True
    assert summary.ticks < 301 + 3 * RATE
    assert summary.stops[-1]["reason"] == "interrupted by SIGINT" and summary.stops[-1]["tick"] == 301
    assert loop.layer.stop_state.phase in ("holding", "off")


# --------------------------------------------------------------------------- clocks


def test_inspect_counts_the_overruns_past_the_loops_per_kind_event_limit(panda, tmp_path, monkeypatch) -> None:
    """Past MAX_EVENTS_PER_KIND the loop logs one line with the count of the rest: the summary read
    back from the recording adds it (a clock whose every tick overruns, as on a loaded machine)."""
    import tether.runtime.loop as loop_module

    class LateClock(SimulatedClock):
        def wait(self) -> int:
            self.index += 2
            self.overruns += 1
            self.skipped += 1
            return 1

    monkeypatch.setattr(loop_module, "MAX_EVENTS_PER_KIND", 5)
    path = tmp_path / "late.rrd"
    loop = make_run(panda, make_policy("hold", panda, RATE), path=path, monitor=False, clock=LateClock(RATE))
    summary = loop.run(ticks=23)
    assert summary.overruns == 23
    assert summarize(path)["overruns"] == 23
    texts = [e.text for e in read_recording(path).events]
    assert sum(t.startswith("overrun:") for t in texts) == 5 and "18 more overrun events not logged one by one" in texts


def test_simulated_clock_does_not_drift() -> None:
    clock = SimulatedClock(1000.0)
    clock.start()
    for _ in range(10_000):
        assert clock.wait() == 0
    assert clock.index == 10_000
    assert clock.now() == 10_000 * clock.period_s  # k * period, not a sum of 10k periods
    assert clock.now() == pytest.approx(10.0, rel=1e-12, abs=0)


def test_realtime_clock_keeps_absolute_deadlines_and_skips_whole_periods() -> None:
    clock = RealTimeClock(200.0)  # 5 ms periods: scheduler noise on a busy 2-core machine stays inside
    P = clock.period_ns
    clock.start()
    wakes, skipped_at = [], {}
    for k in range(200):  # ~1 s
        if k == 100:  # a tick that takes 2.5 periods: deadline missed, 2 whole periods skipped
            t_end = clock.t0_ns + clock.index * P + int(2.5 * P)
            while time.perf_counter_ns() < t_end:
                pass
        before = clock.index
        skipped = clock.wait()
        wakes.append((clock.index, time.perf_counter_ns()))
        if skipped:
            skipped_at[k] = (skipped, clock.index - before)
    skipped, advanced = skipped_at[100]
    assert skipped >= 2 and advanced == skipped + 1  # the next release is a whole number of periods on
    assert clock.overruns >= 1 and clock.skipped >= 2
    late = np.array([(t - clock.t0_ns - idx * P) for idx, t in wakes]) / 1e3  # us after each release
    assert (late >= 0).all()  # never early
    assert np.median(late) < 500  # on time, typically ~5-60 us
    # no drift: the last release is still t0 + index * P (lateness does not grow along the run)
    assert np.median(late[-50:]) < np.median(late[:50]) + 500
    clock.stop()


def test_cpu_latency_request_is_refused_cleanly_and_validated(tmp_path: Path) -> None:
    missing = CpuLatencyRequest(0, path=str(tmp_path / "no-such-device"))
    assert missing.acquire() is False and not missing.held
    assert "no-such-device" in missing.status and missing.status.startswith("not held")
    missing.release()  # nothing held: a no-op
    for bad in (-1, 1.5, True, "0", 2**31):  # the device takes a signed 32-bit integer
        with pytest.raises(ValueError, match="latency"):
            CpuLatencyRequest(bad)  # type: ignore[arg-type]


def test_a_realtime_run_holds_the_cpu_latency_request_only_while_it_runs(robot_factory) -> None:
    """RealTimeClock keeps idle CPUs polling (PM QoS 0 us) from the first tick to the end of the run,
    where the device lets this process write it, and says why not where it does not."""
    from tether.tools.deploy_cmd import make_loop

    robot = robot_factory("double_pendulum")
    before = current_latency_us()
    loop, _ = make_loop(robot, "hold", 250.0, realtime=True, log_path=None, monitor=False, overrun_guard=None)
    inner, seen = loop.policy, []

    class Probe:
        def reset(self) -> None:
            inner.reset()

        def act(self, obs: object) -> np.ndarray:
            seen.append(current_latency_us())
            return inner.act(obs)

    loop.policy = Probe()  # type: ignore[assignment]
    s = loop.run(duration_s=0.2)
    assert s.realtime and s.ticks >= 10  # 50 periods; a host stall may skip some
    if os.access(DEVICE, os.W_OK):
        assert s.cpu_latency == "held: CPU wake-up latency <= 0 us"
        assert seen[-5:] == [0] * 5  # during the run (the first call is the warm-up, before it)
        assert current_latency_us() == before  # released at the end
    else:
        assert s.cpu_latency is not None and s.cpu_latency.startswith("not held") and DEVICE in s.cpu_latency


# --------------------------------------------------------------------------- backend and perturbations


def test_backend_lifecycle_and_bad_config(panda) -> None:
    with pytest.raises(BackendConfigError, match="does not divide"):
        MujocoTwin(panda, physics_dt=0.0003, control_dt=0.002)
    with pytest.raises(BackendConfigError, match="mass_scale"):
        Perturbations(mass_scale=0.0)
    with pytest.raises(BackendConfigError, match="latency_ticks"):
        Perturbations(latency_ticks=-1)
    with pytest.raises(BackendConfigError, match="latency_ticks must be <= 10000"):  # a FIFO of that many torques
        Perturbations(latency_ticks=10**8)
    with pytest.raises(BackendConfigError, match="at most 1000"):  # 2e297 MuJoCo steps a tick: a hang
        MujocoTwin(panda, physics_dt=1e-300, control_dt=0.002)
    twin = MujocoTwin(panda, control_dt=0.002)
    assert twin.substeps == 2
    with pytest.raises(Exception, match="start"):
        twin.read()
    twin.start()
    s = twin.read()
    np.testing.assert_allclose(s.q, panda.home)
    assert s.stamp == 0.0
    twin.write(panda.gravity(s.q))
    assert twin.time == pytest.approx(0.002)
    with pytest.raises(BackendFault):
        twin.write(np.full(panda.nv, np.nan))  # never applied
    twin.stop()
    twin.stop()  # idempotent


def test_skipped_periods_run_the_plant_with_the_last_torque(panda) -> None:
    """After a real-time overrun the loop calls advance(): the twin does not stop while the controller is late."""
    late, on_time = (MujocoTwin(panda, control_dt=0.002) for _ in range(2))
    for twin in (late, on_time):
        twin.start()
        twin.write(np.zeros(panda.nv))  # the arm starts to fall
    late.advance(3)
    for _ in range(3):
        on_time.write(np.zeros(panda.nv))
    assert late.time == pytest.approx(on_time.time) == pytest.approx(0.008)
    np.testing.assert_array_equal(late.twin.positions(), on_time.twin.positions())


def test_loop_rejects_bad_configuration(panda) -> None:
    layer = SafetyLayer(panda, dt=1 / RATE)
    policy = make_policy("zero", panda, RATE)
    for rate in (0, 50, 2000, float("nan")):
        with pytest.raises(LoopConfigError, match="rate"):
            ControlLoop(MujocoTwin(panda), policy, layer, rate)
    with pytest.raises(LoopConfigError, match="dt"):
        ControlLoop(MujocoTwin(panda), policy, layer, 250.0)
    for late in (0, 1.5):
        with pytest.raises(LoopConfigError, match="policy_late_ticks"):
            ControlLoop(MujocoTwin(panda), policy, layer, RATE, policy_late_ticks=late)
    for timeout in (0.0, -1.0, float("inf")):  # 0: the stop would never be applied
        with pytest.raises(LoopConfigError, match="stop timeout"):
            ControlLoop(MujocoTwin(panda), policy, layer, RATE, stop_timeout_s=timeout)
    loop = ControlLoop(MujocoTwin(panda), policy, layer, RATE)
    for kwargs in ({"duration_s": -1.0}, {"duration_s": 0.0}, {"ticks": 0}, {}):
        with pytest.raises(LoopConfigError):
            loop.run(**kwargs)
    with pytest.raises(LoopConfigError, match="longer than the loop's"):  # before any allocation or motion
        loop.run(duration_s=1e12)
    assert not loop.backend.started


def _hold_drift(robot, perturbations: Perturbations, tau_scale: float, ticks: int = 200) -> float:
    twin = MujocoTwin(robot, control_dt=0.002, perturbations=perturbations)
    twin.start()
    for _ in range(ticks):
        s = twin.read()
        twin.write(tau_scale * robot.gravity(s.q))
    return float(np.abs(twin.twin.positions() - robot.joint_positions(robot.home)).max())


def test_mass_scale_changes_the_torque_needed_to_hold(panda) -> None:
    heavy = Perturbations(mass_scale=1.5)
    assert _hold_drift(panda, Perturbations(), 1.0) < 1e-6
    assert _hold_drift(panda, heavy, 1.0) > 0.02  # nominal gravity compensation no longer holds
    assert _hold_drift(panda, heavy, 1.5) < 1e-6  # 1.5 x the gravity torque does
    twin = MujocoTwin(panda, control_dt=0.002, perturbations=heavy)
    twin.start()
    np.testing.assert_allclose(twin.twin.bias(), 1.5 * panda.gravity(panda.home), atol=1e-9)


def test_payload_adds_its_gravity_torque_at_the_end_effector(panda) -> None:
    m = 2.0
    twin = MujocoTwin(panda, control_dt=0.002, perturbations=Perturbations(payload_kg=m))
    twin.start()
    J = panda.frame_jacobian(panda.home)[:3]  # linear rows, world-aligned
    expected = panda.gravity(panda.home) + J.T @ np.array([0.0, 0.0, m * 9.81])
    np.testing.assert_allclose(twin.twin.bias(), expected, atol=1e-6)


def test_latency_delays_the_response_by_n_ticks(robot_factory) -> None:
    robot = robot_factory("double_pendulum")
    g = robot.gravity(robot.home)
    step = np.array([0.5, -0.3])

    def run(latency: int, step_at: int) -> tuple[np.ndarray, np.ndarray]:
        twin = MujocoTwin(robot, control_dt=0.002, perturbations=Perturbations(latency_ticks=latency))
        twin.start()
        qs, taus = [], []
        for k in range(30):
            twin.write(g + (step if k >= step_at else 0.0))
            s = twin.read()
            qs.append(twin.twin.positions())
            taus.append(s.tau_measured)
        return np.array(qs), np.array(taus)

    q3, tau3 = run(3, 10)
    q0, tau0 = run(0, 13)
    np.testing.assert_array_equal(q3, q0)  # latency 3 == the same command 3 ticks later
    np.testing.assert_allclose(tau3[12], g)  # measured torque = the one applied, 3 ticks late
    np.testing.assert_allclose(tau3[13], g + step)


def test_sensor_and_torque_noise_are_seeded_and_sized(panda) -> None:
    p = Perturbations(q_noise_std=0.01, dq_noise_std=0.05, tau_noise_std=200.0)
    twin = MujocoTwin(panda, control_dt=0.002, perturbations=p, seed=3)
    twin.start()
    reads = np.array([twin.read().q for _ in range(400)])
    assert np.std(reads - panda.home, axis=0) == pytest.approx(np.full(panda.nv, 0.01), rel=0.2)
    np.testing.assert_array_equal(twin.twin.positions(), panda.joint_positions(panda.home))  # reading moves nothing
    twin.write(np.zeros(panda.nv))
    lo, hi = twin.model.actuator_ctrlrange.T
    assert (twin.applied_torque >= lo).all() and (twin.applied_torque <= hi).all()  # clipped to the actuator
    assert np.abs(twin.applied_torque).max() > 1.0
    twin.stop()
    twin.start()  # re-seeded: the same noise again
    again = np.array([twin.read().q for _ in range(400)])
    np.testing.assert_array_equal(again, reads)


def test_friction_and_damping_scale_the_twin(robot_factory) -> None:
    robot = robot_factory("z1")  # nonzero friction and damping in its config
    nominal = MujocoTwin(robot, control_dt=0.002)
    p = MujocoTwin(robot, control_dt=0.002, perturbations=Perturbations(friction_scale=2.0, damping_scale=0.5,
                                                                        extra_friction_nm=0.3))
    dof = nominal.twin.dof_adr
    np.testing.assert_allclose(p.model.dof_frictionloss[dof], 2.0 * nominal.model.dof_frictionloss[dof] + 0.3)
    np.testing.assert_allclose(p.model.dof_damping[dof], 0.5 * nominal.model.dof_damping[dof])


def test_brake_holds_the_arm_and_releases(panda) -> None:
    def drift(brake: bool) -> float:
        twin = MujocoTwin(panda, control_dt=0.002)
        twin.start()
        for _ in range(500):  # 1 s of zero torque
            twin.write(np.zeros(panda.nv), brake=brake)
        return float(np.abs(twin.twin.positions() - panda.joint_positions(panda.home)).max())

    assert drift(False) > 0.05  # falls
    assert drift(True) < 1e-3  # held by the brakes against gravity
    twin = MujocoTwin(panda, control_dt=0.002)
    twin.start()
    before = twin.model.dof_frictionloss.copy()
    twin.write(np.zeros(panda.nv), brake=True)
    twin.write(np.zeros(panda.nv), brake=False)
    np.testing.assert_array_equal(twin.model.dof_frictionloss, before)


# --------------------------------------------------------------------------- policies


def test_policy_specs(panda) -> None:
    assert make_policy("zero", panda, RATE).name == "zero"
    assert make_policy("hold", panda, RATE).name == "hold"
    assert make_policy("pd:neutral", panda, RATE).name == "pd-neutral"
    pd = make_policy("pd:0,-0.5,0,-2,0,1.5,0.8", panda, RATE)
    np.testing.assert_allclose(pd.target, [0, -0.5, 0, -2, 0, 1.5, 0.8])
    with pytest.raises(PolicySpecError, match="choose one of: " + ", ".join(BUILTIN_SPECS)):
        make_policy("dance", panda, RATE)
    with pytest.raises(PolicySpecError, match="7 finite joint positions"):
        make_policy("pd:0,1", panda, RATE)
    with pytest.raises(PolicySpecError, match="neither a reference configuration"):
        make_policy("pd:nowhere", panda, RATE)
    soft = make_policy("pd:neutral@5", panda, RATE)  # the natural frequency after '@', rad/s
    assert (soft.kp, soft.kd, soft.name) == (25.0, 10.0, "pd-neutral")
    assert make_policy("pd:0,-0.5,0,-2,0,1.5,0.8@2.5", panda, RATE).kp == 6.25
    for bad in ("pd:neutral@0", "pd:neutral@-3", "pd:neutral@nan", "pd:neutral@fast"):
        with pytest.raises(PolicySpecError, match="natural frequency .* must be a number > 0"):
            make_policy(bad, panda, RATE)


def test_a_directory_spec_is_loaded_as_an_artifact_and_refused_when_it_is_not_one(panda, tmp_path) -> None:
    from tether.policies.artifact import ArtifactError

    with pytest.raises(ArtifactError, match=r"manifest.json is missing \[missing_file\]"):
        make_policy(str(tmp_path), panda, RATE)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(ArtifactError, match="manifest"):
        make_policy(str(tmp_path), panda, RATE)


def test_random_policy_is_seeded_and_bounded(panda) -> None:
    def draws(seed: int) -> np.ndarray:
        p = RandomPolicy(panda, RATE, seed)
        p.reset()
        z = np.zeros(panda.nv)
        return np.array([p.act(Observation(panda.home, z, z, k / RATE, k, panda)) for k in range(200)])

    a = draws(1)
    np.testing.assert_array_equal(a, draws(1))
    assert not np.array_equal(a, draws(2))
    assert (np.abs(a) <= panda.limits.tau_max).all()
    assert len(np.unique(a[:, 0])) == 8  # a new draw every 50 ms: 200 ticks at 500 Hz = 8 draws


def test_sine_reference_goes_past_every_limit(panda) -> None:
    p = SinePolicy(panda)
    t = np.linspace(0, 2 * np.pi / p.omega.min(), 4000)
    q = np.array([p.reference(x)[0] for x in t])
    assert (q.max(axis=0) > panda.limits.q_max).all() and (q.min(axis=0) < panda.limits.q_min).all()
    assert len(set(np.round(p.omega, 9))) == panda.nv  # joints do not reach their limits in step


@pytest.mark.parametrize("name", SUPPORTED)
def test_pd_gains_scaled_by_the_mass_matrix_work_on_every_robot(robot_factory, name) -> None:
    """The policy alone on the twin (no layer): from 0.1 rad off home back to home within 1 s.

    Without joint friction: a PD without integral action stalls against Coulomb friction (z1's
    1-2 Nm on light wrist joints leaves ~0.07 rad), which is not what is tested here."""
    robot = robot_factory(name)
    home = robot.joint_positions(robot.home)
    start = np.clip(home + 0.1, robot.limits.q_min + 0.01, robot.limits.q_max - 0.01)
    twin = MujocoTwin(robot, control_dt=0.002, q0=robot.configuration(start), frictionloss=0.0)
    twin.start()
    policy = PDPolicy(robot, home)
    for k in range(500):
        s = twin.read()
        twin.write(np.clip(policy.act(Observation(s.q, s.dq, s.tau_measured, k * 0.002, k, robot)),
                           -robot.limits.tau_max, robot.limits.tau_max))
    assert np.abs(twin.twin.positions() - home).max() < 2e-3


def test_twin_read_gives_copies_of_this_steps_state_and_write_refuses_non_finite(panda) -> None:
    """read() takes the state through views kept from MjData (and basic slices where the joints are
    contiguous): it must be the current state, in copies the caller may change."""
    from tether.runtime.mujoco_backend import _as_slice

    assert _as_slice(np.array([2, 3, 4])) == slice(2, 5)
    np.testing.assert_array_equal(_as_slice(np.array([0, 2, 3])), [0, 2, 3])
    robot = panda
    tw = MujocoTwin(robot, control_dt=0.002)
    tw.start()
    for _ in range(3):
        tw.write(np.full(robot.nv, 2.0))
        s = tw.read()
        d = tw.data
        np.testing.assert_array_equal(s.q, d.qpos[tw.twin.qpos_adr])
        np.testing.assert_array_equal(s.dq, d.qvel[tw.twin.dof_adr])
        np.testing.assert_array_equal(s.tau_measured, d.qfrc_actuator[tw.twin.dof_adr])
        assert s.stamp == d.time
    s.q[:] = 99.0
    s.dq[:] = 99.0
    assert not np.any(tw.read().q == 99.0) and not np.any(tw.read().dq == 99.0)
    for bad in (np.r_[np.zeros(robot.nv - 1), np.nan], np.r_[np.inf, np.zeros(robot.nv - 1)], np.zeros(3)):
        with pytest.raises(BackendFault, match="refused torque command"):
            tw.write(bad)


def test_intervention_counts_do_not_depend_on_the_loops_bound_on_distinct_active_sets(panda, monkeypatch) -> None:
    """The loop counts ticks per tuple of active names and folds them into per-name counts when it
    has seen ACTIVE_SETS_MAX tuples: the counts must be the same whenever the fold happens."""
    import tether.runtime.tick as tick_mod

    def run() -> dict[str, int]:
        loop = make_run(panda, SinePolicy(panda), rate=SINE_RATE, monitor=False)
        return loop.run(duration_s=2.0).interventions

    full = run()
    monkeypatch.setattr(tick_mod, "ACTIVE_SETS_MAX", 2)
    folded = run()
    assert folded == full and full["total"] > 100 and len(full) > 5
