"""One control tick, written once: read -> policy -> safety -> write, then the bookkeeping.

Every caller runs its ticks through :class:`ControlTick`: the fixed-rate
:class:`~tether.runtime.loop.ControlLoop` (real time and simulated, on the MuJoCo twin, CAN actuators
and the HIL simulator), the gymnasium env (shielded training, :mod:`tether.policies.tasks`) and the
attack campaign of ``tether fuzz`` (:mod:`tether.runtime.fuzz`).

The control part is what the robot feels, in this order (:data:`CONTROL_STAGES`)::

    read    state = backend.read()                    a BackendFault: layer.fault, no state (the layer brakes)
    policy  tau_cmd = policy.act(Observation(state))  an exception, or policy_late_ticks late answers in a
                                                      row: the invalid_command stop, the last good command
    safety  cmd = layer.filter(q, dq, tau_cmd)        no state: filter(None, None, last good command)
    write   backend.write(cmd.tau, cmd.report.brake)  a BackendFault: layer.fault

The bookkeeping runs after the write (:class:`Bookkeeping`): the independent monitor's checks of
what was written and of the twin (``monitor``), then the run's stops, intervention counts and the
recorder's row (``record``). :func:`stages` is the order in which every stage's time is kept,
recorded and reported (the recorder, the loop's summary and ``tether bench loop`` read it).
"""

from __future__ import annotations

import math
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from .backend import Backend, BackendFault, JointState
from .policy import Observation, Policy

if TYPE_CHECKING:
    from tether.robots import Robot
    from tether.safety import SafeCommand, SafetyLayer

    from .monitor import ViolationMonitor
    from .recorder import Recorder

#: ``ControlTick.run``'s default: the tick reads the state itself
READ: Any = object()
#: the control part of a tick, in the order it runs
CONTROL_STAGES: tuple[str, ...] = ("read", "policy", "safety", "write")
#: every stage time a run keeps, in this order; ``monitor`` is appended when a monitor runs
STAGES: tuple[str, ...] = (*CONTROL_STAGES, "record")
#: distinct tuples of active constraint names the bookkeeping keeps a mask and a count for (then it
#: folds the counts into the per-name ones and starts over)
ACTIVE_SETS_MAX = 4096
#: simulated runs: a policy call whose wall time is over this many budgets is late whatever its CPU time
POLICY_WALL_FACTOR = 10.0
_MODE_TO_STOP_STATE = {"pass": "running", "filtered": "running", "stopping": "stopping", "stopped": "stopped"}


def stages(monitor: bool) -> tuple[str, ...]:
    """The stage times of a tick with or without a violation monitor, in recorded order."""
    return STAGES + (("monitor",) if monitor else ())


class ControlTick:
    """read -> policy -> safety -> write for one backend, policy and safety layer; see the module doc.

    Args:
        layer: the safety layer, or None for an unshielded env (the command is written as it is).
        policy_budget_s: a policy call longer than this is late (None: never); wall time with
            ``realtime``, else the policy's CPU time (other processes preempting a simulated run
            do not stop it) or, alongside it, a wall time over ``POLICY_WALL_FACTOR`` x the budget (a
            policy that sleeps or waits uses no CPU time). ``policy_late_ticks`` late calls in a row
            stop the robot.

    After :meth:`run`: ``state`` (None after a read
    fault), ``tau_cmd`` (what was filtered), ``tau_cmd_valid`` (the policy's vector, NaN if it gave
    none), ``cmd`` (the SafeCommand), ``written``, and ``stamps``: perf_counter_ns at the start of
    each control stage and at the end of the write (the policy stage includes the checks of its
    answer; the safety stage is the layer's ``filter`` call alone). ``events``: (kind, level, text, tick, stamp)
    for the recorder, kept until the caller clears them.
    """

    def __init__(self, backend: Backend, policy: Policy, layer: SafetyLayer | None, *,
                 policy_budget_s: float | None = None, policy_late_ticks: int = 3, realtime: bool = False) -> None:
        self.backend, self.policy, self.layer = backend, policy, layer
        self.robot: Robot = backend.robot
        self.policy_late_ticks = policy_late_ticks
        self._budget_ns = None if policy_budget_s is None else int(policy_budget_s * 1e9)
        self._wall_budget_ns = None if policy_budget_s is None else int(POLICY_WALL_FACTOR * policy_budget_s * 1e9)
        self._realtime = realtime
        self._cpu = time.perf_counter_ns if realtime else time.thread_time_ns
        self.nan_vector = np.full(self.robot.nv, np.nan)  # recorded for a vector the tick does not have
        self._v_shape = (self.robot.nv,)
        self.events: list[tuple[str, str, str, int, float]] = []
        self.stamps = [0, 0, 0, 0, 0]
        self.start()

    def start(self) -> None:
        """A new run: forget the last command and counts, reset the policy (an exception in its
        reset is the first tick's policy error, as a raising ``act``)."""
        self.state: JointState | None = None
        self.tau_cmd: object = None
        self.tau_cmd_valid = self.nan_vector
        self.cmd: SafeCommand | None = None
        self.written = False
        self.last_good: np.ndarray | None = None  # the last finite command of the right shape
        self.stamp = self.backend.time if self.backend.started else 0.0  # backend time of the last state
        self.now = 0.0
        self.k = 0
        self.layer_failure: str | None = None  # why the layer raised, when it did
        self.policy_errors = self.policy_late = self.faults = 0
        self._late_run = 0
        self._taken_over = False
        self._reset_problem: str | None = None
        try:
            self.policy.reset()
        except Exception as exc:
            self._reset_problem = f"policy reset raised {exc!r}"

    # ------------------------------------------------------------------ the control part
    def run(self, k: int, now: float, advance_periods: int = 0, state: Any = READ) -> SafeCommand:
        """The control part of tick ``k`` at clock time ``now`` (s): read -> policy -> safety -> write.

        ``advance_periods``: whole periods skipped after an overrun, which a simulated plant runs on
        with the last torque. ``state``: the state already read for this tick (the env reads at the
        end of its step, the state the step returns); by default the tick reads it.
        """
        pc, stamps, layer = time.perf_counter_ns, self.stamps, self.layer
        stamps[0] = pc()
        self.k = k
        # ---------------------------------------------------------------- read
        if state is READ:
            if advance_periods:
                self.backend.advance(advance_periods)  # type: ignore[attr-defined]
            state = self.read(now)
        self.now = now
        stamps[1] = pc()
        # ---------------------------------------------------------------- policy
        tau_cmd = problem = None
        cpu0 = 0
        if state is not None:
            self.stamp = state.stamp
            if not self._taken_over and layer is not None:  # it takes over a robot holding itself: g(q)
                layer.start(state.q, now=now)
                self._taken_over = True
            cpu0 = self._cpu()
            problem, self._reset_problem = self._reset_problem, None
            # the policy gets copies: one that writes into its observation must not change the
            # state the layer filters with and the recording shows
            obs = Observation(state.q.copy(), state.dq.copy(), state.tau_measured.copy(), now, k, self.robot)
            try:
                tau_cmd = self.policy.act(obs)
            except Exception as exc:  # any policy bug: the stop handles it, the tick goes on
                problem = problem or f"policy raised {exc!r}"
        took_ns, budget = pc() - stamps[1], self._budget_ns
        if problem is None and (budget is None or state is None or took_ns <= budget):
            self._late_run = 0  # on time: the usual tick
        else:
            tau_cmd = self._check_answer(problem, state, tau_cmd, took_ns, cpu0)
        # finite check of a short vector: all(map(isfinite, tolist())) is cheaper than np.isfinite
        if (isinstance(tau_cmd, np.ndarray) and tau_cmd.shape == self._v_shape and tau_cmd.dtype == np.float64
                and all(map(math.isfinite, tau_cmd.tolist()))):
            self.last_good = self.tau_cmd_valid = tau_cmd
        else:
            self.tau_cmd_valid = self.nan_vector
        self.tau_cmd = tau_cmd
        # ---------------------------------------------------------------- safety
        stamps[2] = pc()
        try:
            if layer is None:  # unshielded (training without the shield): the command as it is
                cmd = _Unfiltered(np.asarray(tau_cmd, dtype=float))
            elif state is None:
                cmd = layer.filter(None, None, self.last_good, now=now)
            else:
                cmd = layer.filter(state.q, state.dq, tau_cmd, now=now)
        except Exception as exc:  # no safe torque exists: the caller turns torque off (ControlLoop)
            self.layer_failure = f"safety layer raised {exc!r}"
            raise
        self.cmd = cmd
        stamps[3] = pc()
        # ---------------------------------------------------------------- write
        try:
            self.backend.write(cmd.tau, brake=cmd.report.brake)
            self.written = True
            if layer is not None and self.backend.enabled_now:
                layer.restart_watchdog()  # the enable handshake had its own timeout
        except BackendFault as exc:
            self.written = exc.sent  # a backend that sent the command first: the monitor checks it
            self._fault(f"write: {exc}", exc)
        stamps[4] = pc()
        return cmd

    def read(self, now: float) -> JointState | None:
        """The ``read`` stage: the state, or None after a BackendFault (a fault stop)."""
        self.now = now
        try:
            self.state = self.backend.read()
        except BackendFault as exc:
            self.state = None
            self._fault(f"read: {exc}", exc)
        return self.state

    def _check_answer(self, problem: str | None, state: JointState | None, tau_cmd: object, took_ns: int,
                      cpu0: int) -> object:
        """A policy error or a run of late answers: the invalid_command stop, the last good command."""
        budget = self._budget_ns
        # CPU time <= wall time: the CPU clock (a system call) is read only when the wall time is over
        wall_late = budget is not None and not self._realtime and took_ns > self._wall_budget_ns  # type: ignore[operator]
        if problem is None and state is not None and budget is not None and took_ns > budget and (
                self._realtime or wall_late or (used := self._cpu() - cpu0) > budget):
            self.policy_late += 1
            self._late_run += 1
            if self._late_run >= self.policy_late_ticks:
                if self._realtime:
                    what = f"{took_ns / 1e3:.0f} us > {budget / 1e3:.0f} us"
                elif wall_late:
                    what = (f"{took_ns / 1e3:.0f} us of wall time > {POLICY_WALL_FACTOR:g} x {budget / 1e3:.0f} us "
                            "(waiting, not computing)")
                else:
                    what = f"{used / 1e3:.0f} us > {budget / 1e3:.0f} us of CPU time"
                problem = f"policy overran its budget on {self._late_run} ticks in a row: {what}"
        else:
            self._late_run = 0
        if problem is None:
            return tau_cmd
        self.policy_errors += 1
        layer = self.layer
        if layer is None:
            raise RuntimeError(problem)
        layer.stop(layer.config.stop_category["invalid_command"], problem, "invalid_command", now=self.now)
        self.events.append(("policy", "ERROR", problem, self.k, self.stamp))
        return self.last_good

    def _fault(self, what: str, exc: BackendFault) -> None:
        """A backend fault is the layer's fault stop (without a layer it is raised)."""
        self.faults += 1
        if self.layer is None:
            raise exc
        self.layer.fault(what, now=self.now)
        untrusted = self.backend.untrusted  # joints whose reading the backend froze
        if untrusted is not None and untrusted.any():
            self.layer.mark_unknown(np.flatnonzero(untrusted))
        self.events.append(("fault", "ERROR", f"fault: {what}", self.k, self.stamp))


class _UnfilteredReport:
    """The report of a command that no layer filtered (unshielded training)."""

    brake, power, mode, active, stop, reason = False, True, "pass", (), None, None
    intervention = 0.0


class _Unfiltered:
    """A command written without a safety layer (unshielded training only)."""

    report = _UnfilteredReport()

    def __init__(self, tau: np.ndarray) -> None:
        self.tau = tau


def _add_counts(counts: dict[str, int], set_counts: dict[tuple[str, ...], int]) -> None:
    """Add ticks counted per tuple of active names to the per-name counts (a name once per tuple)."""
    for names, c in set_counts.items():
        for a in dict.fromkeys(names):
            counts[a] = counts.get(a, 0) + c


class Bookkeeping:
    """What a run keeps of every tick, after its write: the monitor's checks, then the record.

    Args:
        constraint_names: every name the layer can report (the recorder's list), in recorded order.
        recorder: the run's recording (None: nothing is recorded, counts are still kept).
        monitor: the independent violation monitor (None: no ``monitor`` stage).
        twin: the MuJoCo twin whose hulls the monitor checks after every tick (None: not on the twin).
    """

    def __init__(self, constraint_names: list[str], recorder: Recorder | None = None,
                 monitor: ViolationMonitor | None = None, twin: Any = None) -> None:
        self.recorder, self.monitor, self.twin = recorder, monitor, twin
        self.stages = stages(monitor is not None)
        # the recorder takes the stage times as a tuple in this order (cheaper than a dict per tick)
        self._in_order = recorder is None or tuple(recorder.stages) == self.stages
        self._index = {n: i for i, n in enumerate(constraint_names)}
        self.counts: dict[str, int] = {}  # constraint name -> ticks active
        self.any_active = 0  # ticks with any active constraint
        self.stops: list[dict[str, Any]] = []  # {category, cause, reason, tick} in order
        self.stop_times: list[float] = []  # clock time of each
        self.unknown_names: set[str] = set()
        self._set_masks: dict[tuple[str, ...], np.ndarray] = {}  # a tuple of active names -> its mask
        self._set_counts: dict[tuple[str, ...], int] = {}  # ... -> ticks it was the active set
        self._last_stop: object = None
        self._kept: Any = None  # the twin's kept substep states (watch)

    def start(self, layer: SafetyLayer) -> None:
        self._last_stop = layer.stop_state

    def check(self, tick: ControlTick, k: int) -> None:
        """The ``monitor`` stage, after the write: the written torque, the twin's state after every
        physics step since the last check (kept by the twin while it stepped, see :meth:`watch`),
        then its hulls."""
        mon = self.monitor
        if tick.written:
            mon.check_command(tick.cmd.tau, k, powered=tick.cmd.report.power)  # type: ignore[union-attr]
        kept = self._kept
        if kept is not None:
            mon.check_states(kept, k)  # type: ignore[union-attr]
            kept.clear()
        if self.twin is not None:
            mon.check_hulls(self.twin.state()[0], k)  # type: ignore[union-attr]

    def watch(self, tick: ControlTick) -> None:
        """Have a backend with physics substeps (the MuJoCo twin) keep each substep's state for the
        monitor, which checks them all after the write (not during it: the write is the robot's)."""
        from .mujoco_backend import SubstepStates

        if self.monitor is not None and hasattr(tick.backend, "substep_states"):
            self._kept = tick.backend.substep_states = SubstepStates(tick.backend.twin)  # type: ignore[attr-defined]

    def record(self, tick: ControlTick, k: int, stage_us: tuple[float, ...]) -> None:
        """The ``record`` stage: a new stop, the active constraints, the recorder's row."""
        rep = tick.cmd.report  # type: ignore[union-attr]
        rec = self.recorder
        if rep.stop is not None and rep.stop is not self._last_stop:
            st = rep.stop
            self.stops.append({"category": st.category, "cause": st.cause, "reason": st.reason, "tick": k})
            self.stop_times.append(tick.now)
            if rec is not None:
                rec.stop_event(k, tick.stamp, st.category, st.reason, cause=st.cause)
            self._last_stop = st
        active = rep.active
        mask = self._active_mask(active) if active else None
        if rec is None:
            return
        su: Any = stage_us if self._in_order else dict(zip(self.stages, stage_us, strict=True))
        state, nan_v = tick.state, tick.nan_vector
        # a tick without a state (read fault) records NaN for both, not the last tick's dq
        rec.append(k, tick.stamp, tick.robot.joint_positions(state.q) if state is not None else nan_v,
                   state.dq if state is not None else nan_v, tick.tau_cmd_valid,
                   tick.cmd.tau, mask, rep.intervention, rep.nearest_pair,  # type: ignore[union-attr]
                   rep.nearest_distance if math.isfinite(rep.nearest_distance) else None, su,
                   _MODE_TO_STOP_STATE.get(rep.mode, rep.mode))

    def _active_mask(self, active: tuple[str, ...]) -> np.ndarray:
        """The tick's active names as a mask over the recorder's names; counted per distinct tuple
        (the layer repeats the same tuples tick after tick), per name at the end."""
        self.any_active += 1
        seen = self._set_counts.get(active)
        if seen is None:
            if len(self._set_counts) >= ACTIVE_SETS_MAX:  # bounded (a long run with many distinct sets)
                _add_counts(self.counts, self._set_counts)
                self._set_counts.clear()
                self._set_masks.clear()
            m = np.zeros(len(self._index), dtype=bool)
            for a in dict.fromkeys(active):  # once per tick: two geometries of one link pair share a name
                i = self._index.get(a)
                if i is None:
                    self.unknown_names.add(a)
                else:
                    m[i] = True
            self._set_masks[active] = m
            seen = 0
        self._set_counts[active] = seen + 1
        return self._set_masks[active]

    def interventions(self) -> dict[str, int]:
        """Ticks each constraint was active (only those that were), plus ``total``."""
        _add_counts(self.counts, self._set_counts)
        self._set_counts.clear()
        out = dict(sorted(self.counts.items()))
        out["total"] = self.any_active
        return out
