"""The fixed-rate control loop: runs the tick (:mod:`tether.runtime.tick`), then waits for the deadline.

Each tick is :class:`~tether.runtime.tick.ControlTick` (read -> policy -> safety -> write) and its
:class:`~tether.runtime.tick.Bookkeeping` (monitor, record); the loop adds what needs a clock:
signals and the end of the run, the slack before the deadline (queued events, the recorder's
sends, GC, progress) and the wait.

Timing (as ros2_control does it):

- Deadlines are absolute: tick k is released at ``t0 + k * period`` (integer nanoseconds), never
  ``previous + period``, so nothing accumulates over a long run.
- An overrun is a tick that finishes after its deadline (the next tick's release). It is counted,
  logged, and the loop skips ahead to the next whole period boundary: no burst of catch-up ticks.
  A simulated plant is told (``backend.advance(periods)``, timed in the next tick's read): it runs
  the skipped periods with the last torque held, as real actuators would.
- :class:`RealTimeClock` sleeps until ``spin_s`` (default 250 us) before the deadline and spins for
  the rest (Linux wakes a sleeper 50-100 us late; ``spin_s`` = the period never sleeps);
  :class:`SimulatedClock` releases the next tick at once and its time advances by exactly one
  period per tick (sim runs, tests).
- Stage times (:func:`~tether.runtime.tick.stages`: read, policy, safety, write, record, and monitor
  when a violation monitor is attached) and the tick total go into preallocated arrays; the summary
  gives p50/p99/max in us. The tick total is the compute time of the tick; the recorder's batch
  sending (``service``) runs afterwards in the slack before the deadline, bounded so that it leaves
  a guard, and is reported on its own.

Nothing a policy does takes the loop down (the tick's guard): an exception, late answers (over
``policy_budget_s`` on ``policy_late_ticks`` consecutive ticks: wall time in real time, CPU time
with the simulated clock; a single late answer, as one preemption by the OS causes, is counted, not
a stop) or a bad vector (NaN, wrong shape: the safety layer's input guard) ends in the safety
layer's stop for the cause ``invalid_command``, with the reason logged. A
:class:`~tether.runtime.backend.BackendFault` from read/write is ``layer.fault(reason)``; a tick
without a state feeds the layer no state, so it brakes (blind stop).

SIGINT/SIGTERM during :meth:`ControlLoop.run`: a controlled stop (the configured category for the
cause ``user``, 2 by default) is latched and the loop keeps ticking until the stop reaches rest (at
most ``stop_timeout_s``); a second signal escalates to category 0. Then the recording is flushed and
closed (complete, with footer) before the previous signal handlers are restored.
"""

from __future__ import annotations

import abc
import collections
import contextlib
import gc
import math
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from tether.robots.errors import TetherError

from .backend import Backend, BackendFault, PeriodicBackend
from .cpu_latency import CpuLatencyRequest
from .policy import Observation, Policy
from .recorder import OVERRUN_PREFIX, format_unlogged_events
from .tick import Bookkeeping, ControlTick, stages

if TYPE_CHECKING:
    from tether.safety import SafetyLayer

    from .monitor import ViolationMonitor
    from .recorder import Recorder

RATE_MIN_HZ, RATE_MAX_HZ = 100.0, 1000.0
#: at most this many overrun / policy-error / fault events per run go to the recording (each is a send;
#: a run that overruns every tick must not spend its slack logging that); the rest is counted in one event
MAX_EVENTS_PER_KIND = 10_000
#: the longest run (ticks, the stop phase included): the loop keeps every tick's stage times for the
#: summary's percentiles, ~72 bytes a tick (50 M ticks: ~14 h at 1 kHz, 3.6 GB)
MAX_RUN_TICKS = 50_000_000


class LoopConfigError(TetherError, ValueError):
    """A control-loop argument that cannot work (rate out of range, mismatched periods, ...)."""


def check_rate(rate_hz: float) -> float:
    """The rate as float, or LoopConfigError unless RATE_MIN_HZ <= rate <= RATE_MAX_HZ."""
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, int | float) or not math.isfinite(rate_hz):
        raise LoopConfigError(f"rate must be a number in Hz, got {rate_hz!r}")
    if not RATE_MIN_HZ <= rate_hz <= RATE_MAX_HZ:
        raise LoopConfigError(f"rate {rate_hz:g} Hz is outside {RATE_MIN_HZ:g}-{RATE_MAX_HZ:g} Hz")
    return float(rate_hz)


def duration_ticks(duration_s: float, rate_hz: float) -> int:
    """Ticks of a run of ``duration_s`` at ``rate_hz``: at least one."""
    return max(1, math.ceil(duration_s * rate_hz - 1e-9))


def stop_phase_ticks(stop_timeout_s: float, rate_hz: float) -> int:
    """Ticks a stop may take to reach rest: at least one, in which it is applied."""
    return max(1, math.ceil(stop_timeout_s * rate_hz - 1e-9))


def check_run_length(ticks: int, stop_ticks: int, rate_hz: float) -> None:
    """LoopConfigError if a run of ``ticks`` plus a stop phase of ``stop_ticks`` exceeds
    :data:`MAX_RUN_TICKS` (the loop preallocates every tick's timing)."""
    if ticks + stop_ticks + 2 > MAX_RUN_TICKS:
        raise LoopConfigError(
            f"a run of {ticks} ticks and a stop phase of {stop_ticks} is longer than the loop's {MAX_RUN_TICKS} "
            f"ticks ({MAX_RUN_TICKS / rate_hz / 3600:.1f} h at {rate_hz:g} Hz): it keeps every tick's timing")


@contextlib.contextmanager
def _gc_paused() -> Any:
    """Python's cyclic GC off for the run: a full collection of tether's heap (numba, MuJoCo,
    Pinocchio, Rerun objects) lasts many control periods: that many overruns. What exists
    is frozen (never scanned again), the loop collects the young generation itself in its slack time
    once a second; afterwards everything is as before."""
    enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if enabled:
            gc.enable()


# ------------------------------------------------------------------------ clocks


class Clock(abc.ABC):
    """Tick release times on an absolute grid ``k * period``; see the module doc."""

    realtime = False
    cpu_latency: CpuLatencyRequest | None = None  # a PM QoS request the clock holds while it runs

    def __init__(self, rate_hz: float) -> None:
        self.rate_hz = float(rate_hz)
        self.period_ns = round(1e9 / self.rate_hz)
        self.period_s = self.period_ns * 1e-9
        self.index = 0  # period index of the current tick's release
        self.overruns = 0  # ticks that finished after their deadline
        self.skipped = 0  # whole periods skipped after overruns

    def start(self) -> None:
        self.index = self.overruns = self.skipped = 0

    def stop(self) -> None:  # noqa: B027 - optional hook, most clocks hold nothing
        """The run is over (the loop calls it however the run ended): release what ``start`` took."""

    @abc.abstractmethod
    def now(self) -> float:
        """Seconds since start on this clock's timeline."""

    def release(self) -> float:
        """The current tick's release time (s since start)."""
        return self.index * self.period_s

    @abc.abstractmethod
    def slack(self) -> float:
        """Seconds left until the current tick's deadline."""

    @abc.abstractmethod
    def wait(self) -> int:
        """Wait for the next release. Returns the periods skipped: 0 on time, >= 1 after an overrun."""


class SimulatedClock(Clock):
    """Time advances by one period per tick, as fast as the loop runs."""

    def now(self) -> float:
        return self.index * self.period_s

    def slack(self) -> float:
        return self.period_s

    def wait(self) -> int:
        self.index += 1
        return 0


class RealTimeClock(Clock):
    """Wall-clock deadlines from ``time.perf_counter_ns``: sleep, then spin the last ``spin_s``.

    From ``start`` to ``stop`` it holds a PM QoS request that keeps every CPU's wake-up latency
    within ``cpu_latency_us`` (default 0: idle CPUs poll instead of halting; None: no request), see
    :mod:`tether.runtime.cpu_latency`. Where it cannot be held (no permission), ``cpu_latency.status``
    says why and nothing else changes.
    """

    realtime = True

    def __init__(self, rate_hz: float, spin_s: float = 250e-6, cpu_latency_us: int | None = 0) -> None:
        super().__init__(rate_hz)
        self.spin_ns = int(spin_s * 1e9)
        self.t0_ns = 0
        self.cpu_latency = CpuLatencyRequest(cpu_latency_us) if cpu_latency_us is not None else None

    def start(self) -> None:
        super().start()
        if self.cpu_latency is not None:
            self.cpu_latency.acquire()
        self.t0_ns = time.perf_counter_ns()

    def stop(self) -> None:
        if self.cpu_latency is not None:
            self.cpu_latency.release()

    def now(self) -> float:
        return (time.perf_counter_ns() - self.t0_ns) * 1e-9

    def slack(self) -> float:
        return (self.t0_ns + (self.index + 1) * self.period_ns - time.perf_counter_ns()) * 1e-9

    def wait(self) -> int:
        P, t0 = self.period_ns, self.t0_ns
        nxt = self.index + 1
        now = time.perf_counter_ns()
        skipped = 0
        if now > t0 + nxt * P:  # finished after its deadline: skip to the next period boundary
            k = int((now - t0) // P + 1)
            skipped = k - nxt  # >= 1
            self.overruns += 1
            self.skipped += skipped
            nxt = k
        target = t0 + nxt * P
        remaining = target - now
        if remaining > self.spin_ns:
            time.sleep((remaining - self.spin_ns) * 1e-9)
        while time.perf_counter_ns() < target:
            pass
        self.index = nxt
        return skipped


# ------------------------------------------------------------------------ sustained overruns


class OverrunGuard:
    """When overruns are sustained, a real-time run must stop (the layer's barriers assume each torque
    is held for one period): more than ``max_fraction`` of the ticks of any ``window_s`` window, or
    ``max_consecutive`` ticks in a row, finished after their deadline.

    :meth:`overran` is told each tick that overran; it returns why the overruns are sustained, else None.
    """

    def __init__(self, rate_hz: float, window_s: float = 1.0, max_fraction: float = 0.01,
                 max_consecutive: int = 3) -> None:
        if not (window_s > 0 and math.isfinite(window_s)):
            raise LoopConfigError(f"overrun window must be > 0 s, got {window_s!r}")
        if not 0 <= max_fraction < 1:
            raise LoopConfigError(f"overrun fraction must be in [0, 1), got {max_fraction!r}")
        if not (isinstance(max_consecutive, int) and max_consecutive >= 1):
            raise LoopConfigError(f"overruns in a row must be an integer >= 1, got {max_consecutive!r}")
        self.window_ticks = max(1, round(window_s * rate_hz))
        self.window_s, self.max_fraction, self.max_consecutive = float(window_s), float(max_fraction), max_consecutive
        self.max_in_window = math.floor(max_fraction * self.window_ticks + 1e-9)  # more than this: sustained
        self.recent: collections.deque[int] = collections.deque()  # ticks that overran in the window
        self._run, self._last = 0, -2

    def start(self) -> None:
        self.recent.clear()
        self._run, self._last = 0, -2

    def overran(self, k: int) -> str | None:
        """Tick ``k`` overran: why the overruns are now sustained, or None."""
        self._run = self._run + 1 if k == self._last + 1 else 1
        self._last = k
        recent = self.recent
        recent.append(k)
        while recent[0] <= k - self.window_ticks:
            recent.popleft()
        if self._run >= self.max_consecutive:
            return f"{self._run} ticks in a row overran"
        if len(recent) > self.max_in_window:
            return (f"{len(recent)} of the last {self.window_ticks} ticks overran (more than "
                    f"{self.max_fraction * 100:g} % in {self.window_s:g} s)")
        return None


# ------------------------------------------------------------------------ summary


def _percentiles_us(x: np.ndarray) -> dict[str, float] | None:
    if not len(x):
        return None
    p50, p99 = np.percentile(x, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(np.max(x))}


@dataclass
class RunSummary:
    """What a run did. ``as_dict()`` is the ``tether deploy --json`` object (exactly its keys)."""

    ticks: int
    rate_hz: float | None  # achieved, on the clock's timeline
    overruns: int
    tick_us: dict[str, float] | None
    stage_us: dict[str, dict[str, float]]
    interventions: dict[str, int]  # constraint -> ticks active (only those that were), plus "total"
    stops: list[dict[str, Any]]  # {category, reason, tick} in order
    violations: dict[str, int] | None  # the monitor's counts (None without a monitor)
    log: str | None
    # not in the JSON: context for people and tests
    interrupted: str | None = None  # "SIGINT" / "SIGTERM" when a signal ended the run
    nominal_rate_hz: float = 0.0
    realtime: bool = False
    skipped_periods: int = 0
    duration_s: float = 0.0  # clock time covered by the ticks (s)
    wall_s: float = 0.0  # wall time of the run (s)
    sim_s: float = 0.0  # backend time advanced (s)
    stop_reached_rest: bool | None = None  # after an interrupt / end-of-run stop
    policy_errors: int = 0
    policy_late: int = 0  # policy calls over their budget (a stop after policy_late_ticks in a row)
    faults: int = 0
    margins: dict[str, float] | None = None
    first_violations: dict[str, str] = field(default_factory=dict)
    service_us: dict[str, float] | None = None
    mean_us: dict[str, float] = field(default_factory=dict)  # per stage, "service" and "tick" (us)
    stop_times_s: list[float] = field(default_factory=list)  # clock time of each stop in ``stops`` (s)
    cpu_latency: str | None = None  # real time: the PM QoS request's status during the run (RealTimeClock)
    #: the control part (read -> policy -> safety -> write) of each tick, and its bookkeeping
    #: (monitor, record, and the slack's sends and progress), p50/p99/max in us
    control_us: dict[str, float] | None = None
    bookkeeping_us: dict[str, float] | None = None
    #: every tick's stage times (ns), one row per tick in ``stages`` order (the pre-flight and the bench read it)
    tick_stage_ns: np.ndarray | None = None
    stages: tuple[str, ...] = ()

    @property
    def realtime_factor(self) -> float | None:
        return self.sim_s / self.wall_s if self.wall_s > 0 else None

    def as_dict(self) -> dict[str, Any]:
        return {"ticks": self.ticks, "rate_hz": self.rate_hz, "overruns": self.overruns, "tick_us": self.tick_us,
                "stage_us": self.stage_us, "interventions": self.interventions, "stops": self.stops,
                "violations": self.violations, "log": self.log, "control_us": self.control_us,
                "bookkeeping_us": self.bookkeeping_us}


# ------------------------------------------------------------------------ the loop


@dataclass
class _Run:
    """One run's state between ticks: its end, the stop phase, the slack's and the summary's figures."""

    n_target: int  # ticks, or clock periods
    by_ticks: bool
    cap: int  # ticks at most, the stop phase included
    n_stages: int
    handled_signals: int = 0
    interrupted: str | None = None
    stopping: bool = False  # an interrupt / end-of-run stop is running down
    stop_until: int = 0  # clock index by which it must have reached rest
    reached_rest: bool | None = None
    overshoot_s: float = 0.0  # how far recorder sends ran past their budget, decaying (s)
    next_progress: float = 0.0
    gc_every: int = 1  # ticks between young-generation collections (1 s)
    wall0: float = 0.0
    sim0: float = 0.0
    cpu_latency: str | None = None
    overrun_stage: str | None = None  # the stage named by a sustained-overrun stop
    events: dict[str, int] = field(default_factory=lambda: {"overrun": 0, "policy": 0, "fault": 0})

    def __post_init__(self) -> None:
        self.stage_ns = np.zeros((self.cap, self.n_stages), dtype=np.int64)
        self.control_ns = np.zeros(self.cap, dtype=np.int64)
        self.total_ns = np.zeros(self.cap, dtype=np.int64)
        self.service_ns = np.zeros(self.cap, dtype=np.int64)
        self.t_tick = np.zeros(self.cap)


@dataclass
class Progress:
    """Passed to the progress callback about once per ``progress_every_s``."""

    tick: int
    time_s: float
    interventions: int
    overruns: int
    stop: str | None


class ControlLoop:
    """Runs ``policy`` on ``backend`` through ``safety_layer`` at ``rate_hz`` (100-1000 Hz).

    Args:
        recorder: a :class:`~tether.runtime.recorder.Recorder` built with ``rate_hz`` and the
            :func:`constraint_names` of the robot (``deferred_send=True`` for real time); ``run``
            closes it at the end (one recording per run).
        monitor: a :class:`~tether.runtime.monitor.ViolationMonitor`; with the MuJoCo twin it sees every
            physics substep (the backend's ``on_substep``) and the hulls after every tick.
        clock: :class:`SimulatedClock` (default) or :class:`RealTimeClock` at ``rate_hz``.
        policy_budget_s: a policy call longer than this (s) is late (default: half the period); wall
            time (perf_counter) in real time, the policy's CPU time with the simulated clock.
        policy_late_ticks: this many late policy calls in a row stop the robot (default 3); each late
            call is counted (``RunSummary.policy_late``) and its answer still goes through the layer.
        stop_timeout_s: after an interrupt, tick at most this long (s, > 0: at least the tick that
            applies the stop) for the stop to reach rest.
        stop_at_end: at the end of the duration, stop (cause ``user``) and tick until at rest, instead
            of ending with the last command applied (a hardware backend wants this).
        progress: called about every ``progress_every_s`` of clock time, in the slack time.
        overrun_guard: in real time, sustained overruns (:class:`OverrunGuard`, default: more than
            1 % of the ticks of any 1 s, or 3 in a row) latch the stop configured for the cause
            ``overrun`` (category 2 by default), naming the stage that took the time; the loop then
            ticks until the stop reaches rest and ends. None: overruns are only counted.
    """

    def __init__(self, backend: Backend, policy: Policy, safety_layer: SafetyLayer, rate_hz: float,
                 recorder: Recorder | None = None, monitor: ViolationMonitor | None = None,
                 clock: Clock | None = None, *, policy_budget_s: float | None = None,
                 policy_late_ticks: int = 3, stop_timeout_s: float = 5.0, stop_at_end: bool = False,
                 progress: Callable[[Progress], None] | None = None, progress_every_s: float = 1.0,
                 service_guard_s: float | None = None, handle_signals: bool = True,
                 overrun_guard: OverrunGuard | None | str = "default") -> None:
        self.rate_hz = check_rate(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.clock = clock if clock is not None else SimulatedClock(self.rate_hz)
        if abs(self.clock.rate_hz - self.rate_hz) > 1e-9 * self.rate_hz:
            raise LoopConfigError(f"clock runs at {self.clock.rate_hz:g} Hz, loop at {self.rate_hz:g} Hz")
        if abs(safety_layer.dt - self.period_s) > 1e-9 * self.period_s:
            raise LoopConfigError(f"safety layer dt {safety_layer.dt:g} s is not the loop period {self.period_s:g} s")
        robot = safety_layer.robot
        if list(backend.robot.joint_names) != list(robot.joint_names):
            raise LoopConfigError(f"backend joints {backend.robot.joint_names} differ from the safety layer's "
                                  f"{robot.joint_names}")
        if not callable(getattr(policy, "act", None)):
            raise LoopConfigError(f"policy {policy!r} has no act(observation) method")
        if recorder is not None and abs(recorder.rate_hz - self.rate_hz) > 1e-9 * self.rate_hz:
            raise LoopConfigError(f"recorder rate {recorder.rate_hz:g} Hz is not the loop rate {self.rate_hz:g} Hz")
        budget = 0.5 * self.period_s if policy_budget_s is None else float(policy_budget_s)
        if not (budget > 0 and math.isfinite(budget)):
            raise LoopConfigError(f"policy budget must be > 0 s, got {policy_budget_s!r}")
        if not (isinstance(policy_late_ticks, int) and policy_late_ticks >= 1):
            raise LoopConfigError(f"policy_late_ticks must be an integer >= 1, got {policy_late_ticks!r}")
        if not (stop_timeout_s > 0 and math.isfinite(stop_timeout_s)):  # 0: a stop that never runs a tick
            raise LoopConfigError(f"stop timeout must be > 0 s, got {stop_timeout_s!r}")
        if isinstance(backend, PeriodicBackend):
            if backend.control_dt is None:
                backend.set_control_period(self.period_s)
            elif abs(backend.control_dt - self.period_s) > 1e-9 * self.period_s:
                raise LoopConfigError(f"backend control period {backend.control_dt:g} s is not the loop period "
                                      f"{self.period_s:g} s")
        self.backend, self.policy, self.layer = backend, policy, safety_layer
        self.robot = robot
        self.recorder, self.monitor = recorder, monitor
        self.policy_budget_s = budget
        self.policy_late_ticks = policy_late_ticks
        self.stop_timeout_s = float(stop_timeout_s)
        self._stop_ticks = stop_phase_ticks(self.stop_timeout_s, self.rate_hz)
        self.stop_at_end = bool(stop_at_end)
        self.progress, self.progress_every_s = progress, float(progress_every_s)
        self.service_guard_s = 0.35 * self.period_s if service_guard_s is None else float(service_guard_s)
        self.handle_signals = handle_signals
        self.overrun_guard = OverrunGuard(self.rate_hz) if overrun_guard == "default" else overrun_guard
        self.stages: tuple[str, ...] = stages(monitor is not None)
        if recorder is not None and tuple(recorder.stages) != self.stages:
            missing = set(self.stages) - set(recorder.stages)
            if missing:
                raise LoopConfigError(f"recorder stages {recorder.stages} lack {sorted(missing)}: build it with "
                                      f"stages={self.stages}")
        # the names are the layer's (its constraints own them); a recorder must have a column for each
        names = list(safety_layer.constraint_names)
        if recorder is not None:
            unknown = [n for n in names if n not in set(recorder.constraint_names)]
            if unknown:
                raise LoopConfigError(f"the recorder has no column for the layer's constraint {unknown[0]!r} "
                                      f"({len(unknown)} missing): build it with the layer's constraint_names")
            names = list(recorder.constraint_names)
        self._constraint_names = names
        self._signals: list[int] = []

    # ------------------------------------------------------------------ signals
    def _on_signal(self, signum: int, _frame: object) -> None:
        self._signals.append(signum)  # acted on at the next tick, from the loop's own thread

    @contextlib.contextmanager
    def _signal_handlers(self) -> Any:
        if not self.handle_signals or threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for s, h in previous.items():
                signal.signal(s, h)

    def request_stop(self, signum: int = signal.SIGINT) -> None:
        """Ask the running loop to stop as if ``signum`` had arrived (thread-safe: appends only)."""
        self._signals.append(signum)

    # ------------------------------------------------------------------ run
    def run(self, duration_s: float | None = None, ticks: int | None = None) -> RunSummary:
        """Run for ``duration_s`` of clock time or exactly ``ticks`` ticks; see the module doc."""
        if (duration_s is None) == (ticks is None):
            raise LoopConfigError("run needs exactly one of duration_s or ticks")
        if ticks is not None:
            if isinstance(ticks, bool) or not isinstance(ticks, int | np.integer) or ticks < 1:
                raise LoopConfigError(f"ticks must be a positive integer, got {ticks!r}")
            n_target, by_ticks = int(ticks), True
        else:
            if not (isinstance(duration_s, int | float) and math.isfinite(duration_s) and duration_s > 0):
                raise LoopConfigError(f"duration must be > 0 s, got {duration_s!r}")
            n_target, by_ticks = duration_ticks(duration_s, self.rate_hz), False
        check_run_length(n_target, self._stop_ticks, self.rate_hz)
        # a signal or request_stop from here on is acted on at the first tick (one from an earlier
        # run of this loop is not)
        self._signals.clear()
        with self._signal_handlers(), _gc_paused():
            try:
                return self._run(n_target, by_ticks)
            finally:
                self.clock.stop()
                try:
                    self.backend.stop()  # first: its shutdown (zero torque, exit motor mode) goes in the log
                finally:
                    if self.recorder is not None:
                        drain = getattr(self.backend, "drain_events", None)
                        if drain is not None:
                            with contextlib.suppress(Exception):
                                for tick, stamp, level, text in drain():
                                    self.recorder.event(tick, stamp, level, text)
                        self.recorder.close()  # footer written: the file is complete however the run ended

    def _fail_safe(self, reason: str, tick: int, stamp: float) -> None:
        """Category 0 without the layer: zero torque, brakes on, the reason logged (best effort)."""
        with contextlib.suppress(Exception):
            self.backend.write(np.zeros(self.robot.nv), brake=True)
        if self.recorder is not None:
            with contextlib.suppress(Exception):
                self.recorder.stop_event(tick, stamp, 0, reason, level="ERROR")

    def _warm_up(self) -> None:
        """First calls outside the timed loop: the safety layer's numba kernels compile or load on
        first use (every code path: see SafetyLayer.warm_up), and a policy may load lazily. In real
        time a first use mid-run is a stall of up to tens of ms that the plant does not wait for."""
        try:
            state = self.backend.read()
        except BackendFault:
            return  # the loop's first read will fault again and stop properly
        with contextlib.suppress(Exception):
            self.policy.act(Observation(state.q, state.dq, state.tau_measured, 0.0, 0, self.robot))
        with contextlib.suppress(Exception):  # a layer that raises does so again in the loop, handled
            self.layer.warm_up(state.q)

    def _run(self, n_target: int, by_ticks: bool) -> RunSummary:
        """The ticks: end conditions, the tick's control part, its bookkeeping, the slack, the wait."""
        backend, layer, rec, mon, clock = self.backend, self.layer, self.recorder, self.monitor, self.clock
        run = _Run(n_target, by_ticks, cap=n_target + self._stop_ticks + 2, n_stages=len(self.stages),
                   next_progress=self.progress_every_s, gc_every=max(1, round(self.rate_hz)))
        twin = getattr(backend, "twin", None) if mon is not None else None  # the monitor checks its hulls
        book = Bookkeeping(self._constraint_names, rec, mon, twin)
        if not backend.started:
            backend.start()
        self._warm_up()
        tick = ControlTick(backend, self.policy, layer, policy_budget_s=self.policy_budget_s,
                           policy_late_ticks=self.policy_late_ticks, realtime=clock.realtime)
        book.watch(tick)
        book.start(layer)
        stage_ns, total_ns, t_tick = run.stage_ns, run.total_ns, run.t_tick
        pc = time.perf_counter_ns
        periodic = isinstance(backend, PeriodicBackend)
        run.wall0, run.sim0 = time.perf_counter(), backend.time
        clock.start()
        run.cpu_latency = clock.cpu_latency.status if clock.cpu_latency is not None else None
        prev_record_ns = 0  # the record stage of the tick before (ns): a tick's is known after it
        guard = self.overrun_guard if clock.realtime else None
        if guard is not None:
            guard.start()
        control_ns = run.control_ns
        skipped = 0
        k = 0
        signals, n_target, cap = self._signals, run.n_target, run.cap
        while k < cap:
            if (len(signals) > run.handled_signals or run.stopping
                    or (k >= n_target if by_ticks else clock.index >= n_target)) and self._run_ends(run, k):
                break
            now = clock.now()
            t_tick[k] = now
            try:
                cmd = tick.run(k, now, skipped if periodic else 0)
            except Exception:
                if tick.layer_failure is not None:  # no safe torque exists: torque off + brakes
                    self._fail_safe(tick.layer_failure, k, tick.stamp)
                    for e in tick.events:  # what led up to it (this tick's policy error, an overrun) is logged too
                        with contextlib.suppress(Exception):
                            self._event(run, *e)
                raise
            st = tick.stamps
            t4 = pc()
            if mon is not None:
                book.check(tick, k)
            t5 = pc()
            # Python floats throughout: a numpy scalar in the tuple costs more here and in append
            su = ((st[1] - st[0]) * 1e-3, (st[2] - st[1]) * 1e-3, (st[3] - st[2]) * 1e-3, (st[4] - st[3]) * 1e-3,
                  prev_record_ns * 1e-3) + (((t5 - t4) * 1e-3,) if mon is not None else ())
            book.record(tick, k, su)
            t6 = pc()
            prev_record_ns = t6 - t5
            if mon is not None:
                stage_ns[k] = (st[1] - st[0], st[2] - st[1], st[3] - st[2], st[4] - st[3], prev_record_ns, t5 - t4)
            else:
                stage_ns[k] = (st[1] - st[0], st[2] - st[1], st[3] - st[2], st[4] - st[3], prev_record_ns)
            total_ns[k] = t6 - st[0]
            control_ns[k] = st[4] - st[0]
            rep = cmd.report
            if run.stopping and rep.mode == "stopped" and (rep.stop is None or rep.stop.category != 1
                                                           or rep.stop.phase == "off"):
                run.reached_rest = True
                k += 1
                break
            self._use_slack(run, tick, book, k, now, t6)
            took_us = (pc() - st[0]) / 1e3
            skipped = clock.wait()
            if skipped:
                tick.events.append(("overrun", "WARN", f"{OVERRUN_PREFIX}: tick {k} took {took_us:.0f} us (period "
                                    f"{self.period_s * 1e6:.0f} us), skipped {skipped} period(s)", k, tick.stamp))
                if guard is not None and not run.stopping:
                    why = guard.overran(k)
                    if why is not None:
                        self._overrun_stop(run, guard, why)
            k += 1
        return self._summary(run, k, tick, book)

    def _overrun_stop(self, run: _Run, guard: OverrunGuard, why: str) -> None:
        """Sustained overruns: the ``overrun`` stop, naming the stage that took the most time in the
        ticks that overran; the loop ticks on until the stop reaches rest."""
        ticks = np.fromiter(guard.recent, dtype=np.int64)
        names = (*self.stages, "service")
        per_stage = np.concatenate([run.stage_ns[ticks].sum(axis=0), [run.service_ns[ticks].sum()]])
        i = int(np.argmax(per_stage))
        stage_us = per_stage[i] / len(ticks) * 1e-3
        reason = (f"sustained overruns at {self.rate_hz:g} Hz: {why}; most of their time in the {names[i]} stage "
                  f"({stage_us:.0f} us per tick of the {self.period_s * 1e6:.0f} us period)")
        layer = self.layer
        layer.stop(layer.config.stop_category["overrun"], reason, "overrun", now=self.clock.now())
        run.stopping, run.stop_until = True, self.clock.index + self._stop_ticks
        run.overrun_stage = names[i]

    def _event(self, run: _Run, kind: str, level: str, text: str, tick: int, stamp: float) -> None:
        """An overrun / policy error / fault to the recording, at most MAX_EVENTS_PER_KIND of a kind."""
        if self.recorder is None:
            return
        run.events[kind] += 1
        if run.events[kind] <= MAX_EVENTS_PER_KIND:
            self.recorder.event(tick, stamp, level, text)

    def _run_ends(self, run: _Run, k: int) -> bool:
        """Signals (a controlled stop, a second one: category 0), the end of the run, the end of the
        stop phase: True when the loop must end before tick ``k``."""
        layer, clock = self.layer, self.clock
        user_cat = layer.config.stop_category["user"]
        while len(self._signals) > run.handled_signals:
            signum = self._signals[run.handled_signals]
            run.handled_signals += 1
            name = signal.Signals(signum).name
            if run.interrupted is None:
                run.interrupted = name
                layer.stop(user_cat, f"interrupted by {name}", "user", now=clock.now())
                run.stopping, run.stop_until = True, clock.index + self._stop_ticks
            else:
                layer.stop(0, f"second {name}: immediate stop", "user", now=clock.now())
        if not run.stopping and (k >= run.n_target if run.by_ticks else clock.index >= run.n_target):
            if not self.stop_at_end:
                return True
            layer.stop(user_cat, "end of run", "user", now=clock.now())
            run.stopping, run.stop_until = True, clock.index + self._stop_ticks
        if run.stopping and clock.index >= run.stop_until:
            run.reached_rest = False
            return True
        return False

    def _use_slack(self, run: _Run, tick: ControlTick, book: Bookkeeping, k: int, now: float, t_done_ns: int) -> None:
        """After the tick, before the deadline: queued events and the recorder's sends (bounded so
        that they leave a guard), the young-generation GC once a second, the progress callback."""
        rec, clock = self.recorder, self.clock
        if rec is not None:
            if tick.events:
                for e in tick.events:
                    self._event(run, *e)
                tick.events.clear()
            # a send may overrun its budget by its own length (ms on a loaded machine): keep a
            # decaying estimate of by how much, and leave that much more of the slack alone
            # (decayed every tick, sends or not: one slow send must not stop logging for good)
            budget = clock.slack() - self.service_guard_s - run.overshoot_s
            run.overshoot_s *= 0.99
            if budget > 50e-6 and rec.pending_sends:
                rec.service(budget)
                run.service_ns[k] = time.perf_counter_ns() - t_done_ns
                run.overshoot_s = max(run.service_ns[k] * 1e-9 - budget, run.overshoot_s)
        if k % run.gc_every == run.gc_every - 1 and clock.slack() > self.service_guard_s + 200e-6:
            gc.collect(0)  # young garbage only; see _gc_paused
        if self.progress is not None and now >= run.next_progress:
            run.next_progress += self.progress_every_s
            self.progress(Progress(k, now, book.any_active, clock.overruns,
                                   self.layer.stop_state.reason if self.layer.stop_state else None))

    def _summary(self, run: _Run, n: int, tick: ControlTick, book: Bookkeeping) -> RunSummary:
        """The run's RunSummary; the events still queued and the counts of those not logged go to the recording."""
        rec, mon, clock = self.recorder, self.monitor, self.clock
        for e in tick.events:
            self._event(run, *e)
        stamp = tick.stamp
        if rec is not None and book.unknown_names:
            rec.event(n - 1, stamp, "WARN",
                      f"constraint names not in the recording's list: {sorted(book.unknown_names)}")
        if rec is not None and mon is not None:
            rec.violation_events(mon.first, mon.counts, self.rate_hz)
        for kind, c in run.events.items():
            if c > MAX_EVENTS_PER_KIND and rec is not None:
                rec.event(n - 1, stamp, "WARN", format_unlogged_events(c - MAX_EVENTS_PER_KIND, kind))
        wall = time.perf_counter() - run.wall0
        stage_ns, total_ns, service_ns, t_tick = run.stage_ns, run.total_ns, run.service_ns, run.t_tick
        stage_us = {s: _percentiles_us(stage_ns[:n, i] * 1e-3) for i, s in enumerate(self.stages)}
        service = _percentiles_us(service_ns[:n] * 1e-3) if rec is not None else None
        if service is not None:
            stage_us["service"] = service
        mean_us = {s: float(stage_ns[:n, i].mean() * 1e-3) for i, s in enumerate(self.stages)} if n else {}
        if n:
            mean_us["tick"] = float(total_ns[:n].mean() * 1e-3)
            mean_us["service"] = float(service_ns[:n].mean() * 1e-3)
        rate = None
        if n >= 2 and t_tick[n - 1] > t_tick[0]:
            rate = (n - 1) / (t_tick[n - 1] - t_tick[0])
        return RunSummary(
            ticks=n, rate_hz=rate, overruns=clock.overruns, tick_us=_percentiles_us(total_ns[:n] * 1e-3),
            stage_us={s: v for s, v in stage_us.items() if v is not None}, interventions=book.interventions(),
            stops=book.stops, violations=dict(mon.counts) if mon is not None else None,
            log=str(rec.path) if rec is not None and rec.path is not None else None, interrupted=run.interrupted,
            nominal_rate_hz=self.rate_hz, realtime=clock.realtime, skipped_periods=clock.skipped,
            duration_s=n * self.period_s + clock.skipped * self.period_s, wall_s=wall,
            sim_s=self.backend.time - run.sim0, stop_reached_rest=run.reached_rest, policy_errors=tick.policy_errors,
            policy_late=tick.policy_late, faults=tick.faults,
            margins=mon.margins.as_dict() if mon is not None else None,
            first_violations=dict(mon.first) if mon is not None else {}, service_us=service, mean_us=mean_us,
            stop_times_s=book.stop_times, cpu_latency=run.cpu_latency,
            control_us=_percentiles_us(run.control_ns[:n] * 1e-3),
            bookkeeping_us=_percentiles_us((total_ns[:n] - run.control_ns[:n] + service_ns[:n]) * 1e-3),
            tick_stage_ns=stage_ns[:n], stages=self.stages,
        )


def make_recorder_stages(monitor: bool) -> Sequence[str]:
    """The stage list a Recorder needs for a loop with/without a violation monitor."""
    return stages(monitor)
