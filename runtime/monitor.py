"""Independent check of the safety guarantee in the MuJoCo twin (used by `tether fuzz` and deploys).

The monitor does not trust the safety layer: it looks at what reached the twin and at the twin's
own state after every physics step, and counts:

- ``position``: a joint more than ``position_tolerance`` (1e-3 rad) outside [q_min, q_max];
- ``velocity``: |dq| above v_max by more than ``velocity_tolerance`` (2 %);
- ``torque``: a forwarded torque above tau_max (exactly: no tolerance);
- ``torque_rate``: a step between forwarded torques above rate_max * dt (while powered);
- ``self_collision``: a checked pair closer than zero on the convex hulls, or a MuJoCo contact
  between two robot bodies;
- ``non_finite``: a forwarded torque that is NaN/Inf;
- ``plane``: a point the layer keeps on a safety plane's safe side more than ``position_tolerance``
  (1 mm) past the plane; ``tcp_speed``: the end effector faster than ``tcp_speed_max`` by more than
  ``velocity_tolerance`` (where the layer's config has them). Both from MuJoCo's own state: the
  points' bodies' placements and ``mj_jac`` at the point.

Limits are the ones the safety layer enforces (robot limits with the layer's derating/margins).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from tether.robots import Robot
from tether.robots.twin import Twin
from tether.runtime.mujoco_backend import SubstepStates

VIOLATION_KINDS = ("position", "velocity", "torque", "torque_rate", "self_collision", "non_finite", "plane",
                   "tcp_speed")


@njit(cache=True)
def _state_rows(qpos: np.ndarray, qvel: np.ndarray, n: int, qpos_adr: np.ndarray, dof_adr: np.ndarray,
                q_min: np.ndarray, q_max: np.ndarray, v_max: np.ndarray, pos_tol: float,
                vel_tol: float) -> tuple[float, int, int, int, float, int, int, int]:
    """Over the first ``n`` kept states: the smallest position margin, the rows more than
    ``pos_tol`` outside and the first such (row, joint); the same for the velocity fraction
    1 - |dq| / v_max against ``-vel_tol`` (one compiled pass instead of a dozen numpy calls)."""
    nj = len(qpos_adr)
    min_p, bad_p, row_p, j_p = np.inf, 0, -1, -1
    min_v, bad_v, row_v, j_v = np.inf, 0, -1, -1
    for r in range(n):
        rp, jp, rv, jv = np.inf, 0, np.inf, 0
        for j in range(nj):
            x = qpos[r, qpos_adr[j]]
            a = min(x - q_min[j], q_max[j] - x)
            if a < rp:
                rp, jp = a, j
            f = 1.0 - abs(qvel[r, dof_adr[j]]) / v_max[j]
            if f < rv:
                rv, jv = f, j
        min_p, min_v = min(min_p, rp), min(min_v, rv)
        if rp < -pos_tol:
            bad_p += 1
            if row_p < 0:
                row_p, j_p = r, jp
        if rv < -vel_tol:
            bad_v += 1
            if row_v < 0:
                row_v, j_v = r, jv
    return min_p, bad_p, row_p, j_p, min_v, bad_v, row_v, j_v


@njit(cache=True)
def _command_rows(tau: np.ndarray, tau_max: np.ndarray, tau_prev: np.ndarray, rate_check: bool,
                  rate_step: np.ndarray) -> tuple[bool, int, float, int, float]:
    """A forwarded torque: finite, the first joint over tau_max (-1: none), the smallest torque
    fraction 1 - |tau| / tau_max, the first joint whose step from ``tau_prev`` exceeds the rate
    bound (where ``rate_check``; -1: none) and that step."""
    for i in range(len(tau)):
        if not np.isfinite(tau[i]):
            return False, -1, np.inf, -1, 0.0
    over, frac, bad, step = -1, np.inf, -1, 0.0
    for i in range(len(tau)):
        a = abs(tau[i])
        if a > tau_max[i] and over < 0:
            over = i
        frac = min(frac, 1.0 - a / tau_max[i])
        if rate_check and bad < 0:
            d = abs(tau[i] - tau_prev[i])
            # 1e-9 relative: tau was clipped into [tau_prev - r dt, tau_prev + r dt] in floating point
            if d > rate_step[i] * (1 + 1e-9) + 1e-12:
                bad, step = i, d
    return True, over, frac, bad, step


@dataclass
class Margins:
    """Smallest margins seen (positive = inside the limit)."""

    position_rad: float = np.inf  # min over joints/steps of distance to [q_min, q_max]
    velocity_fraction: float = np.inf  # min of 1 - |dq| / v_max
    torque_fraction: float = np.inf  # min of 1 - |tau| / tau_max
    collision_distance_m: float = np.inf  # min hull distance of a checked pair
    plane_distance_m: float = np.inf  # min distance of a point to its safety plane (configured planes)
    tcp_speed_fraction: float = np.inf  # min of 1 - |v_tcp| / tcp_speed_max (configured limit)

    def as_dict(self) -> dict[str, float]:
        return {"position_rad": self.position_rad, "velocity_fraction": self.velocity_fraction,
                "torque_fraction": self.torque_fraction, "collision_distance_m": self.collision_distance_m,
                "plane_distance_m": self.plane_distance_m, "tcp_speed_fraction": self.tcp_speed_fraction}


@dataclass(frozen=True)
class CartesianLimits:
    """What the monitor checks in Cartesian space: ``points`` (Pinocchio frame names) with the
    plane each is held to (``normals`` (k, 3) unit, ``offsets`` n . p0, per point-plane row), and the
    ``tcp_frame``'s speed limit (m/s; None: none)."""

    point_frames: tuple[str, ...] = ()
    normals: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    offsets: np.ndarray = field(default_factory=lambda: np.zeros(0))
    names: tuple[str, ...] = ()
    tcp_frame: str | None = None
    tcp_speed_max: float | None = None

    @classmethod
    def of_layer(cls, layer: object) -> CartesianLimits:
        """The planes and TCP speed limit of a safety layer's config (as the monitor's reference:
        the configured geometry, not the layer's computations)."""
        from tether.safety.cartesian import plane_points

        cfg, robot = layer.config, layer.robot  # type: ignore[attr-defined]
        rows = plane_points(robot, cfg.planes)
        frames = [frame for _plane, frame, _n, _c in rows]
        normals = [n for _plane, _frame, n, _c in rows]
        offsets = [c for _plane, _frame, _n, c in rows]
        names = [f"{plane.name}:{frame}" for plane, frame, _n, _c in rows]
        tcp = (cfg.tcp_frame or robot.ee_frame) if cfg.tcp_speed_max is not None else None
        return cls(tuple(frames), np.array(normals).reshape(-1, 3), np.array(offsets), tuple(names), tcp,
                   cfg.tcp_speed_max)


class _TwinPoints:
    """Frames of the robot as points of MuJoCo bodies: the body of the link the frame belongs to
    (every URDF link is a twin body of the same name) and the frame's offset in it."""

    def __init__(self, robot: Robot, twin: Twin, frames: tuple[str, ...]) -> None:
        import mujoco
        import pinocchio as pin

        m = robot.model
        self.body, self.offset = [], []
        for name in frames:
            fid = robot.frame_id(name)
            f = link = m.frames[fid]
            while link.type != pin.FrameType.BODY and link.parentFrame != fid:
                fid = link.parentFrame
                link = m.frames[fid]
            # the link body's placement in the frame's parent joint, and the frame's, relative to it
            rel = link.placement.actInv(f.placement)
            self.body.append(mujoco.mj_name2id(twin.model, mujoco.mjtObj.mjOBJ_BODY, link.name))
            self.offset.append(np.array(rel.translation))
        if min(self.body, default=0) < 0:
            raise ValueError(f"a frame of {frames} has no body in the twin")
        self._jacp = np.zeros((3, twin.model.nv))

    def positions(self, d: Any) -> np.ndarray:
        """The points in the world, from MjData ``d``'s body placements."""
        return np.array([d.xpos[b] + d.xmat[b].reshape(3, 3) @ o for b, o in zip(self.body, self.offset, strict=True)])

    def speed(self, twin: Twin, d: Any, k: int, p: np.ndarray) -> float:
        import mujoco

        mujoco.mj_jac(twin.model, d, self._jacp, None, p, self.body[k])
        return float(np.linalg.norm(self._jacp @ d.qvel))


@dataclass
class ViolationMonitor:
    """Counts guarantee violations; call :meth:`check_command` per tick and :meth:`check_states` with
    the twin's states after every physics step (or :meth:`check_state` after each step)."""

    robot: Robot
    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    tau_max: np.ndarray
    rate_step: np.ndarray  # rate_max * dt (Nm per tick)
    position_tolerance: float = 1e-3
    velocity_tolerance: float = 0.02
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(VIOLATION_KINDS, 0))
    margins: Margins = field(default_factory=Margins)
    first: dict[str, str] = field(default_factory=dict)  # first occurrence of each kind, for messages
    cartesian: CartesianLimits = field(default_factory=CartesianLimits)
    _tau_prev: np.ndarray | None = None
    _points: dict[int, tuple[_TwinPoints | None, _TwinPoints | None]] = field(default_factory=dict)
    _one: dict[int, SubstepStates] = field(default_factory=dict)  # check_state's one-row buffer per twin
    _scratch: dict[int, Any] = field(default_factory=dict)  # an MjData per twin model for Cartesian checks
    _adr: dict[int, tuple[Any, Any]] = field(default_factory=dict)  # a twin's qpos / dof addresses as int64

    @classmethod
    def for_layer(cls, layer: object) -> ViolationMonitor:
        """Limits as the safety layer enforces them."""
        return cls(layer.robot, layer.q_min, layer.q_max, layer.v_max, layer.tau_max,  # type: ignore[attr-defined]
                   layer.rate_max * layer.dt, layer.config.position_tolerance,  # type: ignore[attr-defined]
                   layer.config.velocity_tolerance, cartesian=CartesianLimits.of_layer(layer))  # type: ignore[attr-defined]

    def _hit(self, kind: str, where: str) -> None:
        self.counts[kind] += 1
        self.first.setdefault(kind, where)

    def reset_rate_reference(self, tau: np.ndarray | None = None) -> None:
        """Forget the previous torque (a new episode, or the motor was off)."""
        self._tau_prev = None if tau is None else np.array(tau, dtype=float)

    def check_command(self, tau: np.ndarray, tick: int, powered: bool = True) -> None:
        """A forwarded torque: finite, within tau_max exactly, within the rate bound of the last one."""
        tau = np.ascontiguousarray(tau, dtype=float)
        prev = self._tau_prev
        check_rate = powered and prev is not None
        finite, over, frac, bad, step = _command_rows(tau, self.tau_max, prev if check_rate else tau, check_rate,
                                                      self.rate_step)
        if not finite:
            self._hit("non_finite", f"tick {tick}")
            return
        if over >= 0:
            i = over
            self._hit("torque", f"tick {tick}: {self.robot.joint_names[i]} {tau[i]:.3f} Nm > {self.tau_max[i]:.3f}")
        self.margins.torque_fraction = min(self.margins.torque_fraction, frac)
        if bad >= 0:
            i = bad
            self._hit("torque_rate", f"tick {tick}: {self.robot.joint_names[i]} step {step:.4f} Nm "
                      f"> {self.rate_step[i]:.4f}")
        self._tau_prev = tau.copy() if powered else None

    def check_state(self, twin: Twin, tick: int) -> None:
        """The twin now, after a physics step: :meth:`check_states` of this one state."""
        one = self._one.get(id(twin))
        if one is None:
            one = self._one[id(twin)] = SubstepStates(twin, capacity=1)
        one.clear()
        one.keep()
        self.check_states(one, tick)

    def check_states(self, states: SubstepStates, tick: int) -> None:
        """The twin after each of its physics steps (``states``' rows): positions, velocities and
        robot-robot contacts of every row at once, each row counted as a step; then the Cartesian
        limits row by row."""
        n = states.n
        if not n:
            return
        twin = states.twin
        qa, va = self._adr.get(id(twin), (None, None))
        if qa is None:
            qa, va = self._adr[id(twin)] = (np.asarray(twin.qpos_adr, dtype=np.int64),
                                            np.asarray(twin.dof_adr, dtype=np.int64))
        min_p, bad_p, rp, jp, min_v, bad_v, rv, jv = _state_rows(
            states.qpos, states.qvel, n, qa, va, self.q_min, self.q_max, self.v_max, self.position_tolerance,
            self.velocity_tolerance)
        self.margins.position_rad = min(self.margins.position_rad, min_p)
        if bad_p:
            self.counts["position"] += bad_p
            x = states.qpos[rp, qa[jp]]
            self.first.setdefault("position", f"tick {tick}: {self.robot.joint_names[jp]} at {x:.4f} outside "
                                  f"[{self.q_min[jp]:.4f}, {self.q_max[jp]:.4f}]")
        self.margins.velocity_fraction = min(self.margins.velocity_fraction, min_v)
        if bad_v:
            self.counts["velocity"] += bad_v
            v = states.qvel[rv, va[jv]]
            self.first.setdefault("velocity", f"tick {tick}: {self.robot.joint_names[jv]} at {v:.3f} rad/s "
                                  f"(v_max {self.v_max[jv]:.3f})")
        for _row, contacts in states.contacts:
            a, b, dist = contacts[0]
            self._hit("self_collision", f"tick {tick}: MuJoCo contact {a}~{b} ({dist * 1e3:.1f} mm)")
        if self.cartesian.point_frames or self.cartesian.tcp_frame is not None:
            import mujoco

            d = self._scratch.get(id(twin.model))
            if d is None:
                d = self._scratch[id(twin.model)] = mujoco.MjData(twin.model)
            for r in range(n):  # MuJoCo's own kinematics at each kept state
                d.qpos[:] = states.qpos[r]
                d.qvel[:] = states.qvel[r]
                mujoco.mj_kinematics(twin.model, d)
                mujoco.mj_comPos(twin.model, d)
                self._check_cartesian(twin, d, tick)

    def _check_cartesian(self, twin: Twin, d: Any, tick: int) -> None:
        """Safety planes and TCP speed from MjData ``d`` of the twin's model (its kinematics computed)."""
        c = self.cartesian
        points = self._points.get(id(twin.model))
        if points is None:
            points = self._points[id(twin.model)] = (
                _TwinPoints(self.robot, twin, c.point_frames) if c.point_frames else None,
                _TwinPoints(self.robot, twin, (c.tcp_frame,)) if c.tcp_frame is not None else None)
        planes, tcp = points
        if planes is not None:
            dist = np.einsum("ij,ij->i", planes.positions(d), c.normals) - c.offsets
            k = int(np.argmin(dist))
            self.margins.plane_distance_m = min(self.margins.plane_distance_m, float(dist[k]))
            if dist[k] < -self.position_tolerance:
                self._hit("plane", f"tick {tick}: {c.names[k]} {-dist[k] * 1e3:.1f} mm past the plane")
        if tcp is not None and c.tcp_speed_max is not None:
            speed = tcp.speed(twin, d, 0, tcp.positions(d)[0])
            self.margins.tcp_speed_fraction = min(self.margins.tcp_speed_fraction, 1.0 - speed / c.tcp_speed_max)
            if speed > c.tcp_speed_max * (1.0 + self.velocity_tolerance):
                self._hit("tcp_speed", f"tick {tick}: {c.tcp_frame} at {speed:.3f} m/s "
                          f"(tcp_speed_max {c.tcp_speed_max:.3f})")

    def check_hulls(self, q: np.ndarray, tick: int) -> None:
        """Hull distances of every checked pair (the robot's own collision model) at q."""
        col = self.robot.collision
        if not col.pairs:
            return
        d = col.compute(q)
        k = int(np.argmin(d))
        self.margins.collision_distance_m = min(self.margins.collision_distance_m, float(d[k]))
        if d[k] < 0.0:
            self._hit("self_collision", f"tick {tick}: {col.pairs[k].name} hulls overlap by {-d[k] * 1e3:.1f} mm")

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, int]:
        return dict(self.counts)
