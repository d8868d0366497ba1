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


class _RowBuffers:
    """The rows a Cartesian kernel writes (G, and h, scale, h_full, t_full, room, distance as the rows
    of one matrix), with the :class:`Rows` views of their first ``kept`` rows built once per count."""

    def __init__(self, m: int, nv: int) -> None:
        self.G = np.zeros((m, nv))
        self.vec = np.zeros((6, m))
        self.idx = np.zeros(m, dtype=np.int64)
        self._rows_of: dict[int, Rows] = {}

    def rows(self, kept: int) -> Rows:
        rows = self._rows_of.get(kept)
        if rows is None:
            h, scale, h_full, t_full, room = (self.vec[i, :kept] for i in range(5))
            rows = self._rows_of[kept] = Rows(self.G[:kept], h, self.idx[:kept], scale, h_full, t_full, room)
        return rows


class SafetyPlanes(RowConstraint):
    """Keeps each plane's points ``margin`` m on the positive side of the plane n . (p - point) = 0
    (n: the unit normal, toward the safe side). Rows are named ``plane:<plane>:<frame>``."""

    kind = "plane"

    def __init__(self, robot: Robot, placements: JointPlacements, planes: Sequence[SafetyPlane],
                 tau_max: np.ndarray, rate_max: np.ndarray, braking_fraction: float,
                 position_tolerance: float) -> None:
        self.planes = tuple(planes)
        self.placements = placements
        frames: list[str] = []
        rows: list[tuple[int, int]] = []  # (plane, point) of each row
        defaults = default_plane_frames(robot)
        for i, plane in enumerate(self.planes):
            for name in plane.frames or defaults:
                if name not in frames:
                    frames.append(name)
                rows.append((i, frames.index(name)))
        self.points = pts = FramePoints(robot, frames, "safety.planes.frames")
        row_plane = np.array([r[0] for r in rows], dtype=np.int64)
        row_point = np.array([r[1] for r in rows], dtype=np.int64)
        normals = np.array([p.unit_normal for p in self.planes], dtype=float).reshape(-1, 3)[row_plane]
        offsets = np.array([float(np.dot(p.unit_normal, p.point)) for p in self.planes])[row_plane]
        margins = np.array([p.margin for p in self.planes], dtype=float)[row_plane]
        self.names = tuple(f"plane:{self.planes[i].name}:{frames[k]}" for i, k in rows)
        self.row_name_ids = np.arange(len(rows), dtype=np.int64)
        self.braking_fraction = float(braking_fraction)
        self.position_tolerance = float(position_tolerance)
        self.min_row_deceleration = 0.1  # m/s^2: below it a row's distance is insensitive to torque
        # the kernel's arrays, packed (see kernels.plane_rows)
        self._k, self._m = len(frames), len(rows)
        self._ints = np.concatenate([pts.joints, row_point, pts.support.ravel().astype(np.int64)])
        self._floats = np.concatenate([pts.offsets.ravel(), normals.ravel(), offsets, margins,
                                       FULL_CLEARANCE_FRACTION * margins, np.asarray(tau_max, dtype=float),
                                       np.asarray(rate_max, dtype=float)])
        self._out = _RowBuffers(len(rows), robot.nv)
        self.distances = self._out.vec[5]  # m, each row's point to its plane at the last rows()
        self.distances[:] = np.inf
        self._nearest = 0  # the row nearest its plane at the last rows()

    def rows(self, s: TickState, data: pin.Data) -> Rows:
        out, pl = self._out, self.placements
        kept, self._nearest = kernels.plane_rows(pl.sync(), pl.J, pl.dJ, pl.work, self._ints, self._floats, self._k,
                                                 self._m, s.dt, self.braking_fraction, self.min_row_deceleration,
                                                 out.G, out.vec, out.idx)
        return out.rows(kept)

    def outside_reason(self, s: TickState) -> str | None:
        r = self._nearest
        if self.distances[r] < -self.position_tolerance:
            return f"{self.names[r]} {-self.distances[r] * 1e3:.1f} mm past the plane"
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
    ``tcp_speed:<frame>``."""

    kind = "tcp_speed"

    def __init__(self, robot: Robot, placements: JointPlacements, frame: str, tcp_speed_max: float,
                 speed_plan: float, tau_max: np.ndarray, rate_max: np.ndarray, braking_fraction: float,
                 tolerance: float) -> None:
        self.placements = placements
        self.points = pts = FramePoints(robot, [frame], "safety.tcp_frame")
        self.frame = frame
        self.tcp_speed_max = float(tcp_speed_max)
        self.speed_plan = float(speed_plan)
        self.directions, self.component_fraction = speed_directions()
        self.tolerance = float(tolerance)
        self.braking_fraction = float(braking_fraction)
        m = len(self.directions)
        self.names = (f"tcp_speed:{frame}",)
        self.row_name_ids = np.zeros(m, dtype=np.int64)  # every direction's row has the one name
        # the kernel's arrays, packed (see kernels.tcp_speed_rows)
        self._ints = np.concatenate([pts.joints, pts.support.ravel().astype(np.int64)])
        self._floats = np.concatenate([pts.offsets.ravel(), self.directions.ravel(), np.asarray(tau_max, dtype=float),
                                       np.asarray(rate_max, dtype=float)])
        self._out = _RowBuffers(m, robot.nv)

    @property
    def speed(self) -> float:
        """m/s at the last :meth:`rows`."""
        return float(self._out.vec[5, 0])

    def rows(self, s: TickState, data: pin.Data) -> Rows:
        out, pl, f = self._out, self.placements, self.component_fraction
        kept = kernels.tcp_speed_rows(pl.sync(), pl.J, pl.dJ, pl.work, self._ints, self._floats, len(self.directions),
                                      s.dt, self.braking_fraction, f * self.speed_plan, f * self.tcp_speed_max, out.G,
                                      out.vec, out.idx)
        return out.rows(kept)

    def outside_reason(self, s: TickState) -> str | None:
        if self.speed > self.tcp_speed_max * (1.0 + self.tolerance):
            return f"{self.frame} at {self.speed:.3f} m/s beyond tcp_speed_max {self.tcp_speed_max:.3f}"
        return None


def cartesian_constraints(robot: Robot, data: pin.Data, work: np.ndarray, planes: Sequence[SafetyPlane],
                          tcp_speed_max: float | None,
                          tcp_frame: str | None, speed_margin: float, tau_max: np.ndarray, rate_max: np.ndarray,
                          braking_fraction: float, position_tolerance: float,
                          velocity_tolerance: float) -> list[RowConstraint]:
    """The configured Cartesian constraints (none by default), reading the placements of ``data``
    (the layer's Pinocchio Data) and the tick's terms from ``work`` (the layer's work buffer)."""
    out: list[RowConstraint] = []
    if not planes and tcp_speed_max is None:
        return out
    placements = JointPlacements(robot, data, work)
    if planes:
        out.append(SafetyPlanes(robot, placements, planes, tau_max, rate_max, braking_fraction, position_tolerance))
    if tcp_speed_max is not None:
        frame = tcp_frame or robot.ee_frame
        out.append(TcpSpeedLimit(robot, placements, frame, tcp_speed_max, tcp_speed_max * (1.0 - speed_margin),
                                 tau_max, rate_max, braking_fraction, velocity_tolerance))
    return out
