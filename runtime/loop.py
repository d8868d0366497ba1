"""The fixed-rate control loop: read -> policy -> safety -> write -> record, then wait for the deadline.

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
- Stage times (read, policy, safety, write, record, and monitor when a violation monitor is attached)
  and the tick total go into preallocated arrays; the summary gives p50/p99/max in us. The tick
  total is the compute time of the tick; the recorder's batch sending (``service``) runs afterwards
  in the slack before the deadline, bounded so that it leaves a guard, and is reported on its own.

Nothing a policy does takes the loop down: an exception, late answers (over ``policy_budget_s``
on ``policy_late_ticks`` consecutive ticks: wall time in real time, CPU time with the simulated
clock; a single late answer, as one preemption by the OS causes, is counted, not a stop) or a bad
vector (NaN, wrong shape: the safety layer's input guard) ends in the safety layer's stop for the
cause ``invalid_command``, with the reason logged. A :class:`~tether.runtime.backend.BackendFault` from read/write is
``layer.fault(reason)``; a tick without a state feeds the layer no state, so it brakes (blind stop).

SIGINT/SIGTERM during :meth:`ControlLoop.run`: a controlled stop (the configured category for the
cause ``user``, 2 by default) is latched and the loop keeps ticking until the stop reaches rest (at
most ``stop_timeout_s``); a second signal escalates to category 0. Then the recording is flushed and
closed (complete, with footer) before the previous signal handlers are restored.
"""

from __future__ import annotations

import abc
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
from .policies import Observation, Policy
from .recorder import OVERRUN_PREFIX, STAGES, format_unlogged_events

if TYPE_CHECKING:
    from tether.robots import Robot
    from tether.safety import SafeCommand, SafetyLayer

    from .monitor import ViolationMonitor
    from .recorder import Recorder

RATE_MIN_HZ, RATE_MAX_HZ = 100.0, 1000.0
#: at most this many overrun / policy-error / fault events per run go to the recording (each is a send;
#: a run that overruns every tick must not spend its slack logging that); the rest is counted in one event
MAX_EVENTS_PER_KIND = 10_000
#: the longest run (ticks, the stop phase included): the loop keeps every tick's stage times for the
#: summary's percentiles, ~72 bytes a tick (50 M ticks: ~14 h at 1 kHz, 3.6 GB)
MAX_RUN_TICKS = 50_000_000
_MODE_TO_STOP_STATE = {"pass": "running", "filtered": "running", "stopping": "stopping", "stopped": "stopped"}


class LoopConfigError(TetherError, ValueError):
    """A control-loop argument that cannot work (rate out of range, mismatched periods, ...)."""


def check_rate(rate_hz: float) -> float:
    """The rate as float, or LoopConfigError unless RATE_MIN_HZ <= rate <= RATE_MAX_HZ."""
    if isinstance(rate_hz, bool) or not isinstance(rate_hz, int | float) or not math.isfinite(rate_hz):
        raise LoopConfigError(f"rate must be a number in Hz, got {rate_hz!r}")
    if not RATE_MIN_HZ <= rate_hz <= RATE_MAX_HZ:
        raise LoopConfigError(f"rate {rate_hz:g} Hz is outside {RATE_MIN_HZ:g}-{RATE_MAX_HZ:g} Hz")
    return float(rate_hz)


#: distinct tuples of active constraint names the loop keeps a mask and a count for (then it folds
#: the counts into the per-name ones and starts over)
ACTIVE_SETS_MAX = 4096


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


def _add_counts(counts: dict[str, int], set_counts: dict[tuple[str, ...], int]) -> None:
    """Add ticks counted per tuple of active names to the per-name counts (a name once per tuple)."""
    for names, c in set_counts.items():
        for a in dict.fromkeys(names):
            counts[a] = counts.get(a, 0) + c


def constraint_names(robot: Robot) -> list[str]:
    """Every constraint name the safety layer can report for ``robot`` (the recorder's full list)."""
    names = [f"{kind}:{j}:{side}" for kind in ("position", "velocity", "torque", "torque_rate")
             for j in robot.joint_names for side in ("lower", "upper")]
    # a link pair with several geometries is several pairs of one name (the layer reports the name)
    return names + list(dict.fromkeys(f"collision:{p.name}" for p in robot.collision.pairs))


@contextlib.contextmanager
def _gc_paused() -> Any:
    """Python's cyclic GC off for the run: a full collection of tether's heap (numba, MuJoCo,
    Pinocchio, Rerun objects) takes ~100 ms on the dev machine, 100 overruns at 1 kHz. What exists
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

    @property
    def realtime_factor(self) -> float | None:
        return self.sim_s / self.wall_s if self.wall_s > 0 else None

    def as_dict(self) -> dict[str, Any]:
        return {"ticks": self.ticks, "rate_hz": self.rate_hz, "overruns": self.overruns, "tick_us": self.tick_us,
                "stage_us": self.stage_us, "interventions": self.interventions, "stops": self.stops,
                "violations": self.violations, "log": self.log}


# ------------------------------------------------------------------------ the loop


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
    """

    def __init__(self, backend: Backend, policy: Policy, safety_layer: SafetyLayer, rate_hz: float,
                 recorder: Recorder | None = None, monitor: ViolationMonitor | None = None,
                 clock: Clock | None = None, *, policy_budget_s: float | None = None,
                 policy_late_ticks: int = 3, stop_timeout_s: float = 5.0, stop_at_end: bool = False,
                 progress: Callable[[Progress], None] | None = None, progress_every_s: float = 1.0,
                 service_guard_s: float | None = None, handle_signals: bool = True) -> None:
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
        self.stages: tuple[str, ...] = STAGES + (("monitor",) if monitor is not None else ())
        if recorder is not None and tuple(recorder.stages) != self.stages:
            missing = set(self.stages) - set(recorder.stages)
            if missing:
                raise LoopConfigError(f"recorder stages {recorder.stages} lack {sorted(missing)}: build it with "
                                      f"stages={self.stages}")
        # the recorder takes the stage times as a tuple in this order (cheaper than a dict per tick)
        self._stages_in_order = recorder is not None and tuple(recorder.stages) == self.stages
        names = recorder.constraint_names if recorder is not None else constraint_names(robot)
        self._constraint_index = {n: i for i, n in enumerate(names)}
        self._signals: list[int] = []
        self._tick = 0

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
        backend, layer, policy, rec, mon, clock = (self.backend, self.layer, self.policy, self.recorder,
                                                   self.monitor, self.clock)
        robot = self.robot
        nv = robot.nv
        cap = n_target + self._stop_ticks + 2
        n_st = len(self.stages)
        in_order = self._stages_in_order
        stage_ns = np.zeros((cap, n_st), dtype=np.int64)
        total_ns = np.zeros(cap, dtype=np.int64)
        service_ns = np.zeros(cap, dtype=np.int64)
        t_tick = np.zeros(cap)
        counts: dict[str, int] = {}
        any_active = 0
        stops: list[dict[str, Any]] = []
        stop_times: list[float] = []
        events = {"overrun": 0, "policy": 0, "fault": 0}
        policy_errors = faults = policy_late = late_run = 0
        unknown_names: set[str] = set()
        inv_cat = layer.config.stop_category["invalid_command"]
        user_cat = layer.config.stop_category["user"]
        budget_ns = int(self.policy_budget_s * 1e9)
        nan_v = np.full(nv, np.nan)
        mask: np.ndarray | None = None  # this tick's active constraints as a mask over the names
        set_masks: dict[tuple[str, ...], np.ndarray] = {}  # a tuple of active names -> its mask (read only)
        set_counts: dict[tuple[str, ...], int] = {}  # ... -> ticks it was the active set
        index = self._constraint_index
        twin = getattr(backend, "twin", None) if mon is not None else None
        gc_every = max(1, round(self.rate_hz))  # ticks between young-generation collections (1 s)

        def event(kind: str, level: str, text: str, tick: int, stamp: float) -> None:
            if rec is None:
                return
            events[kind] += 1
            if events[kind] <= MAX_EVENTS_PER_KIND:
                rec.event(tick, stamp, level, text)

        if not backend.started:
            backend.start()
        if mon is not None and hasattr(backend, "on_substep"):
            backend.on_substep = lambda tw: mon.check_state(tw, self._tick)  # type: ignore[attr-defined]
        self._warm_up()
        reset_problem = None
        try:
            policy.reset()
        except Exception as exc:  # as a raising act: the stop handles it, from the first tick
            reset_problem = f"policy reset raised {exc!r}"
        handled_signals = 0
        interrupted: str | None = None
        stopping = False  # an interrupt / end-of-run stop is running down
        stop_until = 0  # clock index by which it must have reached rest
        reached_rest: bool | None = None
        last_stop = layer.stop_state
        prev_cmd: np.ndarray | None = None
        stamp = backend.time
        q_last, dq_last = nan_v, nan_v
        started = False
        next_progress = self.progress_every_s
        pc = time.perf_counter_ns
        # The budget is wall time in real time (what the deadline sees); with the simulated clock it is
        # the policy's CPU time, so other processes preempting the loop do not stop a sim run.
        realtime = clock.realtime
        cpu = pc if realtime else time.thread_time_ns
        wall0 = time.perf_counter()
        sim0 = backend.time
        periodic = isinstance(backend, PeriodicBackend)
        skipped = 0
        # events (overruns, policy errors, faults) are sent in the slack, not on the way to the deadline
        later: list[tuple[str, str, str, int, float]] = []
        overshoot_s = 0.0  # how far recorder sends ran past their budget, decaying (s)
        clock.start()
        cpu_latency = clock.cpu_latency.status if clock.cpu_latency is not None else None
        prev_record_ns = 0  # the record stage of the tick before (ns)
        k = 0
        while k < cap:
            # ---------------------------------------------------------- end conditions, signals
            while len(self._signals) > handled_signals:  # each one: a second escalates to category 0
                signum = self._signals[handled_signals]
                handled_signals += 1
                name = signal.Signals(signum).name
                if interrupted is None:
                    interrupted = name
                    layer.stop(user_cat, f"interrupted by {name}", "user", now=clock.now())
                    stopping, stop_until = True, clock.index + self._stop_ticks
                else:
                    layer.stop(0, f"second {name}: immediate stop", "user", now=clock.now())
            if not stopping and (k >= n_target if by_ticks else clock.index >= n_target):
                if not self.stop_at_end:
                    break
                layer.stop(user_cat, "end of run", "user", now=clock.now())
                stopping, stop_until = True, clock.index + self._stop_ticks
            if stopping and clock.index >= stop_until:
                reached_rest = False
                break
            self._tick = k
            # ---------------------------------------------------------- read
            t0 = pc()
            if skipped and periodic:
                backend.advance(skipped)  # type: ignore[attr-defined]  # the plant ran on meanwhile
            now = clock.now()
            t_tick[k] = now
            state = None
            try:
                state = backend.read()
            except BackendFault as exc:
                faults += 1
                layer.fault(f"read: {exc}", now=now)
                later.append(("fault", "ERROR", f"fault: read: {exc}", k, stamp))
            t1 = pc()
            # ---------------------------------------------------------- policy
            tau_cmd: object = None
            problem = None
            if state is not None:
                stamp = state.stamp
                q_last, dq_last = state.q, state.dq
                if not started:
                    layer.start(state.q, now=now)
                    started = True
                c1 = cpu()
                if reset_problem is not None:
                    problem, reset_problem = reset_problem, None
                # the policy gets copies: one that writes into its observation must not change the
                # state the layer filters with and the recording shows
                obs = Observation(state.q.copy(), state.dq.copy(), state.tau_measured.copy(), now, k, robot)
                try:
                    tau_cmd = policy.act(obs)
                except Exception as exc:  # any policy bug: the stop handles it, the loop goes on
                    if problem is None:
                        problem = f"policy raised {exc!r}"
            t2 = pc()
            # CPU time <= wall time: the CPU clock (a system call, ~0.6-2 us) is read again only when
            # the wall time is over the budget
            if problem is None and state is not None and t2 - t1 > budget_ns and (
                    realtime or (used := cpu() - c1) > budget_ns):
                policy_late += 1
                late_run += 1
                if late_run >= self.policy_late_ticks:
                    took = (t2 - t1 if realtime else used) / 1e3
                    problem = (f"policy overran its budget on {late_run} ticks in a row: {took:.0f} us > "
                               f"{budget_ns / 1e3:.0f} us" + ("" if realtime else " of CPU time"))
            else:
                late_run = 0
            if problem is not None:
                policy_errors += 1
                layer.stop(inv_cat, problem, "invalid_command", now=now)
                later.append(("policy", "ERROR", problem, k, stamp))
                tau_cmd = prev_cmd
            # ---------------------------------------------------------- safety
            try:
                if state is None:
                    cmd: SafeCommand = layer.filter(None, None, prev_cmd, now=now)
                else:
                    cmd = layer.filter(state.q, state.dq, tau_cmd, now=now)
            except Exception as exc:  # a bug in the layer: no safe torque exists, so torque off + brakes
                self._fail_safe(f"safety layer raised {exc!r}", k, stamp)
                for e in later:  # what led up to it (this tick's policy error, an overrun) is logged too
                    with contextlib.suppress(Exception):
                        event(*e)
                raise
            rep = cmd.report
            t3 = pc()
            # ---------------------------------------------------------- write
            written = True
            try:
                backend.write(cmd.tau, brake=rep.brake)
            except BackendFault as exc:
                written = False
                faults += 1
                layer.fault(f"write: {exc}", now=now)
                later.append(("fault", "ERROR", f"fault: write: {exc}", k, stamp))
            t4 = pc()
            if mon is not None:
                if written:
                    mon.check_command(cmd.tau, k, powered=rep.power)
                if twin is not None:
                    mon.check_hulls(twin.state()[0], k)
            t5 = pc()
            # ---------------------------------------------------------- bookkeeping
            if rep.stop is not None and rep.stop is not last_stop:
                st = rep.stop
                stops.append({"category": st.category, "reason": st.reason, "tick": k})
                stop_times.append(now)
                if rec is not None:
                    rec.stop_event(k, stamp, st.category, st.reason, cause=st.cause)
                last_stop = st
            active = rep.active
            if active:
                any_active += 1
                # the layer repeats the same tuples of names tick after tick: each distinct one is
                # turned into its mask once, and counted as a whole (per name at the end)
                seen = set_counts.get(active)
                if seen is None:
                    if len(set_counts) >= ACTIVE_SETS_MAX:  # bounded (a long run with many distinct sets)
                        _add_counts(counts, set_counts)
                        set_counts.clear()
                        set_masks.clear()
                    m = np.zeros(len(index), dtype=bool)
                    for a in dict.fromkeys(active):  # once per tick: two geometries of one link pair share a name
                        i = index.get(a)
                        if i is None:
                            unknown_names.add(a)
                        else:
                            m[i] = True
                    set_masks[active] = m
                    seen = 0
                set_counts[active] = seen + 1
                mask = set_masks[active]
            # finite check of a 7-vector: ~0.5 us this way, ~1.4 us with np.isfinite(...).all()
            if (isinstance(tau_cmd, np.ndarray) and tau_cmd.shape == (nv,) and tau_cmd.dtype == np.float64
                    and all(map(math.isfinite, tau_cmd.tolist()))):
                prev_cmd = tau_cmd
                tc = tau_cmd
            else:
                tc = nan_v
            # ---------------------------------------------------------- record
            if rec is not None:
                # (a tick's record time is known after it: the previous tick's is sent; Python ints
                # and floats throughout: a numpy scalar in the tuple costs ~2 us here and in append)
                su: Any = ((t1 - t0) * 1e-3, (t2 - t1) * 1e-3, (t3 - t2) * 1e-3, (t4 - t3) * 1e-3,
                           prev_record_ns * 1e-3) + (((t5 - t4) * 1e-3,) if mon is not None else ())  # self.stages
                if not in_order:  # the recorder lists the stages in another order: by name
                    su = dict(zip(self.stages, su, strict=True))
                # a tick without a state (read fault) records NaN for both, not the last tick's dq
                rec.append(k, stamp, robot.joint_positions(q_last) if state is not None else nan_v,
                           dq_last if state is not None else nan_v, tc,
                           cmd.tau, mask if active else None, rep.intervention, rep.nearest_pair,
                           rep.nearest_distance if math.isfinite(rep.nearest_distance) else None, su,
                           _MODE_TO_STOP_STATE.get(rep.mode, rep.mode))
            t6 = pc()
            prev_record_ns = t6 - t5
            if mon is not None:
                stage_ns[k] = (t1 - t0, t2 - t1, t3 - t2, t4 - t3, prev_record_ns, t5 - t4)
            else:
                stage_ns[k] = (t1 - t0, t2 - t1, t3 - t2, t4 - t3, prev_record_ns)
            total_ns[k] = t6 - t0
            # ---------------------------------------------------------- end of the stop phase?
            if stopping and rep.mode == "stopped" and (rep.stop is None or rep.stop.category != 1
                                                       or rep.stop.phase == "off"):
                reached_rest = True
                k += 1
                break
            # ---------------------------------------------------------- slack: send logs, progress
            if rec is not None:
                if later:
                    for e in later:
                        event(*e)
                    later.clear()
                # a send may overrun its budget by its own length (ms on a loaded machine): keep a
                # decaying estimate of by how much, and leave that much more of the slack alone
                # (decayed every tick, sends or not: one slow send must not stop logging for good)
                budget = clock.slack() - self.service_guard_s - overshoot_s
                overshoot_s *= 0.99
                if budget > 50e-6 and rec.pending_sends:
                    rec.service(budget)
                    service_ns[k] = pc() - t6
                    overshoot_s = max(service_ns[k] * 1e-9 - budget, overshoot_s)
            if k % gc_every == gc_every - 1 and clock.slack() > self.service_guard_s + 200e-6:
                gc.collect(0)  # young garbage only (~50 us); see _gc_paused
            if self.progress is not None and now >= next_progress:
                next_progress += self.progress_every_s
                self.progress(Progress(k, now, any_active, clock.overruns,
                                        layer.stop_state.reason if layer.stop_state else None))
            # ---------------------------------------------------------- wait
            took_us = (pc() - t0) / 1e3
            skipped = clock.wait()
            if skipped:
                later.append(("overrun", "WARN", f"{OVERRUN_PREFIX}: tick {k} took {took_us:.0f} us (period "
                              f"{self.period_s * 1e6:.0f} us), skipped {skipped} period(s)", k, stamp))
            k += 1
        n = k
        for e in later:
            event(*e)
        if rec is not None and unknown_names:
            rec.event(n - 1, stamp, "WARN", f"constraint names not in the recording's list: {sorted(unknown_names)}")
        if rec is not None and mon is not None:
            rec.violation_events(mon.first, mon.counts, self.rate_hz)
        for kind, c in events.items():
            if c > MAX_EVENTS_PER_KIND and rec is not None:
                rec.event(n - 1, stamp, "WARN", format_unlogged_events(c - MAX_EVENTS_PER_KIND, kind))
        wall = time.perf_counter() - wall0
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
        _add_counts(counts, set_counts)
        interventions = dict(sorted(counts.items()))
        interventions["total"] = any_active
        return RunSummary(
            ticks=n, rate_hz=rate, overruns=clock.overruns, tick_us=_percentiles_us(total_ns[:n] * 1e-3),
            stage_us={s: v for s, v in stage_us.items() if v is not None}, interventions=interventions,
            stops=stops, violations=dict(mon.counts) if mon is not None else None,
            log=str(rec.path) if rec is not None and rec.path is not None else None, interrupted=interrupted,
            nominal_rate_hz=self.rate_hz, realtime=clock.realtime, skipped_periods=clock.skipped,
            duration_s=n * self.period_s + clock.skipped * self.period_s, wall_s=wall, sim_s=backend.time - sim0,
            stop_reached_rest=reached_rest, policy_errors=policy_errors, policy_late=policy_late, faults=faults,
            margins=mon.margins.as_dict() if mon is not None else None,
            first_violations=dict(mon.first) if mon is not None else {}, service_us=service, mean_us=mean_us,
            stop_times_s=stop_times, cpu_latency=cpu_latency,
        )


def make_recorder_stages(monitor: bool) -> Sequence[str]:
    """The stage list a Recorder needs for a loop with/without a violation monitor."""
    return STAGES + (("monitor",) if monitor else ())
