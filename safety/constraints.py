"""Safety constraints on the joint torque, one small class each (in the style of mink's limits).

Each constraint computes, at the current state, linear inequalities on the torque ``tau``:

- :class:`TorqueLimit`, :class:`TorqueRateLimit` return a box ``lo <= tau <= hi``
  (``G = [I; -I]``);
- :class:`PositionBarrier`, :class:`VelocityBarrier` return bounds on the joint acceleration
  ``lo <= qdd <= hi``; with ``qdd = M^-1 (tau - h)`` that is ``G = [M^-1; -M^-1]``;
- :class:`SelfCollisionBarrier` returns rows ``G tau <= h`` on the pairs' distance accelerations.

The layer intersects the boxes and stacks the rest into one small QP.

Barriers are discrete-time and respect both limits of the actuator: the torque limit (a planned
braking deceleration ``a``) and the torque-rate limit (a planned jerk ``j``: the acceleration
cannot jump from its current value to ``-a``, it ramps down). A boundary at distance ``D``
approached at speed ``v`` is safe when, after this tick, ramping the acceleration down at ``j``
and then braking at ``a`` stops before it (:func:`tether.safety.kernels.stopping_margin`).
:func:`tether.safety.kernels.approach_bound` gives the largest acceleration toward the boundary
this tick that keeps the next state safe; ramping down by ``j T`` next tick keeps the same plan,
so the constraint stays feasible from tick to tick (up to model error, which the QP's soft rows
and the planning headroom absorb). ``a`` and ``j`` are chosen so that all joints can brake at
once (:func:`tether.safety.kernels.braking_parameters`).
"""

from __future__ import annotations

import ctypes
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pinocchio as pin

from tether.robots import Robot

from . import kernels


@dataclass
class TickState:
    """What every constraint needs at one tick (arrays per DOF, ``joint_names`` order). The layer
    keeps one TickState, its arrays the layer's buffers, and rewrites it every tick: valid for one
    ``filter`` call."""

    q: np.ndarray  # configuration (nq)
    positions: np.ndarray  # joint positions (nv), rad or m
    dq: np.ndarray  # rad/s
    dt: float  # control period T, s
    M: np.ndarray  # mass matrix (nv x nv)
    Minv: np.ndarray  # its inverse: qdd = Minv @ tau + qdd_free
    h: np.ndarray  # nonlinear effects (Nm): M qdd + h = tau
    qdd_free: np.ndarray  # -Minv @ h: acceleration at zero torque, rad/s^2
    tau_prev: np.ndarray  # last forwarded torque (Nm)
    qdd_prev: np.ndarray  # acceleration tau_prev gives at this state, rad/s^2
    a_brake: np.ndarray  # planned braking deceleration per joint (rad/s^2), > 0
    jerk: np.ndarray  # planned rate of change of acceleration per joint (rad/s^3), > 0
    jump: np.ndarray  # most the acceleration can change in one tick within the rate box (rad/s^2)
    frac: float = 1.0  # the braking fraction a and jerk were planned with (a / frac: all the limits give)
    h_rigid: np.ndarray | None = None  # C dq + g alone (h without the joints' damping and friction)
    qdd_unknown: np.ndarray | None = None  # rad/s^2 the model cannot predict (friction at rest), per joint
    qdd_gain: np.ndarray | None = None  # the most a torque's acceleration may be on the arm, x the model's (>= 1)
    qdd_box: np.ndarray | None = None  # rad/s^2 the torque box reaches per joint, sum_k |M^-1_ik| tau_max_k
    tick: int = 0  # the layer's tick count (what is computed once per tick is keyed on it)


class Bounds:
    """The bounds the joint constraints build at one tick: the box ``lo <= tau <= hi`` (Nm) and
    ``qlo <= qdd <= qhi`` (rad/s^2), each side with the name id of the constraint that set it
    (``ids`` rows: lo, hi, qlo, qhi; -1: none). Rewritten every tick (kernels.dynamics_terms
    empties it, then each constraint tightens it)."""

    def __init__(self, nv: int) -> None:
        self.values = np.empty((4, nv))
        self.ids = np.full((4, nv), -1, dtype=np.int64)
        self.lo, self.hi, self.qlo, self.qhi = self.values


class JointConstraint(ABC):
    """A constraint that bounds each joint's torque (``acts_on = "torque"``) or acceleration
    (``"acceleration"``) from both sides; named ``kind:joint:lower|upper``. ``name_base`` is the id of
    its first name in the layer's list (set by the layer)."""

    kind = ""
    acts_on = "acceleration"
    name_base = 0
    #: the built-in constraints' code in kernels.tighten_joint_bounds (None: the layer calls tighten)
    kernel_code: int | None = None

    def kernel_params(self) -> np.ndarray:
        """The rows of parameters (each nv long) kernels.tighten_joint_bounds reads for this
        constraint, where it has a ``kernel_code``."""
        return np.zeros((0, 0))

    def names(self, joint_names: tuple[str, ...]) -> tuple[str, ...]:
        return tuple(f"{self.kind}:{j}:{side}" for j in joint_names for side in ("lower", "upper"))

    @abstractmethod
    def tighten(self, s: TickState, b: Bounds, full: bool = False) -> int:
        """Intersect ``b`` with this constraint's bounds at ``s``; ``full``: with all the braking the
        limits give (no planning headroom, no robust tightening: what must hold before a miss counts
        as infeasible). Returns the first joint already outside the safe set (-1: none)."""

    def outside_reason(self, s: TickState, joint: int, joint_names: tuple[str, ...]) -> str:
        return f"{joint_names[joint]} outside {self.kind} limits"

    def bounds(self, s: TickState) -> tuple[np.ndarray, np.ndarray]:
        """This constraint's bounds alone at ``s`` (on tau or on qdd): :meth:`tighten` on an empty box."""
        b = Bounds(len(s.dq))
        b.values[0::2] = -np.inf
        b.values[1::2] = np.inf
        self.tighten(s, b)
        return (b.lo, b.hi) if self.acts_on == "torque" else (b.qlo, b.qhi)


class TorqueLimit(JointConstraint):
    """|tau| <= tau_max (Nm): the effort limits times derating, exactly."""

    kind = "torque"
    acts_on = "torque"
    kernel_code = kernels.JC_TORQUE

    def __init__(self, tau_max: np.ndarray) -> None:
        self.tau_max = np.asarray(tau_max, dtype=float)
        self._lo = -self.tau_max

    def kernel_params(self) -> np.ndarray:
        return np.vstack([self._lo, self.tau_max])

    def tighten(self, s: TickState, b: Bounds, full: bool = False) -> int:
        kernels.tighten_box(self._lo, self.tau_max, b.lo, b.hi, b.ids[0], b.ids[1], self.name_base)
        return -1


class TorqueRateLimit(JointConstraint):
    """|tau - tau_prev| <= rate_max * dt (rate_max in Nm/s)."""

    kind = "torque_rate"
    acts_on = "torque"
    kernel_code = kernels.JC_TORQUE_RATE

    def __init__(self, rate_max: np.ndarray) -> None:
        self.rate_max = np.asarray(rate_max, dtype=float)

    def kernel_params(self) -> np.ndarray:
        return self.rate_max[None, :].copy()

    def tighten(self, s: TickState, b: Bounds, full: bool = False) -> int:
        kernels.tighten_rate_box(s.tau_prev, self.rate_max, s.dt, b.lo, b.hi, b.ids[0], b.ids[1], self.name_base)
        return -1


class PositionBarrier(JointConstraint):
    """Keeps each bounded joint inside [q_min, q_max] (rad or m) by braking early enough, with the
    deceleration the torque limits leave at the current state (so a fast joint starts in time).
    A position more than ``tolerance`` past a limit is outside the safe set."""

    kind = "position"
    kernel_code = kernels.JC_POSITION

    def __init__(self, q_min: np.ndarray, q_max: np.ndarray, tolerance: float = 1e-3, latency_s: float = 0.0,
                 band: float = 0.0, held: bool = True) -> None:
        self.q_min = np.asarray(q_min, dtype=float)
        self.q_max = np.asarray(q_max, dtype=float)
        self.tolerance = float(tolerance)
        self.latency_s = float(latency_s)  # s the command waits before it acts (held for this plus a period)
        self.band = float(band)  # rad (m) a position reading may be off
        self.held = bool(held)  # sample-and-hold: the position moves by the period at the end speed
        self._no_unknown = np.zeros(len(self.q_min))
        self._no_gain = np.ones(len(self.q_min))
        self._no_box = np.full(len(self.q_min), -np.inf)  # unknown: ask no more than every joint gets at once

    def kernel_params(self) -> np.ndarray:
        n = len(self.q_min)
        return np.vstack([self.q_min, self.q_max, np.full(n, self.tolerance), np.full(n, self.latency_s),
                          np.full(n, self.band), np.full(n, float(self.held))])

    def tighten(self, s: TickState, b: Bounds, full: bool = False) -> int:
        unknown = self._no_unknown if full or s.qdd_unknown is None else s.qdd_unknown
        gain = self._no_gain if full or s.qdd_gain is None else s.qdd_gain
        box = self._no_box if s.qdd_box is None else s.qdd_box
        return kernels.tighten_position(s.positions, s.dq, s.qdd_prev, self.q_min, self.q_max, s.a_brake, s.jerk,
                                        s.frac if full else 1.0, s.jump, s.dt, unknown, s.qdd_free, gain, box, b.qlo,
                                        b.qhi, b.ids[2], b.ids[3], self.name_base, self.tolerance, self.latency_s,
                                        self.band, s.frac, self.held)

    def outside_reason(self, s: TickState, joint: int, joint_names: tuple[str, ...]) -> str:
        return (f"{joint_names[joint]} at {s.positions[joint]:.4f} outside "
                f"[{self.q_min[joint]:.4f}, {self.q_max[joint]:.4f}]")


class VelocityBarrier(JointConstraint):
    """|dq| <= v_max (rad/s): the acceleration must be able to ramp to zero (at the planned jerk)
    before the velocity reaches ``v_plan`` (<= v_max: a reserve for the one-tick prediction
    error; see :func:`tether.safety.kernels.velocity_bound`). Faster than ``v_max (1 +
    tolerance)`` is outside the safe set."""

    kind = "velocity"
    kernel_code = kernels.JC_VELOCITY

    def __init__(self, v_max: np.ndarray, v_plan: np.ndarray | None = None, tolerance: float = 0.02,
                 latency_s: float = 0.0, band: float = 0.0) -> None:
        self.v_max = np.asarray(v_max, dtype=float)
        self.v_plan = self.v_max if v_plan is None else np.asarray(v_plan, dtype=float)
        self.tolerance = float(tolerance)
        self.latency_s = float(latency_s)  # s the command waits before it acts (held for this plus a period)
        self.band = float(band)  # rad/s (m/s) a velocity reading may be off
        self._no_unknown = np.zeros(len(self.v_max))
        self._no_gain = np.ones(len(self.v_max))

    def kernel_params(self) -> np.ndarray:
        n = len(self.v_max)
        return np.vstack([self.v_plan, self.v_max, np.full(n, self.tolerance), np.full(n, self.latency_s),
                          np.full(n, self.band)])

    def tighten(self, s: TickState, b: Bounds, full: bool = False) -> int:
        unknown = self._no_unknown if full or s.qdd_unknown is None else s.qdd_unknown
        gain = self._no_gain if full or s.qdd_gain is None else s.qdd_gain
        return kernels.tighten_velocity(s.dq, self.v_plan, self.v_max, s.jerk, s.frac if full else 1.0, s.dt,
                                        unknown, s.qdd_free, gain, b.qlo, b.qhi, b.ids[2], b.ids[3], self.name_base,
                                        self.tolerance, s.qdd_prev, self.latency_s, self.band)

    def outside_reason(self, s: TickState, joint: int, joint_names: tuple[str, ...]) -> str:
        return f"{joint_names[joint]} at {s.dq[joint]:.3f} rad/s beyond v_max {self.v_max[joint]:.3f}"


@dataclass
class Rows:
    """Rows G tau <= h of a row constraint (self-collision, safety planes, TCP speed), one per
    constrained distance or speed."""

    G: np.ndarray  # (m, nv)
    h: np.ndarray  # (m,)
    pairs: np.ndarray  # (m,) the constraint's own index of each row (a pair, a plane's frame, ...)
    scale: np.ndarray  # (m,) planned braking deceleration of each row (m/s^2), to measure a miss
    # The same rows with all the braking the limits give (no planning headroom), keeping
    # FULL_CLEARANCE_FRACTION x their clearance: what the layer checks before it calls a miss
    # infeasible. h_full (m,), t_full: how long that braking takes to end each row's approach (s),
    # room: the distance each row has left to the full rows' distance (m; 0: a miss always counts).
    # (None: the rows have no full form: a miss of them is infeasible.)
    h_full: np.ndarray | None = None
    t_full: np.ndarray | None = None
    room: np.ndarray | None = None


#: the self-collision barrier's rows (the name the layer's callers know them by)
CollisionRows = Rows


class RowConstraint(ABC):
    """A constraint that returns rows G tau <= h (:class:`Rows`) at each tick. ``names`` lists
    what it can report; ``row_name_ids[rows.pairs[r]] + name_base`` names row r."""

    kind = ""
    name_base = 0
    names: tuple[str, ...] = ()
    row_name_ids: np.ndarray = np.zeros(0, dtype=np.int64)

    @abstractmethod
    def rows(self, s: TickState, data: pin.Data) -> Rows:
        """The rows at ``s``; ``data`` holds ``pin.computeAllTerms`` at (s.q, s.dq) (placements,
        joint Jacobians and their time variation). Valid for this tick."""

    def outside_reason(self, s: TickState) -> str | None:
        """Why the state is already outside this constraint's safe set (None: inside), from the
        last :meth:`rows` call's terms."""
        return None


#: a missed collision row is infeasible only if full braking cannot keep the pair this fraction of
#: its clearance apart (see SelfCollisionBarrier.inequalities)
FULL_CLEARANCE_FRACTION = 0.5
#: ... and only if what the miss can cost in distance exceeds this fraction of the room the pair
#: has left to that distance (see SafetyLayer._solve)
NEGLIGIBLE_MISS_FRACTION = 1e-2
#: the temporal coherence computes one stale pair afresh every this many calls (round robin)
REFRESH_EVERY = 4
#: Pinocchio's one-DOF joint models (shortname) by kind, for the coherence levers
_REVOLUTE = {f"JointModel{k}{a}" for k in ("R", "RUB") for a in "XYZ"}
_PRISMATIC = {f"JointModelP{a}" for a in "XYZ"}
#: a coal DistanceResult read as doubles from its min_distance: min_distance, the normal (3), the
#: nearest point on a (3), on b (3) (coal 3's member order; checked before use, see result_block)
RESULT_FIELDS = 10


def result_block(model: pin.Model, gm: pin.GeometryModel, gd: pin.GeometryData,
                 configurations: Iterable[np.ndarray]) -> np.ndarray | None:
    """A read-only ``(pairs, RESULT_FIELDS)`` numpy view of ``gd``'s distance results, in the
    memory coal writes them to: ``[:, 0]`` min_distance (m), ``[:, 1:4]`` the normal, ``[:, 4:7]``
    and ``[:, 7:10]`` the nearest points on a and b (m, world frame). None where that memory does
    not have this layout.

    Why: every getter of a result (``min_distance``, ``getNearestPoint1``, ...) is a Python call
    that builds a new object: the rows of the near pairs cost many of them a tick, a gather from
    this view one compiled call. ``gd.distanceResults`` is a std::vector
    (contiguous, one stride, never resized for the life of ``gd``) of ``coal::DistanceResult``,
    whose ``min_distance``, ``normal`` and ``nearest_points`` follow one another. That is coal's
    implementation, not its API, so it is checked before it is trusted: the normals must lie one
    stride apart, and after ``pin.computeDistances`` at each configuration given, every field of
    every result must equal its getter's value exactly. Any difference (another coal) gives None,
    and the caller reads the getters. The view is valid while ``gd`` lives (keep both together).
    """
    n = len(gm.collisionPairs)
    if n < 1 or len(gd.distanceResults) != n:
        return None
    results = [gd.distanceResults[i] for i in range(n)]
    addresses = [int(r.normal.__array_interface__["data"][0]) for r in results]
    stride = addresses[1] - addresses[0] if n > 1 else 8 * RESULT_FIELDS
    if stride < 8 * RESULT_FIELDS or stride % 8 or np.any(np.diff(addresses) != stride):
        return None
    # from the first result's min_distance (the double before its normal) to the last's far point
    block = _strided_view(addresses[0] - 8, n, stride, RESULT_FIELDS)

    def getters() -> np.ndarray:
        return np.array([[r.min_distance, *r.normal, *r.getNearestPoint1(), *r.getNearestPoint2()] for r in results])

    return block if _equals_getters(model, gm, gd, configurations, block, getters, distances=True) else None


def _strided_view(address: int, n: int, stride: int, fields: int) -> np.ndarray:
    """A read-only (n, fields) float64 view of memory from ``address``, rows ``stride`` bytes apart."""
    count = (stride // 8) * (n - 1) + fields
    flat = np.ctypeslib.as_array(ctypes.cast(address, ctypes.POINTER(ctypes.c_double)), shape=(count,))
    return np.lib.stride_tricks.as_strided(flat, shape=(n, fields), strides=(stride, 8), writeable=False)


def _equals_getters(model: pin.Model, gm: pin.GeometryModel, gd: pin.GeometryData,
                    configurations: Iterable[np.ndarray], block: np.ndarray, getters: Callable[[], np.ndarray],
                    distances: bool) -> bool:
    """Whether ``block`` equals ``getters()`` exactly after the placements (and with ``distances``,
    every pair's distance) are computed at each of ``configurations`` (at least one)."""
    data = model.createData()
    checked = 0
    for q in configurations:
        pin.forwardKinematics(model, data, q)
        pin.updateGeometryPlacements(model, data, gm, gd)
        if distances:
            pin.computeDistances(gm, gd)
        if not np.array_equal(block, getters()):
            return False
        checked += 1
    return checked > 0


PLACEMENT_FIELDS = 12


def _se3_vector_view(placements: Any, n: int) -> np.ndarray | None:
    """A read-only (n, PLACEMENT_FIELDS) view of a std::vector of ``pin.SE3`` (an Eigen 3x3 rotation,
    column-major, then the translation), where its elements lie one stride apart with that layout;
    else None. Its values are not checked here (the callers compare them with the getters)."""
    rot = [int(placements[i].rotation.__array_interface__["data"][0]) for i in range(n)]
    trans = [int(placements[i].translation.__array_interface__["data"][0]) for i in range(n)]
    stride = rot[1] - rot[0] if n > 1 else 8 * PLACEMENT_FIELDS
    if (stride < 8 * PLACEMENT_FIELDS or stride % 8 or np.any(np.diff(rot) != stride)
            or any(t - r != 72 for r, t in zip(rot, trans, strict=True))):
        return None
    return _strided_view(rot[0], n, stride, PLACEMENT_FIELDS)


def placement_block(model: pin.Model, gm: pin.GeometryModel, gd: pin.GeometryData,
                    configurations: Iterable[np.ndarray]) -> np.ndarray | None:
    """A read-only ``(geometries, PLACEMENT_FIELDS)`` numpy view of ``gd.oMg``, the geometries'
    world placements, in the memory Pinocchio writes them to: ``[:, 0:9]`` the rotation
    (column-major), ``[:, 9:12]`` the translation (m). None where that memory does not have this
    layout.

    Why: reading a placement through ``gd.oMg[i]`` is a Python call or two per geometry; the
    temporal-coherence bound (:func:`tether.safety.kernels.coherence_select`) reads all
    17 of a Panda's every tick, from this view, in compiled code. ``gd.oMg`` is a std::vector
    (contiguous, never resized for the life of ``gd``) of ``pin.SE3``, an Eigen 3x3 rotation then a
    3-vector. As with :func:`result_block`, that is the implementation, not the API, so it is
    checked before it is trusted: the rotations one stride apart, each translation right after its
    rotation, and after ``pin.updateGeometryPlacements`` at each configuration given, every entry
    equal to the getters' exactly. Any difference gives None (the caller uses the joint-space bound
    alone). The view is valid while ``gd`` lives (keep both together).
    """
    n = len(gm.geometryObjects)
    if n < 1 or len(gd.oMg) != n:
        return None
    block = _se3_vector_view(gd.oMg, n)
    if block is None:
        return None

    def getters() -> np.ndarray:
        return np.array([[*gd.oMg[i].rotation.ravel(order="F"), *gd.oMg[i].translation] for i in range(n)])

    return block if _equals_getters(model, gm, gd, configurations, block, getters, distances=False) else None


def joint_placement_block(model: pin.Model, data: pin.Data,
                          configurations: Iterable[np.ndarray]) -> np.ndarray | None:
    """A read-only ``(joints, PLACEMENT_FIELDS)`` numpy view of ``data.oMi``, the joints' world
    placements, in the memory Pinocchio writes them to (as :func:`placement_block` for the
    geometries, and checked the same way: layout, then every entry equal to the getters' after
    ``pin.forwardKinematics`` at each configuration given); None where it has another layout.
    The view is valid while ``data`` lives."""
    n = model.njoints
    if n < 1 or len(data.oMi) != n:
        return None
    block = _se3_vector_view(data.oMi, n)
    if block is None:
        return None
    checked = 0
    for q in configurations:
        pin.forwardKinematics(model, data, q)
        getters = np.array([[*data.oMi[i].rotation.ravel(order="F"), *data.oMi[i].translation] for i in range(n)])
        if not np.array_equal(block, getters):
            return None
        checked += 1
    return block if checked else None


class JointPlacements:
    """The joints' world placements of one Pinocchio ``Data`` (and its Jacobians, with the layer's
    work buffer: what the Cartesian kernels read) as a ``(joints, PLACEMENT_FIELDS)`` array for
    compiled code: a view of the Data's memory (:func:`joint_placement_block`), or,
    where that layout is not Pinocchio's, a buffer that :meth:`sync` fills from the getters."""

    def __init__(self, robot: Robot, data: pin.Data, work: np.ndarray) -> None:
        rng = np.random.default_rng(0)
        configurations = [robot.home, *(robot.random_configuration(rng) for _ in range(2))]
        view = joint_placement_block(robot.model, data, configurations)
        self._data = data
        self.J, self.dJ = data.J, data.dJ  # views: Pinocchio writes the joint Jacobians in place
        self.work = work  # the layer's terms of the tick (kernels.W_* rows and M^-1)
        self.is_view = view is not None
        self.block = view if view is not None else np.zeros((robot.model.njoints, PLACEMENT_FIELDS))

    def sync(self) -> np.ndarray:
        """The block, current after the Data's forward kinematics."""
        if not self.is_view:
            oMi = self._data.oMi
            for i in range(len(self.block)):
                self.block[i, :9] = oMi[i].rotation.ravel(order="F")
                self.block[i, 9:] = oMi[i].translation
        return self.block


class SelfCollisionBarrier(RowConstraint):
    """Keeps every checked pair at least ``d_min`` (m) apart.

    For the nearest pairs within ``d_influence``: with unit normal n from a to b and closest points
    p_a, p_b, the distance rate is ``d' = n^T (J_b - J_a) dq = J_d dq`` and its second derivative
    ``d'' = J_d qdd + c``, c the velocity-product term (the classical accelerations of the points
    at qdd = 0). The approach acceleration ``-d''`` is bounded like a joint approaching a limit,
    braking at the deceleration the joints' planned braking gives along J_d
    (:func:`tether.safety.kernels.collision_rows`).
    """

    kind = "collision"

    def __init__(self, robot: Robot, d_min: float, d_influence: float, braking_fraction: float,
                 max_pairs: int, tau_max: np.ndarray, rate_max: np.ndarray) -> None:
        self.robot = robot
        # Per-pair clearance: d_min, or half of what the pair ever reaches if it never collides
        # (structurally close links cannot keep d_min everywhere; see sampled_clearance).
        reach = robot.collision.sampled_clearance() if robot.collision.pairs else np.zeros(0)
        self.d_min = np.where(reach > 0.0, np.minimum(float(d_min), 0.5 * reach), float(d_min))
        self.d_influence = float(d_influence)
        self.braking_fraction = float(braking_fraction)
        self.max_pairs = int(max_pairs)
        self.min_row_deceleration = 0.1  # m/s^2: below it a pair's distance is insensitive to torque
        self._tau_max = np.asarray(tau_max, dtype=float)
        self._rate_max = np.asarray(rate_max, dtype=float)
        self.model = robot.model
        col = robot.collision
        self.pairs = col.pairs
        self.gm = col.geometry_model
        # Own GeometryData: the robot's collision model may be queried by others between ticks.
        self.gd = pin.GeometryData(self.gm)
        for req in self.gd.distanceRequests:
            req.enable_signed_distance = True
        self._results = [self.gd.distanceResults[i] for i in range(len(self.pairs))]
        # the results as one view of coal's memory (see result_block), checked at home and at two
        # seeded configurations; None: read them through the getters
        rng = np.random.default_rng(0)
        configurations = [robot.home, *(robot.random_configuration(rng) for _ in range(2))]
        block = result_block(self.model, self.gm, self.gd, configurations)
        # where coal's memory has another layout, the same block is a buffer the getters fill (one
        # path downstream: every reader reads the block)
        self._block_is_view = block is not None
        self._block = block if block is not None else np.zeros((len(self.pairs), RESULT_FIELDS))
        self._min_distance = self._block[:, 0]
        # the geometries' placements (checked at the same configurations), for the tighter coherence
        # bound (see update_distances); with each pair's geometries and the bounding sphere of its
        # geometry b (in b's frame)
        poses = placement_block(self.model, self.gm, self.gd, configurations) if self.pairs else None
        self._poses = poses if poses is not None else np.zeros((0, PLACEMENT_FIELDS))
        self._pair_geoms = np.array([[cp.first, cp.second] for cp in self.gm.collisionPairs],
                                    dtype=np.int64).reshape(-1, 2)
        spheres = []  # (also the coherence levers')
        for go in self.gm.geometryObjects:
            go.geometry.computeLocalAABB()
            spheres.append([*np.asarray(go.geometry.aabb_center, dtype=float), float(go.geometry.aabb_radius)])
        spheres_a = np.array(spheres, dtype=float).reshape(-1, 4)
        self._centers, self._radii = spheres_a[:, :3].copy(), spheres_a[:, 3].copy()
        self._rel_poses = np.zeros((len(self.pairs), PLACEMENT_FIELDS))  # at the last update_distances
        nv = robot.nv
        support = np.zeros((self.model.njoints, nv), dtype=np.int8)  # DOFs that move each joint's body
        for jid in range(1, self.model.njoints):
            for sj in self.model.supports[jid]:
                if sj > 0:
                    jm = self.model.joints[sj]
                    support[jid, jm.idx_v : jm.idx_v + jm.nv] = 1
        self._support_a = support[[p.joint_a for p in self.pairs]] if self.pairs else np.zeros((0, nv), np.int8)
        self._support_b = support[[p.joint_b for p in self.pairs]] if self.pairs else np.zeros((0, nv), np.int8)
        # temporal coherence (see update_distances)
        self.lever = self._levers(robot)
        self._prev_positions: np.ndarray | None = None
        self._calls = 0  # round robin: one pair computed afresh every REFRESH_EVERY calls, whatever the bound says
        self._moved = np.zeros(len(self.pairs))  # bound on how far each pair approached since computed
        self.pairs_computed = 0  # pairs the last update_distances computed for the coherence bound
        self._idx_buf = np.empty(len(self.pairs), dtype=np.int64)
        self.nearest_index, self.nearest_distance = 0, np.inf
        link_pairs = {name: k for k, name in enumerate(dict.fromkeys(p.name for p in self.pairs))}
        self._link_pair_id = np.array([link_pairs[p.name] for p in self.pairs], dtype=np.int64)
        # a link pair with several geometries is several pairs of one name
        self.names = tuple(f"collision:{name}" for name in link_pairs)
        self.row_name_ids = self._link_pair_id
        self._link_level = np.empty(len(link_pairs))  # per link pair: its nearest kept distance (scratch)
        self.distances = np.full(len(self.pairs), np.inf)
        self._views_of: pin.Data | None = None  # the Data whose J, dJ views inequalities keeps
        self._J = self._dJ = np.zeros((0, 0))
        # near_pair_rows' output: G, the rows' pairs, h, scale, h_full, t_full, room
        n_pairs = len(self.pairs)
        self._row_bufs = (np.zeros((n_pairs, nv)), np.zeros(n_pairs, dtype=np.int64),
                          *(np.zeros(n_pairs) for _ in range(5)))
        self._empty = CollisionRows(np.zeros((0, nv)), np.zeros(0), np.zeros(0, dtype=np.int64), np.ones(0))
        self._rows_of: dict[int, CollisionRows] = {}  # inequalities' result per row count (views of _row_bufs)

    def _levers(self, robot: Robot) -> np.ndarray:
        """``lever[p, k]`` (m per rad, or per m): how far a unit move of DOF k can move pair p's
        geometries relative to each other, at any configuration.

        Only the DOFs between the two geometries' joints move one relative to the other (a DOF
        supporting both moves them together). A revolute DOF k moves a point at most by its
        distance from k's axis times the angle, and that distance is at most the chain of joint
        offsets from k to the geometry's joint plus the geometry's bounding radius in its joint's
        frame (triangle inequality, whatever the joints in between do); a prismatic DOF moves it by
        the displacement. Other joint types get the robot's reach (2 L per unit, as a bound
        that holds for any joint).
        """
        m, gm = self.model, self.gm
        nv = robot.nv
        pin.forwardKinematics(m, robot.data, robot.home)
        reach = max(1.0, max(float(np.linalg.norm(robot.data.oMi[j].translation)) for j in range(m.njoints)) + 0.3)
        offset = np.array([float(np.linalg.norm(m.jointPlacements[j].translation)) for j in range(m.njoints)])

        def radius(gid: int) -> float:  # of the geometry's bounding sphere, about its joint's origin
            centre = gm.geometryObjects[gid].placement.act(self._centers[gid])
            return float(np.linalg.norm(centre)) + float(self._radii[gid])

        lever = np.zeros((len(self.pairs), nv))
        for n, p in enumerate(self.pairs):
            for geom, joint, other in ((p.geom_a, p.joint_a, p.joint_b), (p.geom_b, p.joint_b, p.joint_a)):
                r_geom = radius(gm.getGeometryId(geom))
                chain = list(m.supports[joint])  # root .. joint
                shared = set(m.supports[other])
                for pos, k in enumerate(chain):
                    if k == 0 or k in shared:
                        continue
                    jm = m.joints[k]
                    kind = jm.shortname()
                    if kind in _PRISMATIC or kind.startswith("JointModelPrismatic"):
                        arm = 1.0
                    elif kind in _REVOLUTE or kind.startswith("JointModelRevolute"):
                        arm = float(offset[chain[pos + 1:]].sum()) + r_geom if pos + 1 < len(chain) else r_geom
                    else:
                        arm = 2.0 * reach
                    lever[n, jm.idx_v : jm.idx_v + jm.nv] += arm
        return lever

    def update_distances(self, data: pin.Data, positions: np.ndarray | None = None) -> np.ndarray:
        """Pair distances (m) from the placements in ``data`` (after forward kinematics at ``positions``).

        Temporal coherence: between two calls a pair approaches by at most
        ``lever @ |positions - previous|`` (see :meth:`_levers`), whatever the time between them. A
        pair last computed at distance d, having approached by at most B since, is at least d - B
        apart. A pair is computed again only where that bound could make it matter: below the
        nearest distance of all pairs, or below the influence distance and the nearest distance of
        its own link pair (the one geometry pair per link pair that gets a row, see
        :meth:`inequalities`); the others keep their (larger, stale) distance. So the nearest pair,
        and the nearest geometry pair of every link pair within the influence distance, are always
        exact (a Panda finger's 4 geometry pairs with a link cost one computation, not four). One
        pair every ``REFRESH_EVERY`` calls is computed afresh anyway (round robin: a check on the
        bound that never costs a burst). Without ``positions`` every pair is computed.
        """
        pin.updateGeometryPlacements(self.model, data, self.gm, self.gd)
        if not self._results:
            return self.distances
        results, dist = self._results, self.distances
        if positions is None or self._prev_positions is None:
            pin.computeDistances(self.gm, self.gd)
            self._sync_results(range(len(results)))
            dist[:] = self._min_distance
            self._moved[:] = 0.0
            self.pairs_computed = len(results)
            k = int(dist.argmin())
            if len(self._poses):
                kernels.relative_poses(self._poses, self._pair_geoms, self._rel_poses)
            self._prev_positions = None if positions is None else positions.copy()
        else:
            self._calls = calls = self._calls + 1
            refresh = (calls // REFRESH_EVERY) % len(results) if calls % REFRESH_EVERY == 0 else -1
            lp, level, idx_buf, moved, d_inf = (self._link_pair_id, self._link_level, self._idx_buf, self._moved,
                                                self.d_influence)
            # (and _prev_positions becomes positions, in place)
            n, k = kernels.coherence_select(self.lever, positions, self._prev_positions, moved, dist, d_inf, refresh,
                                            lp, level, idx_buf, self._poses, self._pair_geoms, self._centers,
                                            self._radii, self._rel_poses)
            # pair by pair (cheaper than re-masking the GeometryData), until
            # no stale pair can be nearer than an exact one it competes with
            gm, gd, compute, mind = self.gm, self.gd, pin.computeDistance, self._min_distance
            computed = 0
            while n:
                idx = idx_buf[:n].tolist()
                for i in idx:
                    compute(gm, gd, i)
                if not self._block_is_view:
                    self._sync_results(idx)
                computed += n
                n, k = kernels.stale_pairs(dist, moved, lp, d_inf, level, idx_buf, n, mind)
            self.pairs_computed = computed
        self.nearest_index, self.nearest_distance = k, float(dist[k])
        return dist

    def closest_points(self, near: np.ndarray) -> tuple[np.ndarray, ...]:
        """Closest points and unit normals (from a to b) of pairs ``near``, from the last distances."""
        n = len(near)
        Pa, Pb, N = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
        kernels.closest_from_results(self._block, near, Pa, Pb, N)
        return Pa, Pb, N

    def _sync_results(self, pairs: Iterable[int]) -> None:
        """Where the block is not coal's own memory, copy the results of ``pairs`` into it."""
        if self._block_is_view:
            return
        block = self._block
        for i in pairs:
            r = self._results[i]
            block[i] = [r.min_distance, *r.normal, *r.getNearestPoint1(), *r.getNearestPoint2()]

    def distance_terms(self, pairs: np.ndarray, data: pin.Data, s: TickState) -> tuple[np.ndarray, np.ndarray]:
        """(Jd, c) of ``pairs`` at the tick's state: d' = Jd dq, d'' = Jd qdd + c (see kernels);
        ``data`` as :meth:`inequalities` needs it."""
        Pa, Pb, N = self.closest_points(pairs)
        return kernels.distance_terms(data.J, data.dJ, s.dq, self._support_a[pairs], self._support_b[pairs],
                                      Pa, Pb, N)

    def outside_reason(self, s: TickState) -> str | None:
        if self.nearest_distance < 0.0:
            return f"{self.pairs[self.nearest_index].name} in contact ({self.nearest_distance * 1e3:.1f} mm)"
        return None

    def rows(self, s: TickState, data: pin.Data) -> Rows:
        return self.inequalities(s, data)

    def inequalities(self, s: TickState, data: pin.Data) -> CollisionRows:
        """Rows for the pairs closer than d_influence (at most ``max_pairs``, nearest first).

        ``data`` must hold ``pin.computeAllTerms`` at (s.q, s.dq), as the layer's tick computes it:
        the joint Jacobians ``data.J`` and their time variation ``data.dJ`` (computeAllTerms writes
        dJ too, bit for bit what computeJointJacobiansTimeVariation gives; a second pass over the
        model here would be a second pass over the model).
        """
        if self.nearest_distance >= self.d_influence:  # exact (update_distances): no pair is near
            return self._empty
        dist = self.distances
        if data is not self._views_of:  # numpy views of data.J, data.dJ (written in place by Pinocchio)
            self._views_of, self._J, self._dJ = data, data.J, data.dJ
        J, dJ = self._J, self._dJ
        # A pair whose distance no joint can change at this configuration (|Jd| ~ 0, e.g. two links
        # on either side of a joint whose axis passes through both closest points) gives a row
        # 0 tau <= h that no torque can help: drop it; it comes back as soon as Jd grows. Rows that
        # the previous torque meets with room to spare cannot bind this tick either (the rate box
        # changes G tau by less than the room): leave them out of the QP (kernels.binding_rows).
        #
        # The full rows come with them: the clearance there is a margin, not the limit (the hulls
        # must not touch). A pair parked at its clearance while the arm slides along it sees its
        # closest features switch (a hull is a polytope: the normal jumps), so its approach speed
        # can jump from 0 to some cm/s with no distance left, which no torque undoes in one tick.
        # Braking that eats a few um of the margin is no reason to stop the robot; eating half of
        # it (FULL_CLEARANCE_FRACTION) is.
        #
        # The rows are written to the barrier's buffers: valid for this tick (the next call writes them;
        # the CollisionRows returned, views of them, is the same object for the same row count).
        # The pairs: nearest first, one per link pair (its nearest geometry pair).
        # pairs, closest points and rows in one compiled call
        kept = kernels.near_rows_from_results(
            self._block, dist, self.d_influence, self._link_pair_id, self._idx_buf, J, dJ, s.dq,
            self._support_a, self._support_b, self.d_min, self._tau_max, self._rate_max, s.jump, s.qdd_prev,
            s.Minv, s.qdd_free, self.braking_fraction, s.dt, s.tau_prev, self.min_row_deceleration,
            self.max_pairs, FULL_CLEARANCE_FRACTION, *self._row_bufs)
        rows = self._rows_of.get(kept)
        if rows is None:  # the views of the buffers' first ``kept`` rows, built once per count
            G, pairs, h, scale, h_full, t_full, room = (b[:kept] for b in self._row_bufs)
            rows = self._rows_of[kept] = CollisionRows(G, h, pairs, scale, h_full, t_full, room)
        return rows
