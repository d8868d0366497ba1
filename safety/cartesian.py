"""Cartesian constraints from the robot model: safety planes and a TCP speed limit.

Both act on points of the arm, each a Pinocchio frame: its parent joint and its offset in that
joint's frame. At every tick the points' world positions come from the joint placements that the
layer's ``computeAllTerms`` wrote, and their motion from the same joint Jacobians ``data.J`` and
``data.dJ`` that the self-collision rows use (:func:`tether.safety.kernels.point_terms`).

- :class:`SafetyPlanes`: each point stays on the safe side of each plane (point + normal, in the
  base frame), ``margin`` m away: a second-order barrier on its distance to the plane, braking
  within the torque and rate limits (the self-collision rows' maths,
  :func:`tether.safety.kernels.approach_rows`, with the plane as the fixed other body).
- :class:`TcpSpeedLimit`: the end-effector's linear speed stays under ``tcp_speed_max`` (m/s): its
  velocity components along fixed directions are each bounded as a joint velocity is
  (:func:`tether.safety.kernels.velocity_bound`), with the planned jerk the rate limits give along
  each direction; together they keep the speed under the limit.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import pinocchio as pin
from scipy.spatial import HalfspaceIntersection

from tether.robots import Robot
from tether.robots.errors import ConfigError

from . import kernels
from .config import SafetyPlane
from .constraints import FULL_CLEARANCE_FRACTION, JointPlacements, RowConstraint, Rows, TickState


def default_plane_frames(robot: Robot) -> tuple[str, ...]:
    """The end-effector frame and the link origins from the third joint on (elbow and wrist):
    the points a plane keeps on its safe side unless the plane names its own."""
    m = robot.model
    links = []
    for j in range(3, m.njoints):
        for f in m.frames:
            if f.type == pin.FrameType.BODY and f.parentJoint == j:
                links.append(f.name)
                break
    return tuple(dict.fromkeys([robot.ee_frame, *links]))


def plane_points(robot: Robot, planes: Sequence[SafetyPlane]) -> list[tuple[SafetyPlane, str, np.ndarray, float]]:
    """(plane, frame, unit normal, n . point) of every point a plane holds (a row of SafetyPlanes),
    in plane order: the geometry of the configuration, for the layer, the monitor and the attacks."""
    out = []
    defaults = default_plane_frames(robot)
    for plane in planes:
        n = np.array(plane.unit_normal)
        for frame in plane.frames or defaults:
            out.append((plane, frame, n, float(n @ np.array(plane.point))))
    return out


class FramePoints:
    """Frames' origins as points of the arm: each frame's parent joint and its offset there (m).
    Their world positions are computed in the rows' kernels from the joint placements."""

    def __init__(self, robot: Robot, frames: Sequence[str], key: str) -> None:
        m = robot.model
        joints, offsets = [], []
        for name in frames:
            if not m.existFrame(name):
                raise ConfigError(key, f"no frame '{name}' in {robot.name}'s model")
            f = m.frames[robot.frame_id(name)]
            joints.append(f.parentJoint)
            offsets.append(np.asarray(f.placement.translation, dtype=float))
        self.frames = tuple(frames)
        self.joints = np.array(joints, dtype=np.int64)
        self.offsets = np.array(offsets, dtype=float).reshape(-1, 3)
        support = np.zeros((m.njoints, robot.nv), dtype=np.int8)  # DOFs that move each joint's body
        for jid in range(1, m.njoints):
            for sj in m.supports[jid]:
                if sj > 0:
                    jm = m.joints[sj]
                    support[jid, jm.idx_v : jm.idx_v + jm.nv] = 1
        self.support = support[self.joints].reshape(-1, robot.nv)


class CartesianRows:
    """The Cartesian constraints' shared part: their points (one :class:`FramePoints` for all of
    them), their arrays packed for :func:`tether.safety.kernels.cartesian_rows`, which computes every
    point's kinematics and every row once per tick (:meth:`run`), and the buffers it writes."""

    def __init__(self, robot: Robot, placements: JointPlacements, plane_frames: Sequence[str],
                 tcp_frame: str | None, tau_max: np.ndarray, rate_max: np.ndarray, braking_fraction: float) -> None:
        frames = list(dict.fromkeys([*plane_frames, *([tcp_frame] if tcp_frame else [])]))
        key = "safety.planes.frames" if tcp_frame is None or tcp_frame in plane_frames else "safety.tcp_frame"
        self.points = FramePoints(robot, frames, key)
        self.placements = placements
        self.tcp_point = frames.index(tcp_frame) if tcp_frame else 0
        self.braking_fraction = float(braking_fraction)
        self.tau_max = np.asarray(tau_max, dtype=float)
        self.rate_max = np.asarray(rate_max, dtype=float)
        self.nv = robot.nv
        self.planes: SafetyPlanes | None = None
        self.tcp: TcpSpeedLimit | None = None
        self._tick = -1
        self.kept = (0, 0)  # plane rows, TCP rows that can bind at the last run
        self.nearest = 0  # the plane row nearest its plane at the last run

    def pack(self) -> None:
        """The kernel's arrays, once both constraints are attached (see kernels.cartesian_rows)."""
        pts, planes, tcp = self.points, self.planes, self.tcp
        mp = len(planes.row_point) if planes is not None else 0
        mt = len(tcp.directions) if tcp is not None else 0
        empty = np.zeros(0)
        self._ints = np.concatenate([[len(pts.joints), mp, mt, self.tcp_point], pts.joints,
                                     planes.row_point if planes is not None else np.zeros(0, dtype=np.int64),
                                     pts.support.ravel()]).astype(np.int64)
        self._floats = np.concatenate([
            pts.offsets.ravel(),
            *((planes.normals.ravel(), planes.offsets, planes.margins, planes.d_full) if planes is not None
              else (empty,)),
            tcp.directions.ravel() if tcp is not None else empty, self.tau_max, self.rate_max,
            [planes.min_row_deceleration if planes is not None else 0.0,
             tcp.component_fraction * tcp.speed_plan if tcp is not None else 0.0,
             tcp.component_fraction * tcp.tcp_speed_max if tcp is not None else 0.0]])
        m = max(mp + mt, 1)
        self.G = np.zeros((m, self.nv))
        self.vec = np.zeros((6, m))  # h, scale, h_full, t_full, room of the kept rows; distances / speed
        self.vec[5] = np.inf
        self.idx = np.zeros(m, dtype=np.int64)
        self._rows_of: dict[tuple[int, int], Rows] = {}
        self.mp = mp

    def run(self, s: TickState) -> None:
        """Compute this tick's rows (once per tick, whichever constraint asks first)."""
        if s.tick == self._tick:
            return
        pl = self.placements
        kp, kt, self.nearest = kernels.cartesian_rows(pl.sync(), pl.J, pl.dJ, pl.work, self._ints, self._floats, s.dt,
                                                      self.braking_fraction, self.G, self.vec, self.idx)
        self.kept = (kp, kt)
        self._tick = s.tick

    def rows(self, start: int, count: int) -> Rows:
        """Views of ``count`` kept rows from ``start`` (built once per pair)."""
        rows = self._rows_of.get((start, count))
        if rows is None:
            e = start + count
            h, scale, h_full, t_full, room = (self.vec[i, start:e] for i in range(5))
            rows = self._rows_of[(start, count)] = Rows(self.G[start:e], h, self.idx[start:e], scale, h_full, t_full,
                                                        room)
        return rows


class SafetyPlanes(RowConstraint):
    """Keeps each plane's points ``margin`` m on the positive side of the plane n . (p - point) = 0
    (n: the unit normal, toward the safe side). Rows are named ``plane:<plane>:<frame>``; their
    maths: :func:`tether.safety.kernels.plane_rows`."""

    kind = "plane"

    def __init__(self, robot: Robot, planes: Sequence[SafetyPlane], position_tolerance: float) -> None:
        self.planes = tuple(planes)
        rows = plane_points(robot, self.planes)
        self.frames = tuple(dict.fromkeys(frame for _plane, frame, _n, _c in rows))
        self.row_point = np.array([self.frames.index(frame) for _plane, frame, _n, _c in rows], dtype=np.int64)
        self.normals = np.array([n for _plane, _frame, n, _c in rows], dtype=float).reshape(-1, 3)
        self.offsets = np.array([c for _plane, _frame, _n, c in rows], dtype=float)
        self.margins = np.array([plane.margin for plane, _frame, _n, _c in rows], dtype=float)
        self.d_full = FULL_CLEARANCE_FRACTION * self.margins
        self.names = tuple(f"plane:{plane.name}:{frame}" for plane, frame, _n, _c in rows)
        self.row_name_ids = np.arange(len(rows), dtype=np.int64)
        self.position_tolerance = float(position_tolerance)
        self.min_row_deceleration = 0.1  # m/s^2: below it a row's distance is insensitive to torque
        self.shared: CartesianRows | None = None

    @property
    def distances(self) -> np.ndarray:
        """m, each row's point to its plane at the last :meth:`rows`."""
        return self.shared.vec[5, : len(self.row_point)]  # type: ignore[union-attr]

    def rows(self, s: TickState, data: pin.Data) -> Rows:
        shared = self.shared
        shared.run(s)  # type: ignore[union-attr]
        return shared.rows(0, shared.kept[0])  # type: ignore[union-attr]

    def outside_reason(self, s: TickState) -> str | None:
        r = self.shared.nearest  # type: ignore[union-attr]
        d = self.distances[r]
        if d < -self.position_tolerance:
            return f"{self.names[r]} {-d * 1e3:.1f} mm past the plane"
        return None


def speed_directions() -> tuple[np.ndarray, float]:
    """26 unit directions (the cube's faces, edges and corners) and the fraction of a speed limit
    L that bounds each velocity component along them, ``L cos(theta)``: every velocity whose
    components keep to it has |v| <= L (theta: the largest angle between a velocity and its nearest
    direction, from the polytope's farthest vertex), and every |v| <= L cos(theta) keeps to it."""
    d = np.array([v for v in itertools.product((-1.0, 0.0, 1.0), repeat=3) if any(v)])
    d /= np.linalg.norm(d, axis=1)[:, None]
    vertices = HalfspaceIntersection(np.hstack([d, -np.ones((len(d), 1))]), np.zeros(3)).intersections
    return d, 1.0 / float(np.linalg.norm(vertices, axis=1).max())


class TcpSpeedLimit(RowConstraint):
    """|v| <= tcp_speed_max (m/s) for the linear velocity of ``frame`` (the end effector): its
    components along 26 fixed directions (:func:`speed_directions`) each kept to
    ``tcp_speed_max cos(theta)``, planned against ``speed_plan`` (<= the limit: the reserve for the
    one-tick prediction error, as the joint velocity barrier's) likewise. Faster than
    ``tcp_speed_max (1 + tolerance)`` is outside the safe set. Its rows are named
    ``tcp_speed:<frame>``; their maths: :func:`tether.safety.kernels.tcp_speed_rows`."""

    kind = "tcp_speed"

    def __init__(self, frame: str, tcp_speed_max: float, speed_plan: float, tolerance: float) -> None:
        self.frame = frame
        self.tcp_speed_max = float(tcp_speed_max)
        self.speed_plan = float(speed_plan)
        self.directions, self.component_fraction = speed_directions()
        self.tolerance = float(tolerance)
        self.names = (f"tcp_speed:{frame}",)
        self.row_name_ids = np.zeros(len(self.directions), dtype=np.int64)  # every direction's row has the one name
        self.shared: CartesianRows | None = None

    @property
    def speed(self) -> float:
        """m/s at the last :meth:`rows`."""
        return float(self.shared.vec[5, self.shared.mp])  # type: ignore[union-attr]

    def rows(self, s: TickState, data: pin.Data) -> Rows:
        shared = self.shared
        shared.run(s)  # type: ignore[union-attr]
        kp, kt = shared.kept  # type: ignore[union-attr]
        return shared.rows(kp, kt)  # type: ignore[union-attr]

    def outside_reason(self, s: TickState) -> str | None:
        if self.speed > self.tcp_speed_max * (1.0 + self.tolerance):
            return f"{self.frame} at {self.speed:.3f} m/s beyond tcp_speed_max {self.tcp_speed_max:.3f}"
        return None


def cartesian_constraints(robot: Robot, data: pin.Data, work: np.ndarray, planes: Sequence[SafetyPlane],
                          tcp_speed_max: float | None, tcp_frame: str | None, speed_margin: float,
                          tau_max: np.ndarray, rate_max: np.ndarray, braking_fraction: float,
                          position_tolerance: float, velocity_tolerance: float) -> list[RowConstraint]:
    """The configured Cartesian constraints (none by default), reading the placements of ``data``
    (the layer's Pinocchio Data) and the tick's terms from ``work`` (the layer's work buffer); they
    share one :class:`CartesianRows`."""
    out: list[RowConstraint] = []
    if not planes and tcp_speed_max is None:
        return out
    plane_c = SafetyPlanes(robot, planes, position_tolerance) if planes else None
    tcp_c = None
    if tcp_speed_max is not None:
        tcp_c = TcpSpeedLimit(tcp_frame or robot.ee_frame, tcp_speed_max, tcp_speed_max * (1.0 - speed_margin),
                              velocity_tolerance)
    shared = CartesianRows(robot, JointPlacements(robot, data, work), plane_c.frames if plane_c else (),
                           tcp_c.frame if tcp_c else None, tau_max, rate_max, braking_fraction)
    shared.planes, shared.tcp = plane_c, tcp_c
    shared.pack()
    for c in (plane_c, tcp_c):
        if c is not None:
            c.shared = shared
            out.append(c)
    return out
