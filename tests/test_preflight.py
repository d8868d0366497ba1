"""The pre-flight check of real-time runs and the stop on sustained overruns (runtime/preflight.py,
runtime/loop.py's OverrunGuard): a rate the machine cannot hold is refused before anything moves,
and a run whose ticks start overrunning stops (category 2, cause ``overrun``, naming the stage).

The slow policies sleep: a sleep lasts at least as long as asked on any machine, however loaded,
so the verdicts do not depend on the machine's speed."""

from __future__ import annotations

import json
import time
import uuid

import can
import numpy as np
import pytest

from tether.policies import builtin
from tether.runtime.loop import ControlLoop, OverrunGuard, RealTimeClock
from tether.runtime.mujoco_backend import MujocoTwin
from tether.runtime.policy import Observation, Policy
from tether.runtime.preflight import PreflightRefused, candidate_rates, preflight
from tether.runtime.recording import read_recording
from tether.safety import SafetyConfig, SafetyLayer
from tether.tools.cli import main

SLEEP_S = 1.5e-3  # the slow policy's sleep: 150 % of a 1 kHz period, 37.5 % of a 250 Hz one


class SleepyHold(Policy):
    """``hold`` that sleeps ``sleep_s`` in every call from call ``after`` on."""

    name = "sleepy"

    def __init__(self, robot, rate_hz: float, sleep_s: float, after: int = 0) -> None:
        self.inner = builtin.make_policy("hold", robot, rate_hz)
        self.sleep_s, self.after, self.calls = sleep_s, after, 0

    def reset(self) -> None:
        self.calls = 0
        self.inner.reset()

    def act(self, obs: Observation) -> np.ndarray:
        self.calls += 1
        if self.calls > self.after:
            time.sleep(self.sleep_s)
        return self.inner.act(obs)


@pytest.fixture
def slow_policy_spec(monkeypatch):
    """The spec ``sleepy`` names SleepyHold wherever tether makes a policy from a spec."""
    real = builtin.make_policy

    def make(spec, robot, rate_hz, seed=0):
        return SleepyHold(robot, rate_hz, SLEEP_S) if spec == "sleepy" else real(spec, robot, rate_hz, seed)

    monkeypatch.setattr(builtin, "make_policy", make)
    return "sleepy"


def _check_suggestion(line: str, share: float = 0.5) -> None:
    """The refusal names the rate the machine holds: one the twin's 1 ms physics step divides whose
    period fits the sleep in the share; or, on a machine so loaded that even the sleep takes longer
    than the share of the slowest period, says that no rate down to 100 Hz is held."""
    if "this machine holds no rate down to 100 Hz" in line:
        p99 = float(line.split("no rate down to 100 Hz (p99 ")[1].split()[0])
        assert p99 > share * 1e4  # (at 100 Hz, the write's physics for 10 ms included: over half the period)
        return
    rate = float(line.split("this machine holds --rate ")[1].split()[0])
    assert rate in candidate_rates(0.001) and rate < 1000 and share / rate >= SLEEP_S


def test_a_rate_the_machine_cannot_hold_is_refused_before_anything_moves(tmp_path, capsys, slow_policy_spec) -> None:
    log = tmp_path / "run.rrd"
    code = main(["deploy", "--robot", "panda", "--policy", slow_policy_spec, "--realtime", "--rate", "1000",
                 "--duration", "2", "--log", str(log)])
    err = capsys.readouterr().err
    assert code == 2
    line = [x for x in err.splitlines() if "pre-flight: at 1000 Hz" in x]
    assert len(line) == 1 and "most of it in the policy stage" in line[0] and "--no-preflight" in line[0]
    assert "Traceback" not in err
    _check_suggestion(line[0])
    assert not log.exists()  # nothing written (and nothing was built to move)


def test_a_refused_can_run_sends_no_frame(capsys, slow_policy_spec) -> None:
    channel = f"preflight-{uuid.uuid4().hex[:8]}"
    listener = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    try:
        code = main(["deploy", "--robot", "double_pendulum", "--backend", "can", "--motors", "double_pendulum",
                     "--channel", channel, "--policy", slow_policy_spec, "--rate", "1000", "--duration", "1",
                     "--no-log"])
        err = capsys.readouterr().err
        line = [x for x in err.splitlines() if "pre-flight: at 1000 Hz" in x]
        assert code == 2 and len(line) == 1
        _check_suggestion(line[0])
        assert listener.recv(timeout=0.2) is None  # not a frame: no motor was enabled
    finally:
        listener.shutdown()


def test_the_preflight_reports_what_it_measured(panda) -> None:
    rate = 100.0
    result = preflight(panda, SleepyHold(panda, rate, SLEEP_S), rate, seconds=0.5)
    d = result.as_dict()
    assert d["ticks"] == 50 and d["control_p99_us"] >= SLEEP_S * 1e6 and d["period_us"] == pytest.approx(1e4)
    assert d["costliest_stage"] == "policy" and d["stage_p99_us"]["policy"] >= SLEEP_S * 1e6
    assert d["ok"] == (d["control_p99_us"] <= 0.5 * 1e4)


def _summary(stage_us: list[list[float]]):
    """A RunSummary of a simulated run whose ticks took these control-stage times (us)."""
    from tether.runtime.loop import RunSummary
    from tether.runtime.tick import stages

    ns = np.array([[*row, 1.0] for row in stage_us]) * 1e3  # + the record stage
    return RunSummary(ticks=len(ns), rate_hz=None, overruns=0, tick_us=None, stage_us={}, interventions={},
                      stops=[], violations=None, log=None, tick_stage_ns=ns.astype(np.int64), stages=stages(False))


def test_the_suggested_rate_is_the_highest_whose_estimate_fits_the_share() -> None:
    """The arithmetic on given stage times (no timing): p99 of read + policy + safety, plus the write
    (scaled with the period where it steps one period of physics)."""
    from tether.runtime.preflight import assess

    rows = [[10.0, 300.0, 100.0, 100.0]] * 99 + [[10.0, 900.0, 100.0, 100.0]] * 2  # p99 control 1110 us
    r = assess(_summary(rows), 1000.0, candidates=candidate_rates(0.001))
    assert not r.ok and r.costliest_stage == "policy" and r.control_p99_us == pytest.approx(1110.0)
    assert r.max_rate_hz == 250.0  # 500 Hz: 1.11 ms > 1 ms; 250 Hz: 1.11 ms <= 2 ms
    # the write steps 4x the physics at 250 Hz: 1010 + 400 us <= 2 ms still
    r = assess(_summary(rows), 1000.0, candidates=candidate_rates(0.001), write_scales_with_period=True)
    assert r.max_rate_hz == 250.0
    slow_write = [[10.0, 100.0, 100.0, 700.0]] * 100  # physics 700 us per 1 ms period: 2.8 ms at 250 Hz
    r = assess(_summary(slow_write), 1000.0, candidates=candidate_rates(0.001), write_scales_with_period=True)
    assert r.costliest_stage == "write" and r.max_rate_hz is None  # slower rates step more physics
    assert "this machine holds no rate down to 100 Hz" in r.message()
    r = assess(_summary(slow_write), 1000.0, candidates=candidate_rates(0.001))
    assert r.max_rate_hz == 500.0  # a bus exchange does not grow with the period
    assert "this machine holds --rate 500" in r.message() and "most of it in the write stage" in r.message()
    with pytest.raises(PreflightRefused):
        r.check()


def test_no_preflight_runs_with_a_warning_in_the_summary_and_the_recording(tmp_path, capsys) -> None:
    log = tmp_path / "run.rrd"
    code = main(["deploy", "--robot", "panda", "--policy", "hold", "--realtime", "--rate", "250", "--duration",
                 "0.2", "--no-preflight", "--log", str(log), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code in (0, 1)  # 1 only if this machine stalled for sustained overruns
    assert out["preflight"]["skipped"] and "pre-flight skipped" in out["preflight"]["warning"]
    rec = read_recording(log)
    assert rec.info["preflight"]["skipped"]
    assert any(e.level == "WARN" and "pre-flight skipped (--no-preflight)" in e.text for e in rec.events)
    code = main(["deploy", "--robot", "panda", "--policy", "hold", "--realtime", "--rate", "250", "--duration",
                 "0.2", "--no-preflight", "--no-log"])
    assert "WARNING: pre-flight skipped" in capsys.readouterr().out


def test_a_run_whose_ticks_start_overrunning_stops_with_cause_overrun_naming_the_stage(panda) -> None:
    rate, after = 100.0, 5
    backend = MujocoTwin(panda, control_dt=1 / rate)
    # sleeps two periods from tick 5 on: every tick from then on overruns, on any machine. Its own
    # budget and the layer's watchdog are out of the way (1 s): the loop's overrun guard is what
    # stops it. The guard counts only runs of 3 (a loaded machine's scattered stalls must not trip
    # it before tick 5)
    layer = SafetyLayer(panda, SafetyConfig(watchdog_timeout=1.0), dt=1 / rate)
    policy = SleepyHold(panda, rate, 2.0 / rate, after=after)
    loop = ControlLoop(backend, policy, layer, rate, clock=RealTimeClock(rate), policy_budget_s=1.0,
                       stop_timeout_s=0.3, handle_signals=False,
                       overrun_guard=OverrunGuard(rate, max_fraction=0.5, max_consecutive=3))
    s = loop.run(duration_s=5.0)
    overrun = [st for st in s.stops if st["cause"] == "overrun"]
    assert len(overrun) == 1 and overrun[0]["category"] == 2
    assert overrun[0]["tick"] >= after
    assert "policy stage" in overrun[0]["reason"] and "sustained overruns at 100 Hz: 3 ticks in a row overran" \
        in overrun[0]["reason"]
    assert layer.stop_state is not None and layer.stop_state.cause == "overrun"
    assert s.ticks < 5.0 * rate / 2  # it ended after the stop, long before its 5 s


def test_overrun_guard_rules() -> None:
    g = OverrunGuard(1000.0)  # more than 10 in any 1000 ticks, or 3 in a row
    assert g.window_ticks == 1000 and g.max_in_window == 10
    assert g.overran(5) is None and g.overran(6) is None
    assert "3 ticks in a row" in g.overran(7)
    g.start()
    for k in range(0, 2000, 100):  # one in 100: 1 %, never more
        assert g.overran(k) is None
    g.start()
    whys = [g.overran(k) for k in range(0, 1100, 100)] + [g.overran(k) for k in (1105, 1150)]
    assert whys[:-1] == [None] * 12 and "11 of the last 1000 ticks" in whys[-1]
    with pytest.raises(ValueError, match="overruns in a row"):
        OverrunGuard(500.0, max_consecutive=0)


def test_simulated_runs_have_no_overrun_guard(panda) -> None:
    """Simulated time never overruns, whatever the policy costs: the guard only watches real time."""
    rate = 500.0
    loop = ControlLoop(MujocoTwin(panda, control_dt=1 / rate), SleepyHold(panda, rate, 3e-3),
                       SafetyLayer(panda, dt=1 / rate), rate, policy_budget_s=1.0, handle_signals=False)
    s = loop.run(ticks=20)
    assert s.overruns == 0 and not s.stops
