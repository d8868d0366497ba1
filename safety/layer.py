"""SafetyLayer: any torque command in, a safe torque out, with the reason for every intervention.

One tick (``filter``):

1. watchdog and input guard: a late call, a command of the wrong shape or with NaN/Inf, or an
   invalid state never reaches the robot; each triggers the stop configured for its cause;
2. dynamics from Pinocchio at (q, dq): M, M^-1, h, and the braking deceleration the torque limits
   leave (``a_brake``); the momentum observer (:mod:`tether.safety.observer`) takes the state and
   the torque sent at the last tick: its estimate d_hat of the torque the model does not explain
   is taken off h (and its bound tightens the barriers, see ``set_disturbance``); an estimate
   outside the declared envelope for ``mismatch_ticks`` ticks is the ``model_mismatch`` stop;
3. constraints (see :mod:`tether.safety.constraints`): torque and torque-rate box, position and
   velocity barriers on qdd, self-collision rows;
4. if ``tau_cmd`` satisfies all of them it is returned bit for bit; otherwise one dense QP (daqp)
   finds the torque closest to it (in the metric diag(1/tau_max^2)); if the QP is infeasible,
   or the state is already outside the safe set, the stop controller takes over;
5. the result is clipped to the box (exact torque and rate bounds) and reported.

Stops (IEC 60204-1) latch until :meth:`reset`:
- category 0: torque off and brakes on at once;
- category 1: controlled braking within the limits, then brakes on and torque ramped to zero;
- category 2: controlled braking, then hold the stop posture with gravity compensation.
Braking and holding keep the barriers too: where their law's torque would break one, the torque
closest to the law's acceleration that keeps the position and velocity barriers (or misses them
least), and the self-collision rows as well wherever some torque keeps all of them, is sent instead.
The QP keeps the box (torque and rate) hard and the barrier rows soft: where model error or
coupling leaves no torque that meets every barrier exactly, it meets them as closely as the box
allows; a miss larger than ``infeasible_tolerance`` (a fraction of the planned braking) counts as
infeasible and stops the robot. Braking runs through the same QP, so it never fails.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from tether.robots import Robot
from tether.robots.errors import ConfigError

from . import kernels, qp
from .cartesian import cartesian_constraints
from .config import SafetyConfig
from .constraints import (
    NEGLIGIBLE_MISS_FRACTION,
    Bounds,
    JointConstraint,
    PositionBarrier,
    RowConstraint,
    Rows,
    SelfCollisionBarrier,
    TickState,
    TorqueLimit,
    TorqueRateLimit,
    VelocityBarrier,
)
from .observer import MomentumObserver

#: weight of a barrier's miss (in its row's scale) against the normalised distance to the target
_SLACK_WEIGHT = 1e4
_EMPTY: tuple[str, ...] = ()


@dataclass
class StopState:
    """A latched stop: its IEC 60204-1 category, the cause and reason, and where it stands."""

    category: int
    cause: str  # one of tether.safety.config.STOP_CAUSES
    reason: str
    tick: int  # the layer's tick count when it latched
    time: float  # s, the ``now`` of that tick
    phase: str = "braking"  # braking -> holding (cat 2) | braked -> off (cat 1, cat 0)
    predicted_stop_time: float = 0.0  # s, braking time predicted from the limits at the latch
    q: np.ndarray | None = None  # state when it latched (libfranka-style: a stop carries the last states)
    dq: np.ndarray | None = None
    tau_cmd: np.ndarray | None = None
    hold_positions: np.ndarray | None = None
    rest_since: float | None = None

    def as_dict(self) -> dict[str, object]:
        return {"category": self.category, "cause": self.cause, "reason": self.reason, "tick": self.tick,
                "time": self.time, "phase": self.phase, "predicted_stop_time": self.predicted_stop_time}


@dataclass(slots=True)  # one per tick: no per-instance dict
class SafetyReport:
    """What happened at one tick."""

    active: tuple[str, ...]  # binding constraints by name, e.g. "position:panda_joint4:upper"
    intervention: float  # |tau - tau_cmd| (Nm, 2-norm); inf when the command was invalid
    nearest_pair: str | None  # e.g. "panda_link5~panda_hand"
    nearest_distance: float  # m (inf without collision pairs)
    mode: str  # "pass" | "filtered" | "stopping" | "stopped"
    stop: StopState | None = None
    brake: bool = False  # brakes engaged (the backend applies them)
    power: bool = True  # False: torque off (category 0, or category 1 after braking)
    reason: str | None = None  # why the layer acted this tick, when it did something other than pass

    @property
    def intervened(self) -> bool:
        return self.mode != "pass"


@dataclass(slots=True)
class SafeCommand:
    tau: np.ndarray  # Nm, finite, within the torque and rate bounds
    report: SafetyReport = field(repr=False)


class SafetyLayer:
    """Filters torque commands for ``robot`` at control period ``dt`` (s).

    Its constraints (``constraints``) are the configured ones, then ``extra_constraints`` (objects of
    :class:`~tether.safety.constraints.JointConstraint` or
    :class:`~tether.safety.constraints.RowConstraint` subclasses: each is stacked into the QP,
    named in the reports and in ``constraint_names``).

    >>> layer = SafetyLayer(load("panda"), dt=0.001)
    >>> cmd = layer.filter(q, dq, tau_cmd)   # cmd.tau is safe; cmd.report says why it changed
    """

    def __init__(self, robot: Robot, config: SafetyConfig | None = None, dt: float = 0.001,
                 extra_constraints: Sequence[JointConstraint | RowConstraint] = ()) -> None:
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"dt (the control period) must be > 0 s, got {dt!r}")
        cfg = config or SafetyConfig()
        rated_kg = robot.config.payload_kg
        if rated_kg is not None and cfg.payload_kg > rated_kg:
            raise ConfigError("safety.payload_kg", f"declared payload {cfg.payload_kg:g} kg exceeds {robot.name}'s "
                              f"rated payload {rated_kg:g} kg (robot.payload_kg)")
        if cfg.payload_kg > 0:  # the declared payload is part of the layer's model (its own copy of the robot)
            robot = robot.with_payload(cfg.payload_kg, cfg.payload_com)
        self.robot = robot
        self.config = cfg
        self.dt = float(dt)
        nv = robot.nv
        self.nv = nv
        lim = robot.limits
        self.tau_max = lim.tau_max * cfg.torque_derating
        self.v_max = lim.v_max * cfg.velocity_derating
        self.q_min = lim.q_min + cfg.position_margin
        self.q_max = lim.q_max - cfg.position_margin
        if cfg.torque_rate_max is None:
            rate = 100.0 * self.tau_max  # full scale in 10 ms
        else:
            rate = np.broadcast_to(np.asarray(cfg.torque_rate_max, dtype=float), (nv,)).copy()
            if isinstance(cfg.torque_rate_max, tuple) and len(cfg.torque_rate_max) != nv:
                raise ValueError(f"torque_rate_max has {len(cfg.torque_rate_max)} values, robot has {nv} joints")
        self.rate_max = rate
        vm = cfg.velocity_margin if cfg.velocity_margin is not None else 10.0 * self.dt
        self._v_plan = self.v_max * (1.0 - min(vm, 0.2))
        self._data = robot.model.createData()
        self._M, self._work = np.empty((nv, nv)), np.empty((kernels.W_MINV + nv, nv))
        self._Minv = self._work[kernels.W_MINV:]  # a view: the work buffer holds every term of the tick
        # The constraints, in the order of their names (the recorder's columns): each computes its
        # own bounds or rows at a tick; filter stacks what they return and solves one QP.
        self.torque = TorqueLimit(self.tau_max)
        self.torque_rate = TorqueRateLimit(self.rate_max)
        # the declared envelope (SafetyConfig): latency, reading bands, and the disturbance terms
        held = cfg.sample_and_hold
        self.latency_s = cfg.latency_ticks * self.dt if held else 0.0
        q_band = 0.5 * cfg.q_quantum + cfg.q_noise
        dq_band = 0.5 * cfg.dq_quantum + cfg.dq_noise
        payload = cfg.payload_max_kg if cfg.payload_max_kg is not None else (robot.config.payload_kg or 0.0)
        self.payload_max_kg = float(payload)
        self._envelope = np.zeros(6)
        self._envelope[[kernels.E_MASS, kernels.E_FRICTION, kernels.E_FRICTION_NM, kernels.E_PAYLOAD,
                        kernels.E_GRAVITY, kernels.E_HOLD]] = (
            cfg.model_mass_error, cfg.friction_error, cfg.friction_error_nm, self.payload_max_kg,
            float(np.linalg.norm(robot.model.gravity.linear)), self.dt if held else 0.0)
        self._payload_frame = robot.ee_frame_id
        self._Jp = np.zeros((3, nv))  # the payload point's linear Jacobian (world), when there is a payload
        self.position = PositionBarrier(self.q_min, self.q_max, cfg.position_tolerance, self.latency_s, q_band, held)
        self.velocity = VelocityBarrier(self.v_max, self._v_plan, cfg.velocity_tolerance, self.latency_s, dq_band)
        self.collision: SelfCollisionBarrier | None = None
        if cfg.self_collision and robot.collision.pairs:
            self.collision = SelfCollisionBarrier(robot, cfg.collision_min_distance,
                                                  cfg.collision_influence_distance,
                                                  cfg.collision_braking_fraction, cfg.collision_max_pairs,
                                                  self.tau_max, self.rate_max)
        cartesian = cartesian_constraints(robot, self._data, self._work, cfg.planes, cfg.tcp_speed_max, cfg.tcp_frame,
                                          min(vm, 0.2), self.tau_max, self.rate_max, cfg.braking_fraction,
                                          cfg.position_tolerance, cfg.velocity_tolerance)
        self.constraints: tuple[JointConstraint | RowConstraint, ...] = (
            self.position, self.velocity, self.torque, self.torque_rate,
            *((self.collision,) if self.collision is not None else ()), *cartesian, *extra_constraints)
        for c in extra_constraints:
            if not isinstance(c, JointConstraint | RowConstraint):
                raise TypeError(f"{c!r} is not a JointConstraint or a RowConstraint")
        names: list[str] = []
        for c in self.constraints:
            c.name_base = len(names)
            names.extend(c.names(robot.joint_names) if isinstance(c, JointConstraint) else c.names)
        #: every name a report can give, the constraints' own (``kind:...``), in their order
        self.constraint_names: tuple[str, ...] = tuple(names)
        self._row_base = len(names)  # kernels.active_codes: row r of a tick is code _row_base + r
        joint_constraints = [c for c in self.constraints if isinstance(c, JointConstraint)]
        # the built-in joint constraints' kernels run in one compiled call (kernels.tighten_joint_bounds,
        # the same kernels their tighten methods call), the others through their tighten methods
        self._compiled = tuple(c for c in joint_constraints if c.kernel_code is not None)
        self._joint_constraints = tuple(c for c in joint_constraints if c.kernel_code is None)
        self._acceleration_constraints = tuple(c for c in self._joint_constraints if c.acts_on == "acceleration")
        rows_of = [c.kernel_params() for c in self._compiled]
        first = np.cumsum([0] + [len(r) for r in rows_of])
        self._program = np.array([[c.kernel_code, c.name_base, first[i]] for i, c in enumerate(self._compiled)],
                                 dtype=np.int64).reshape(-1, 3)
        self._program_params = np.vstack(rows_of) if rows_of else np.zeros((0, nv))
        self._row_constraints = tuple(c for c in self.constraints if isinstance(c, RowConstraint))
        cap = cfg.braking_deceleration_max
        self._a_cap = float(cap) if cap is not None else 0.0
        self._pairs = robot.collision.pairs
        self._qdd_unbounded_lo = np.full(nv, -1e30)
        self._qdd_unbounded_hi = np.full(nv, 1e30)
        self._no_rows = Rows(np.zeros((0, nv)), np.zeros(0), np.zeros(0, dtype=np.int64), np.ones(0), np.zeros(0),
                             np.zeros(0), np.zeros(0))
        self._no_rows_G, self._no_rows_h = self._no_rows.G, self._no_rows.h
        # numpy views of the Data's M (upper triangle), h = C dq + g and g: Pinocchio's algorithms
        # write them in place, and each attribute access builds a new view
        self._M_upper, self._h, self._g = self._data.M, self._data.nle, self._data.g
        # M, M^-1, the work rows of a tick (kernels.W_*) and the joint bounds, rewritten every tick,
        # and one TickState whose arrays they are. A TickState lives for one filter call (what
        # outlives it, a stop's state or the torque, is copied); a tick sets only what is new in it

        self._joint_bounds = Bounds(nv)
        self._full_bounds = Bounds(nv)  # the same with all the braking (the least-miss QP's hard bounds)
        w = self._work
        self._tick_state_buf = TickState(np.zeros(robot.nq), np.zeros(nv), np.zeros(nv), self.dt, self._M,
                                         self._Minv, w[kernels.W_H], w[kernels.W_FREE], np.zeros(nv),
                                         w[kernels.W_PREV], w[kernels.W_A], w[kernels.W_J], w[kernels.W_JUMP],
                                         cfg.braking_fraction, np.empty(nv), w[kernels.W_UNKNOWN],
                                         w[kernels.W_GAIN], w[kernels.W_BOX])
        self._rows: Rows = self._no_rows  # the tick's rows, all row constraints' stacked
        # (constraint, its first row) per part of the stacked rows, and the same as a cache key
        self._row_owners: tuple[tuple[RowConstraint, int], ...] = tuple((c, 0) for c in self._row_constraints[:1])
        self._row_owner_key: tuple[int, ...] = (0,)
        self._inv_v2 = 1.0 / self.v_max**2
        n_rows = sum(cfg.collision_max_pairs if c is self.collision else len(c.row_name_ids)
                     for c in self._row_constraints)
        # daqp's sense flags, all 0 (hard); long enough for the least-miss QP: nv + 4 (nv + rows) entries
        self._sense_hard = np.zeros(5 * nv + 4 * n_rows, dtype=np.int32)
        self._all_joints = np.arange(nv, dtype=np.int64)
        # the command check's active codes: at most one per joint bound side and one per row
        self._codes_buf = np.empty(2 * nv + max(len(robot.collision.pairs), n_rows), dtype=np.int64)
        self._names_cache: dict[bytes | tuple[bytes, ...], tuple[str, ...]] = {}  # see _names_of
        self._compiled_outside = self._compiled_joint = -1  # the last tick_terms' verdict (see _constrain)
        self._q_shape = (robot.nq,)
        self._v_shape = (nv,)
        # kg: how far the actual payload may be from the declared one: more, up to payload_max_kg in
        # all (the rated one); less, by the model's mass error (a declaration is a measurement)
        self._payload_error_kg = max(self.payload_max_kg - cfg.payload_kg, cfg.model_mass_error * cfg.payload_kg)
        # the end effector's linear Jacobian (self._Jp) is needed each tick where a payload may be missing
        self._payload_point = self.payload_max_kg > 0.0 or self._payload_error_kg > 0.0
        self._mismatch_run = 0  # ticks in a row with the estimate outside the envelope
        self._mismatch_share = 0.0  # the estimate's largest share of the model's envelope, this tick
        self._mismatch_limit = 1.0 + cfg.mismatch_margin
        self._gravity_vector = np.asarray(robot.model.gravity.linear, dtype=float).copy()
        self.tick = 0
        self.stop_state: StopState | None = None
        self.tau_prev: np.ndarray | None = None
        self.last_call: float | None = None
        self.brake_engaged = False
        self.power = True
        #: joints whose reading is known to be bad (see mark_unknown); None: every reading is trusted
        self.unknown: np.ndarray | None = None
        # the generalized disturbance (see set_disturbance): the observer's estimate and its bound
        self.disturbance_hat = np.zeros(nv)  # Nm
        self.disturbance_bound = np.zeros(nv)  # Nm, >= 0
        #: Nm per joint: the bound on d that the declared envelope gave at the last tick
        self.envelope_bound = np.zeros(nv)
        # The model-error estimate (see safety/observer.py): it is the disturbance the barriers plan
        # with (rewritten every tick; set_disturbance's values last one tick), and an estimate outside
        # the declared envelope for mismatch_ticks ticks is a model_mismatch stop.
        self.observer: MomentumObserver | None = None
        if cfg.observer_bandwidth_hz > 0:
            # its envelope's floor: 2 % of the torque limit, what sensor noise alone may show; its
            # bound's: 0.5 %, the discrete model's own resolution
            self.observer = MomentumObserver(nv, self.dt, cfg.observer_bandwidth_hz, robot.damping, robot.friction,
                                             kernels.FRICTION_SPEED, d_max=self.tau_max,
                                             latency_ticks=cfg.latency_ticks, latency_min_ticks=0,
                                             mass_error=cfg.model_mass_error, friction_error=cfg.friction_error,
                                             floor=0.02 * self.tau_max, bound_floor=0.005 * self.tau_max)
            self.disturbance_hat, self.disturbance_bound = self.observer.d_hat, self.observer.bound

    # ------------------------------------------------------------------ disturbance
    def set_disturbance(self, d_hat: np.ndarray, d_bound: np.ndarray) -> None:
        """Feed the barriers a generalized disturbance estimate (e.g. a momentum observer's).

        The layer models the arm as ``M(q) qdd + h(q, dq) = tau + d``: ``d`` (Nm, per joint) is the
        torque the model does not explain (mass and inertia error, a payload, friction). Each tick
        the barriers plan with ``d`` in ``[d_hat - d_bound - e, d_hat + d_bound + e]``, where
        ``e`` is the declared envelope's own bound at that state (``envelope_bound``; see
        SafetyConfig's ``model_mass_error``, ``payload_max_kg``, ``friction_error``): the
        predicted motion uses ``d_hat``, and every acceleration bound on joint i is tightened by
        ``sum_j |M^-1_ij| (d_bound_j + e_j)`` (a robust barrier). Defaults: ``d_hat = 0``,
        ``d_bound = 0`` (the envelope alone). The values hold until the next call (the layer's
        attributes ``disturbance_hat`` and ``disturbance_bound``); with the layer's own momentum
        observer (``observer_bandwidth_hz`` > 0, the default) they are its estimate and bound,
        rewritten every tick. A non-finite value, a negative bound or a wrong shape is a ValueError
        (and nothing changes).
        """
        hat = np.asarray(d_hat, dtype=float)
        bound = np.asarray(d_bound, dtype=float)
        if hat.shape != (self.nv,) or bound.shape != (self.nv,):
            raise ValueError(f"disturbance: d_hat and d_bound must have shape ({self.nv},), got {hat.shape} "
                             f"and {bound.shape}")
        if not (np.isfinite(hat).all() and np.isfinite(bound).all()) or (bound < 0).any():
            raise ValueError("disturbance: d_hat must be finite and d_bound finite and >= 0 (Nm)")
        self.disturbance_hat[:] = hat
        self.disturbance_bound[:] = bound

    # ------------------------------------------------------------------ lifecycle
    def mark_unknown(self, joints: Sequence[int] | np.ndarray) -> None:
        """Joints (indices) whose reading the caller knows is bad (a faulted sensor, a frozen reading):
        from now on the stop controller computes no position or velocity barrier from them (their
        rows are unbounded) and the brake/hold law sees them at rest where they were last trusted.
        It stays for the layer's life: a reading once known bad is never trusted again."""
        idx = np.asarray(joints, dtype=np.int64).ravel()
        if idx.size and (idx.min() < 0 or idx.max() >= self.nv):
            raise ValueError(f"unknown joints {idx.tolist()} outside 0..{self.nv - 1}")
        if not idx.size:
            return
        u = np.zeros(self.nv, dtype=bool) if self.unknown is None else self.unknown.copy()
        u[idx] = True
        self.unknown = u

    def start(self, q: np.ndarray, tau: np.ndarray | None = None, now: float | None = None) -> None:
        """Take over a robot at configuration q currently applying ``tau`` (default: g(q), holding)."""
        self.robot.check_state(q)
        t0 = self.robot.gravity(q) if tau is None else np.asarray(tau, dtype=float)
        self.tau_prev = np.clip(t0, -self.tau_max, self.tau_max)
        self.last_call = now

    def stop(self, category: int = 2, reason: str = "stop requested", cause: str = "user",
             now: float | None = None) -> StopState:
        """Latch a stop of ``category`` (0, 1, 2). A later stop never lowers the protection."""
        if category not in (0, 1, 2):
            raise ValueError(f"stop category must be 0, 1 or 2, got {category!r}")
        now = time.monotonic() if now is None else now
        cur = self.stop_state
        if cur is not None and _severity(cur.category) >= _severity(category):
            return cur
        self.stop_state = StopState(category, cause, reason, self.tick, now)
        if category == 0:
            self.stop_state.phase = "off"
            self.brake_engaged, self.power = True, False
        return self.stop_state

    def restart_watchdog(self) -> None:
        """The next filter call starts the watchdog anew (after a hardware handshake with its own timeout)."""
        self.last_call = None

    def fault(self, reason: str, now: float | None = None) -> StopState:
        """A fault reported from outside (dead motor, bus error, ...): the configured 'fault' stop."""
        return self.stop(self.config.stop_category["fault"], reason, "fault", now)

    def warm_up(self, q: np.ndarray | None = None) -> None:
        """Run every code path once on throwaway copies of this layer (its own state is untouched):
        the compiled kernels load from numba's disk cache on first use (longer when
        they compile), which inside a real-time loop is a stall that the plant does not wait for.
        Paths: pass, the QP, invalid commands, each stop category while moving, collision rows (at
        a configuration with a pair inside the influence distance), the least-miss QP."""
        robot = self.robot
        q = robot.home.copy() if q is None else np.asarray(q, dtype=float)
        g = robot.gravity(q)
        dt = self.dt
        moving = 0.3 * self.v_max
        for category in (None, 2, 1, 0):
            spare = type(self)(robot, self.config, dt=dt)
            spare.start(q, now=0.0)
            spare.filter(q, np.zeros(self.nv), g, now=0.0)
            spare.filter(q, moving, 3.0 * self.tau_max, now=dt)
            if category is None:
                spare.filter(q, moving, np.full(self.nv, np.nan), now=2 * dt)
            else:
                spare.stop(category, "warm-up", now=2 * dt)
            for k in range(3, 6):  # braking while moving, then at rest
                spare.filter(q, moving if k < 5 else np.zeros(self.nv), g, now=k * dt)
        spare = type(self)(robot, self.config, dt=dt)
        if spare.collision is not None and len(self._pairs):
            near = self._warm_up_configuration()
            if near is not None:
                q_near, toward = near
                spare.start(q_near, now=0.0)
                for k in range(3):
                    spare.filter(q_near, toward, robot.gravity(q_near) + 2.0 * self.tau_max * np.sign(toward),
                                 now=k * dt)
                q = q_near
        # the least-miss QP: contradictory bounds on every joint's acceleration
        s = spare._tick_state(q, moving)
        spare._constrain(s)
        lo, hi, rows = spare._joint_bounds.lo, spare._joint_bounds.hi, spare._rows
        _, x, _ = spare._solve(s, g, lo, hi, np.full(self.nv, 1e3), np.full(self.nv, -1e3), rows)
        # and the report terms of a least-miss answer (outside the command's compiled call,
        # qp.command, which has its own copy of solution_terms)
        spare._least_miss_terms(x, g, s, rows)

    def _warm_up_configuration(self) -> tuple[np.ndarray, np.ndarray] | None:
        """A configuration with a pair inside the influence distance (and outside d_min), and a joint
        velocity closing it; None if 200 seeded samples find none."""
        col = self.collision
        assert col is not None
        rng = np.random.default_rng(0)
        lo = np.where(np.isfinite(self.q_min), self.q_min, -math.pi) + 0.05
        hi = np.where(np.isfinite(self.q_max), self.q_max, math.pi) - 0.05
        for _ in range(200):
            q = self.robot.configuration(rng.uniform(lo, hi))
            d = self.robot.collision.compute(q)
            inside = np.flatnonzero((d < col.d_influence) & (d > col.d_min + 0.005))
            if len(inside):
                return q, -0.3 * self.v_max * np.sign(rng.standard_normal(self.nv))
        return None

    def reset(self) -> None:
        """Clear a latched stop. Does not restart motion: the torque continues from the held value
        (rate-limited), brakes release only once the torque holds the robot again."""
        self.stop_state = None
        self.last_call = None
        self.power = True  # brakes stay on until the torque is tracked again (see _release_brake)
        self._mismatch_run, self._mismatch_share = 0, 0.0
        if self.observer is not None:
            self.observer.reset()

    @property
    def stopped(self) -> bool:
        return self.stop_state is not None

    def watchdog_expired(self, now: float | None = None) -> bool:
        """True when more than ``watchdog_timeout`` has passed since the last ``filter`` call."""
        t = self.config.watchdog_timeout
        if t is None or self.last_call is None:
            return False
        return ((time.monotonic() if now is None else now) - self.last_call) > t

    @property
    def deadline(self) -> float | None:
        """The ``now`` by which the next ``filter`` call must come (None: no watchdog armed)."""
        t = self.config.watchdog_timeout
        return None if t is None or self.last_call is None else self.last_call + t

    # ------------------------------------------------------------------ the tick
    def filter(self, q: np.ndarray, dq: np.ndarray, tau_cmd: object, now: float | None = None) -> SafeCommand:
        """Return the safe torque for state (q, dq) and command ``tau_cmd``; never raises on bad input."""
        now = time.monotonic() if now is None else float(now)
        self.tick += 1
        reason = None
        # watchdog
        if self.watchdog_expired(now):
            late = (now - self.last_call) * 1e3  # type: ignore[operator]
            limit = self.config.watchdog_timeout * 1e3  # type: ignore[operator]
            reason = f"watchdog: {late:.1f} ms since the last command (timeout {limit:.1f} ms)"
            self.stop(self.config.stop_category["watchdog"], reason, "watchdog", now)
        self.last_call = now
        v_shape = self._v_shape
        if (type(q) is np.ndarray and type(dq) is np.ndarray and type(tau_cmd) is np.ndarray
                and q.dtype == np.float64 and dq.dtype == np.float64 and tau_cmd.dtype == np.float64
                and q.shape == self._q_shape and dq.shape == v_shape and tau_cmd.shape == v_shape
                and kernels.all_finite3(q, dq, tau_cmd)):
            # the usual tick: a valid state and a valid command, checked in one compiled call
            if self.tau_prev is None:
                self.start(q, now=now)
            tau: np.ndarray | None = tau_cmd.copy()  # the layer keeps it (tau_prev): the caller may reuse its array
        else:
            # state guard: without a valid state nothing can be controlled
            state_problem = self._state_problem(q, dq)
            if state_problem is not None:
                self.stop(self.config.stop_category["invalid_state"], f"invalid state: {state_problem}",
                          "invalid_state", now)
                return self._blind_stop(f"invalid state: {state_problem}")
            q = np.asarray(q, dtype=float)
            dq = np.asarray(dq, dtype=float)
            if self.tau_prev is None:
                self.start(q, now=now)
            # command guard
            checked = _as_command(tau_cmd, self.nv)
            if isinstance(checked, str):
                reason = f"invalid command: {checked}"
                self.stop(self.config.stop_category["invalid_command"], reason, "invalid_command", now)
                tau = None
            else:
                tau = checked
        s = self._tick_state(q, dq, observe=True)
        if s is None:  # no dynamics at this q: nothing can be planned
            problem = "invalid state: the mass matrix is not positive definite at q (a broken model?)"
            self.stop(self.config.stop_category["invalid_state"], problem, "invalid_state", now)
            return self._blind_stop(problem)
        outside = self._constrain(s)
        b = self._joint_bounds
        lo, hi, qlo, qhi = b.lo, b.hi, b.qlo, b.qhi
        if self.stop_state is None and outside is not None:
            reason = f"outside the safe set: {outside}"
            self.stop(self.config.stop_category["outside_safe_set"], reason, "outside_safe_set", now)
        if self._mismatch_share <= self._mismatch_limit:  # this tick's estimate inside the model's envelope
            self._mismatch_run = 0
        elif self.stop_state is None and self.observer is not None and self.observer.started:
            mismatch = self._model_mismatch(s)
            if mismatch is not None:
                reason = f"model_mismatch: {mismatch}"
                self.stop(self.config.stop_category["model_mismatch"], reason, "model_mismatch", now)
        if self.stop_state is not None:
            return self._stop_tick(s, tau, now, reason, lo, hi, qlo, qhi)
        rows = self._rows
        G, hrows = rows.G, rows.h
        # fast path: the command already satisfies everything; else the torque whose motion is
        # closest to the command's, every row hard (see _solve), in the same compiled call. The QP's
        # answer is checked, not trusted: one that misses a row falls back to _solve (daqp 0.11's
        # reusable Model reports "optimal" for inverted bounds; daqp_quadprog does not, but the
        # check costs less than a microsecond)
        tau_safe = np.empty(self.nv)  # a fresh array each tick: the command and tau_prev keep it
        passes, solved, n_codes, change, exitflag = qp.command(
            tau, lo, hi, s.Minv, s.qdd_free, qlo, qhi, G, hrows, self._inv_v2, self.tau_max, b.ids, self._row_base,
            self._sense_hard, tau_safe, self._codes_buf)
        if passes:
            self.tau_prev = tau
            if self.brake_engaged:
                self.brake_engaged = False  # after a reset: the command is tracked, the brakes may open
            return SafeCommand(tau, self._report(_EMPTY, 0.0, "pass"))
        if not solved:  # no torque meets every row: the least miss, or a stop
            ok, tau_safe, violation = self._solve(s, tau, lo, hi, qlo, qhi, rows, hard_infeasible=exitflag == -1)
            if not ok or violation > self.config.infeasible_tolerance:
                reason = ("infeasible: no torque keeps every barrier at this state "
                          f"(missed by {violation:.2f} x the planned braking)")
                self.stop(self.config.stop_category["infeasible"], reason, "infeasible", now)
                return self._stop_tick(s, tau, now, reason, lo, hi, qlo, qhi)
            tau_safe, codes, change = self._least_miss_terms(tau_safe, tau, s, rows)
        else:
            codes = self._codes_buf[:n_codes]
        active = self._names_of(codes)
        if self.brake_engaged and not any(a.startswith("torque_rate:") for a in active):
            self.brake_engaged = False  # after a reset: torque no longer ramping, the brakes may open
        self.tau_prev = tau_safe
        return SafeCommand(tau_safe, self._report(active, change, "filtered", reason=active[0] if active else None))

    # ------------------------------------------------------------------ pieces
    def _least_miss_terms(self, tau: np.ndarray, tau_cmd: np.ndarray, s: TickState,
                          rows: Rows | None) -> tuple[np.ndarray, np.ndarray, float]:
        """kernels.solution_terms of a least-miss torque at this tick's bounds, its rows not checked
        (it may miss them by design): (tau exact on the box, active codes, |tau - tau_cmd|)."""
        b = self._joint_bounds
        G, h = (rows.G, rows.h) if rows is not None else (self._no_rows_G, self._no_rows_h)
        _, tau, codes, change = kernels.solution_terms(tau, tau_cmd, b.lo, b.hi, self.tau_max, s.Minv, s.qdd_free,
                                                       b.qlo, b.qhi, b.ids, G, h, self._row_base, self._no_rows_G,
                                                       self._no_rows_h, self._no_rows_h)
        return tau, codes, change

    def _solve_hard_qp(self, H: np.ndarray, f: np.ndarray, A: np.ndarray, bu: np.ndarray,
                       bl: np.ndarray) -> tuple[np.ndarray, int]:
        """daqp on a QP with every row hard (the box first, then the rows of A): (x, exitflag)."""
        return qp.solve(H, f, A, bu, bl, self._sense_hard[: len(bu)])

    def _state_problem(self, q: object, dq: object) -> str | None:
        qa, dqa = _real_vector(q), _real_vector(dq)
        if isinstance(qa, str) or isinstance(dqa, str):
            return f"q or dq is {qa if isinstance(qa, str) else dqa}"
        if qa.shape != (self.robot.nq,):
            return f"q has shape {qa.shape}, expected ({self.robot.nq},)"
        if dqa.shape != (self.nv,):
            return f"dq has shape {dqa.shape}, expected ({self.nv},)"
        if not (np.isfinite(qa).all() and np.isfinite(dqa).all()):
            return "q or dq contains NaN or Inf"
        return None

    def _tick_state(self, q: np.ndarray, dq: np.ndarray, observe: bool = False) -> TickState | None:
        """The dynamics every constraint needs at (q, dq), and the built-in joint constraints'
        bounds; None when M(q) is not positive definite. ``observe``: (q, dq) is the measured state
        of this tick (filter's): the observer takes it, and h includes its estimate."""
        m, d = self.robot.model, self._data
        # M, h = C dq + g, g, the joint placements, Jacobians and their time variation in one pass
        pin.computeAllTerms(m, d, q, dq)
        obs = self.observer
        if observe and obs is not None:
            # brakes or no torque: the plant is not the model; a reading known bad: the momentum
            # residual of every joint is computed from it (M couples them), so none is trusted
            if self.brake_engaged or not self.power or self.unknown is not None:
                obs.reset()
                self._mismatch_share = 0.0
            else:  # its estimate is disturbance_hat, which tick_terms takes off h
                self._mismatch_share = obs.update(self._M_upper, self._h, dq, self.tau_prev)
        if self._payload_point:
            self._Jp[:] = pin.getFrameJacobian(m, d, self._payload_frame, pin.LOCAL_WORLD_ALIGNED)[:3]
        positions = self.robot.joint_positions(q)
        s = self._tick_state_buf  # its arrays are the buffers dynamics_terms rewrites
        b = self._joint_bounds
        # the dynamics, then the built-in joint constraints' kernels (see _constrain), in one call
        ok, self._compiled_outside, self._compiled_joint = kernels.tick_terms(
            self._M_upper, self._h, self._g, self.tau_prev, positions, dq, self.robot.damping, self.robot.friction,
            self.tau_max, self.rate_max, self.config.braking_fraction, self.dt, self._a_cap, self._M, self._Minv,
            self._work, s.h_rigid, b.values, b.ids, self._program, self._program_params, self.disturbance_hat,
            self.disturbance_bound, self._envelope, self._Jp, self.envelope_bound)
        if not ok:
            return None
        s.q, s.positions, s.dq, s.tau_prev = q, positions, dq, self.tau_prev  # type: ignore[assignment]
        s.tick = self.tick
        if self.collision is not None:
            self.collision.update_distances(d, positions)
        return s

    def _constrain(self, s: TickState) -> str | None:
        """Every constraint at ``s``: the joint constraints tighten the tick's bounds, the row
        constraints' rows are stacked (``self._rows``). Returns why the state is already outside
        the safe set (None: inside)."""
        b = self._joint_bounds
        # the built-in ones ran in _tick_state's compiled call (kernels.tick_terms); the others here
        k, joint = self._compiled_outside, self._compiled_joint
        outside = None if k < 0 else self._compiled[k].outside_reason(s, joint, self.robot.joint_names)
        for c in self._joint_constraints:
            joint = c.tighten(s, b)
            if joint >= 0 and outside is None:
                outside = c.outside_reason(s, joint, self.robot.joint_names)
        row_constraints = self._row_constraints
        if len(row_constraints) == 1:  # one part (the usual self-collision alone): its rows as they are
            c = row_constraints[0]
            self._rows = c.rows(s, self._data)
        elif row_constraints:
            self._stack_rows(s)
        if outside is None:
            for c in row_constraints:
                outside = c.outside_reason(s)
                if outside is not None:
                    break
        return outside

    def _model_mismatch(self, s: TickState) -> str | None:
        """Why the observer's estimate says the model no longer holds, or None: the estimate on some
        joint beyond (1 + mismatch_margin) x the declared envelope for mismatch_ticks ticks in a
        row. The envelope at this state: the observer's (model_mass_error of the model's torques,
        friction_error of the joints' damping and friction, 2 % of the torque limit), plus the
        payload error (kg) as a point mass at the end effector."""
        cfg, obs = self.config, self.observer
        assert obs is not None
        limit = self._mismatch_limit
        envelope = obs.envelope
        if self._payload_error_kg > 0:  # a point mass at the end effector: J^T m (a - g), a its acceleration
            J = self._Jp  # this tick's, from _tick_state
            dJ = pin.getFrameJacobianTimeVariation(self.robot.model, self._data, self._payload_frame,
                                                   pin.LOCAL_WORLD_ALIGNED)[:3]
            a = J @ obs.qdd + dJ @ s.dq  # LOCAL_WORLD_ALIGNED: d/dt (J dq), no cross term
            envelope = envelope + self._payload_error_kg * np.abs(J.T @ (a - self._gravity_vector))
        d_hat = obs.d_hat
        share = np.abs(d_hat) / envelope
        if np.all(share <= limit):
            self._mismatch_run = 0
            return None
        self._mismatch_run += 1
        if self._mismatch_run < cfg.mismatch_ticks:
            return None
        j = int(np.argmax(share))
        return (f"{self.robot.joint_names[j]}: the model misses {d_hat[j]:+.2f} Nm, {share[j]:.0%} of the declared "
                f"envelope ({envelope[j]:.2f} Nm) for {self._mismatch_run} ticks")

    def _full_joint_bounds(self, s: TickState) -> Bounds:
        """The acceleration constraints' bounds with all the braking the limits give (the
        least-miss QP's hard bounds)."""
        full = self._full_bounds
        full.values[2] = -np.inf
        full.values[3] = np.inf
        kernels.tighten_joint_bounds(self._program, self._program_params, s.positions, s.dq, s.tau_prev, self._work,
                                     s.dt, s.frac, True, full.values, full.ids)
        for c in self._acceleration_constraints:
            c.tighten(s, full, full=True)
        return full

    def _stack_rows(self, s: TickState) -> None:
        """The row constraints' rows as one :class:`Rows` (``self._rows``, ``self._row_owners``)."""
        parts, owners, start = [], [], 0
        for c in self._row_constraints:
            r = c.rows(s, self._data)
            if len(r.h):
                parts.append(r)
                owners.append((c, start))
                start += len(r.h)
        if len(parts) <= 1:
            self._rows = parts[0] if parts else self._no_rows
        else:
            self._rows = Rows(*(np.concatenate([getattr(r, f) for r in parts])
                                for f in ("G", "h", "pairs", "scale", "h_full", "t_full", "room")))
        self._row_owners = tuple(owners)
        self._row_owner_key = tuple(self._row_constraints.index(c) * 1_000_000 + k for c, k in owners)

    def _solve(self, s: TickState, target: np.ndarray, lo: np.ndarray, hi: np.ndarray, qlo: np.ndarray,
               qhi: np.ndarray, rows: Rows | None, qdd_target: np.ndarray | None = None,
               qdd_weight: np.ndarray | None = None, hard_infeasible: bool = False) -> tuple[bool, np.ndarray, float]:
        """The torque whose motion is closest to the target's, s.t. the box (hard) and the barrier
        rows (hard if they can all be met, else missed as little as possible).

        The distance is measured in joint acceleration, sum_i ((qdd_i - qdd_target_i) / v_max_i)^2
        (the velocity each joint would miss per second, relative to its limit), not in torque: a
        torque metric is free to correct a joint through its neighbours' torques, so braking one
        joint at its limit would swing the rest of the arm; and where the box cannot give every joint
        what it needs, no joint is sacrificed to the others. ``qdd_target`` defaults to the motion
        ``target`` (a torque) would cause.

        Returns (solved, tau, violation): violation is the largest amount by which a barrier row is
        missed, as a fraction of that row's planned braking deceleration (0 when all hold; a pair
        row's miss counts only if what it can cost in distance is not negligible, see below).
        """
        A = s.Minv
        nv = self.nv
        has_rows = rows is not None and len(rows.h) > 0
        Grows, hrows = (rows.G, rows.h) if has_rows else (self._no_rows_G, self._no_rows_h)  # type: ignore[union-attr]
        # distance in the motion each torque causes: sum_i w_i ((qdd_i - qdd_target_i) / v_max_i)^2,
        # qdd = Minv tau + qdd_free; for a command, qdd_target is the motion it asked for
        G, bu_all, bl_all = kernels.assemble_qp(A, s.qdd_free, qlo, qhi, lo, hi, Grows, hrows, self._all_joints)
        weight = self._inv_v2 if qdd_weight is None else self._inv_v2 * qdd_weight
        if qdd_target is None:  # a command: qdd_target is the motion it asked for
            H, f = kernels.motion_cost(A, weight, target)
        else:
            MD = A.T * weight  # Minv^T diag(w / v_max^2)
            H = MD @ A
            f = -(MD @ (qdd_target - s.qdd_free))
        # Hard rows first: when a torque meets every barrier, take the closest one exactly (the
        # caller may know already that none does: the same rows were infeasible in its own QP).
        if not hard_infeasible:
            x, exitflag = self._solve_hard_qp(H, f, G, bu_all, bl_all)
            if exitflag == 1:
                finite, x_box = kernels.clip_if_finite(x, lo, hi)
                if finite:
                    return True, x_box, 0.0
        # No torque meets every planned row. The planned rows brake at a fraction of what the limits
        # give (headroom); the full bounds (all the braking, and for pairs half their clearance, see
        # SelfCollisionBarrier.inequalities) are what must hold. Miss the planned rows as little as
        # possible, in least squares, each miss measured on its row's own scale, with an explicit
        # slack e >= 0 per row (kernels.least_miss_qp); the box and the full bounds stay hard.
        if has_rows and rows.h_full is None:  # type: ignore[union-attr]  # rows without a full form: no fallback
            return False, target, math.inf
        h_full, t_full, room = ((rows.h_full, rows.t_full, rows.room) if has_rows  # type: ignore[union-attr]
                                else (self._no_rows_h,) * 3)
        full = self._full_joint_bounds(s)
        flo, fhi, a_full = full.qlo, full.qhi, s.a_brake / s.frac
        Hs, fs, As, bu, bl = kernels.least_miss_problem(H, f, G, bu_all[nv:], bl_all[nv:], lo, hi, flo, fhi,
                                                        self.v_max, s.qdd_free, h_full, _SLACK_WEIGHT)
        r = nv + len(h_full)
        xs, exitflag = qp.solve(Hs, fs, As, bu, bl, self._sense_hard[: nv + 4 * r])
        if exitflag == 1:
            finite, x_box = kernels.clip_if_finite(xs, lo, hi)
            if finite:
                return True, x_box, 0.0
        # Not even the full bounds hold: the least miss of the planned rows (the full-bound rows,
        # the last r, dropped), and by how much it misses the full bounds, as a fraction of that
        # braking (at least 1 rad/s^2 or 1 m/s^2).
        xs, exitflag = qp.solve(Hs, fs, As[: 2 * r], bu[: nv + 3 * r], bl[: nv + 3 * r], self._sense_hard[: nv + 3 * r])
        if exitflag < 1 or not np.isfinite(xs).all():
            return False, target, math.inf
        x = np.clip(xs[:nv], lo, hi)
        qdd = A @ x + s.qdd_free
        viol = float(np.max(np.maximum(qdd - fhi, flo - qdd) / np.maximum(a_full, 1.0)))
        if has_rows:
            short = rows.G @ x - h_full  # m/s^2 of approach deceleration short of each full row
            miss = short / np.maximum(rows.scale / self.config.collision_braking_fraction, 1.0)  # type: ignore[union-attr]
            # What a miss can cost in distance: the approach speed it adds this tick (short * dt),
            # carried until full braking has ended the approach (t_full, + this tick). Below
            # NEGLIGIBLE_MISS_FRACTION of the pair's room to its full-row distance it is no reason
            # to stop (e.g. a pair 50 mm away whose approach acceleration, from the arm's speed,
            # its weak torque authority cannot reverse within the jerk-limited plan): the next
            # tick plans again from the state it leads to, with the room it leaves.
            cost = np.maximum(short, 0.0) * s.dt * (t_full + s.dt)
            negligible = cost <= NEGLIGIBLE_MISS_FRACTION * np.maximum(room, 0.0)
            viol = max(viol, float(np.max(np.where(negligible, 0.0, miss))))
        return True, x, max(viol, 0.0)

    def _names_of(self, codes: np.ndarray) -> tuple[str, ...]:
        """Constraint names of kernels.active_codes' codes: a code below ``_row_base`` is a name id
        (an index of ``constraint_names``), ``_row_base + r`` row r of the tick's rows, named by the
        constraint that gave it. The same limits tend to stay active tick after tick: the names of
        a set of codes are kept (a set with rows, with the rows' owners and indices)."""
        key: bytes | tuple[bytes, ...] = codes.tobytes()
        base = self._row_base
        has_rows = len(codes) and codes[-1] >= base  # row codes come last
        if has_rows:
            key = (key, self._rows.pairs.tobytes(), self._row_owner_key)
        names = self._names_cache.get(key)
        if names is not None:
            return names
        all_names = self.constraint_names
        out = []
        for code in codes.tolist():
            if code < base:
                out.append(all_names[code])
                continue
            r = code - base
            owner = self._row_owners[0][0]
            for c, first in self._row_owners:
                if first <= r:
                    owner = c
            out.append(all_names[owner.name_base + int(owner.row_name_ids[self._rows.pairs[r]])])
        names = tuple(out)
        if len(self._names_cache) >= 4096:  # bounded: at most 4096 sets
            self._names_cache.clear()
        self._names_cache[key] = names
        return names

    def _report(self, active: tuple[str, ...], intervention: float, mode: str,
                reason: str | None = None) -> SafetyReport:
        near, dist = None, math.inf
        if self.collision is not None and len(self._pairs):
            near, dist = self._pairs[self.collision.nearest_index].name, self.collision.nearest_distance
        return SafetyReport(active, intervention, near, dist, mode, self.stop_state, self.brake_engaged, self.power,
                            reason)

    # ------------------------------------------------------------------ stop controller
    def braking_time(self, dq: np.ndarray, q: np.ndarray) -> float:
        """Braking time (s) predicted from the limits: the torque swing, then decelerating every
        joint at the deceleration the torque limits allow at q."""
        s = self._tick_state(np.asarray(q, float), np.asarray(dq, float))
        return self._braking_time(s)

    def _braking_time(self, s: TickState) -> float:
        a_full = s.a_brake / self.config.braking_fraction
        j_full = s.jerk / self.config.braking_fraction
        ramp = (np.abs(s.qdd_prev) + a_full) / j_full  # the acceleration swings to braking first
        return float(np.max(ramp + np.abs(s.dq) / a_full))

    def _stop_tick(self, s: TickState, tau_cmd: np.ndarray | None, now: float, reason: str | None,
                   lo: np.ndarray, hi: np.ndarray, qlo: np.ndarray, qhi: np.ndarray) -> SafeCommand:
        st = self.stop_state
        assert st is not None
        if st.q is None:
            st.q, st.dq = s.q.copy(), s.dq.copy()
            st.tau_cmd = None if tau_cmd is None else tau_cmd.copy()
            st.predicted_stop_time = self._braking_time(s)
        at_rest = bool(np.all(np.abs(s.dq) < self.config.rest_velocity))
        if st.category == 0 or st.phase == "off":
            self.brake_engaged, self.power = True, False
            tau = np.zeros(self.nv)
            self.tau_prev = tau
            return self._stop_command(tau, tau_cmd, "stopped", reason)
        # at rest, or braking for well over the predicted time (a slow creep that friction and
        # the rate limit keep above rest_velocity): hold (or brake) from here
        overdue = now - st.time > 1.2 * st.predicted_stop_time + 0.05
        if st.phase == "braking" and (at_rest or overdue):
            st.rest_since = now if st.rest_since is None else st.rest_since
            if now - st.rest_since >= 0.0:
                # hold where it stopped, but never beyond a limit (a stop that ended past one pulls back)
                st.hold_positions = np.clip(s.positions, self.q_min + 1e-4, self.q_max - 1e-4)
                st.phase = "holding" if st.category == 2 else "braked"
        elif st.phase == "braking":
            st.rest_since = None
        if st.phase == "braked":  # category 1: brakes on, torque ramped down, then off
            self.brake_engaged = True
            tau = np.clip(np.zeros(self.nv), lo, hi)
            since = now if st.rest_since is None else st.rest_since
            if not tau.any() and now - since >= self.config.brake_settle_time:
                st.phase = "off"
                self.power = False
            self.tau_prev = tau
            return self._stop_command(tau, tau_cmd, "stopped", reason)
        # Braking (both categories): a path-preserving stop, joints close to a limit braking harder
        # (see kernels.stop_acceleration); while the box cannot give it yet, the torque in the box
        # closest to it in acceleration. Where that torque would break a position or velocity
        # barrier (a stop issued while a joint runs into its limit: the path-preserving braking is
        # shared by every joint and can be too gentle for that one), the torque closest to the
        # braking that keeps them (or misses them least). Holding (category 2): gravity
        # compensation plus a PD law on the stop posture, within the box, barriers kept alike.
        friction = self.robot.friction
        h_rigid = s.h_rigid - self.disturbance_hat  # the braking and the hold compensate the estimate too
        if st.phase == "braking":
            qdd_des, weight, inside = kernels.stop_acceleration(s.M, h_rigid, s.dq, lo, hi, s.positions, self.q_min,
                                                                self.q_max, s.jerk, s.dt)
            # the joints' damping and friction help braking: no feed-forward for them, except to
            # pull a joint that ended past its limit back (there friction holds it where it is)
            past = np.where(s.positions > self.q_max, -1.0, np.where(s.positions < self.q_min, 1.0, 0.0))
            tau = np.clip(s.M @ qdd_des + h_rigid + friction * past, lo, hi)
            if not inside:  # closest to it in acceleration (per v_max, weighted), within the box
                ok, tau_ls, _ = self._solve(s, tau, lo, hi, self._qdd_unbounded_lo, self._qdd_unbounded_hi, None,
                                            qdd_target=qdd_des, qdd_weight=weight)
                if ok:
                    tau = tau_ls
        else:
            err = s.positions - st.hold_positions  # type: ignore[operator]
            if self.unknown is not None:  # a reading known bad is no error to pull back from
                err = np.where(self.unknown, 0.0, err)
            qdd_des = -self.config.hold_stiffness * err - self.config.hold_damping * s.dq
            weight = None
            # friction would hold a joint a little off its hold posture: push through it when off by > 1 mrad
            tau = np.clip(s.M @ qdd_des + h_rigid - friction * np.tanh(err / 1e-3), lo, hi)
        # Both phases: the position and velocity barriers (bounds on qdd) and the rows (self-collision,
        # planes, TCP speed) still apply: braking along the path is no promise that the path stays
        # clear. Where the torque would break them, take the torque closest to the law's
        # *acceleration* that keeps them, or misses them least. (Closest to the motion of the
        # clipped torque it must not be: while the torque still ramps from braking, the clipping
        # and the arm's coupling make that motion an acceleration away from rest.)
        # The rows are taken only with every barrier held (at least to its full bound): where they
        # cannot all be, a least miss would trade the joint limits for the rows' margins, so the
        # stop keeps the joint barriers alone, as without the rows.
        if self.unknown is not None:  # no barrier from a reading known to be bad
            qlo, qhi = np.where(self.unknown, -np.inf, qlo), np.where(self.unknown, np.inf, qhi)
        rows = self._rows
        if st.phase == "braking":
            # braking slows every moving joint or holds its speed: no joint is sped up to meet another's
            # row (a bound toward rest on each moving joint's acceleration, kept as the barriers are)
            moving = np.abs(s.dq) > self.config.rest_velocity
            qhi = np.where(moving & (s.dq > 0.0), np.minimum(qhi, np.maximum(qlo, 0.0)), qhi)
            qlo = np.where(moving & (s.dq < 0.0), np.maximum(qlo, np.minimum(qhi, 0.0)), qlo)
        qdd = s.Minv @ tau + s.qdd_free
        breaks_joints = bool(np.any(qdd < qlo) or np.any(qdd > qhi))
        kept = False
        if rows is not None and len(rows.h) and np.any(rows.G @ tau > rows.h):
            ok, tau_b, miss = self._solve(s, tau, lo, hi, qlo, qhi, rows, qdd_target=qdd_des, qdd_weight=weight)
            if ok and miss == 0.0:
                tau, kept = tau_b, True
        if breaks_joints and not kept:
            ok, tau_b, _ = self._solve(s, tau, lo, hi, qlo, qhi, None, qdd_target=qdd_des, qdd_weight=weight)
            if ok:
                tau = tau_b
        self.tau_prev = tau
        mode = "stopping" if st.phase == "braking" else "stopped"
        return self._stop_command(tau, tau_cmd, mode, reason)

    def _stop_command(self, tau: np.ndarray, tau_cmd: np.ndarray | None, mode: str, reason: str | None) -> SafeCommand:
        change = math.inf if tau_cmd is None else float(np.linalg.norm(tau - tau_cmd))
        st = self.stop_state
        return SafeCommand(tau, self._report(_EMPTY, change, mode, reason or (st.reason if st else None)))

    def _blind_stop(self, reason: str) -> SafeCommand:
        """No valid state: brakes on, torque ramped toward zero within the rate bound."""
        self.brake_engaged = True
        if self.tau_prev is None:
            tau = np.zeros(self.nv)
        else:
            step = self.rate_max * self.dt
            tau = np.clip(np.zeros(self.nv), self.tau_prev - step, self.tau_prev + step)
        self.tau_prev = tau
        return SafeCommand(tau, SafetyReport(_EMPTY, math.inf, None, math.inf, "stopped", self.stop_state, True,
                                             self.power, reason))


def _severity(category: int) -> int:
    """Category 0 is the most drastic, then 1, then 2."""
    return {0: 3, 1: 2, 2: 1}[category]


def _real_vector(x: object) -> np.ndarray | str:
    """``x`` as float64, or what is wrong with it: only integers and reals are numbers here (a
    complex value would lose its imaginary part, a string or a bool would be read as a number)."""
    try:
        raw = np.asarray(x)
    except (TypeError, ValueError):
        return f"not a numeric vector ({type(x).__name__})"
    if raw.dtype.kind not in "iuf":
        return f"not a real numeric vector ({type(x).__name__} of {raw.dtype})"
    return raw.astype(float, copy=False)


def _as_command(tau: object, nv: int) -> np.ndarray | str:
    """The command as a float64 vector, or a string saying what is wrong with it."""
    if tau is None:
        return "no command (None)"
    if type(tau) is np.ndarray and tau.dtype == np.float64 and tau.shape == (nv,):
        if kernels.all_finite(tau, tau[:0]):
            return tau.copy()
        arr = tau
    else:
        arr = _real_vector(tau)
        if isinstance(arr, str):
            return arr
    if arr.shape != (nv,):
        return f"shape {arr.shape}, expected ({nv},)"
    if not np.isfinite(arr).all():
        bad = np.flatnonzero(~np.isfinite(arr))
        return f"non-finite value {arr[bad[0]]} at joint index {int(bad[0])}"
    return arr.copy()
