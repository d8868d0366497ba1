"""Robot: one description giving the Pinocchio model (limits, dynamics, collision) and the MuJoCo twin.

Spaces, kept apart everywhere in tether:
- ``q`` is a Pinocchio configuration of the controlled model, length ``nq``. A continuous joint
  takes two entries (cos, sin), so ``nq`` can exceed ``nv``.
- ``dq``, ``ddq``, ``tau`` and every limit array are per degree of freedom, length ``nv``, in
  ``joint_names`` order. Position limits compare with ``joint_positions(q)`` (angles, length
  ``nv``), not with ``q``; a continuous joint's position limits are -inf/+inf.
"""

from __future__ import annotations

import hashlib
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin

from .config import JointOverride, RobotConfig
from .errors import ConfigError, MissingLimitError, RobotDescriptionError, RobotWarning
from .urdf import MOVABLE_TYPES, UrdfDescription, read_srdf, read_urdf, write_limits

if TYPE_CHECKING:
    from .collision import SelfCollisionModel
    from .twin import Twin


#: m: radius of a payload's solid sphere (its inertia); a point mass would have none
PAYLOAD_RADIUS_M = 0.03


@dataclass(frozen=True)
class JointLimits:
    """Per-DOF limits in ``joint_names`` order: rad or m, rad/s or m/s, Nm or N."""

    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    tau_max: np.ndarray

    def as_dict(self) -> dict[str, list[float]]:
        return {k: [float(x) for x in getattr(self, k)] for k in ("q_min", "q_max", "v_max", "tau_max")}


@dataclass(frozen=True)
class JointInfo:
    """A controlled joint: its kind and where it sits in ``q`` (idx_q, nq) and in ``dq`` (idx_v)."""

    name: str
    kind: str  # "revolute" | "prismatic" | "continuous"
    idx_q: int
    nq: int
    idx_v: int
    pin_id: int
    mimic: tuple[str, float, float] | None = None

    @property
    def unit(self) -> str:
        return "m" if self.kind == "prismatic" else "rad"


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


class Robot:
    """A controlled robot model. Build it with :func:`tether.robots.load`.

    The dynamics methods use one Pinocchio ``Data`` owned by this object: not thread-safe; use
    :meth:`copy` for another thread.
    """

    def __init__(self, config: RobotConfig, urdf_path: Path, srdf_path: Path | None,
                 package_dirs: list[Path], ref_posture: str | None = None) -> None:
        self.config = config
        self.name = config.name
        self.urdf_path = Path(urdf_path)
        self.srdf_path = Path(srdf_path) if srdf_path else None
        self.package_dirs = [Path(p) for p in package_dirs]
        self._urdf: UrdfDescription = read_urdf(self.urdf_path, self.package_dirs)
        self.urdf_sha256 = hashlib.sha256(self.urdf_path.read_bytes()).hexdigest()
        self._srdf = read_srdf(self.srdf_path, self._urdf)
        self._check_config_names()
        self._choose_joints()
        self._write_limits()
        self.urdf_xml = self._urdf.to_string()
        self._build_pinocchio()
        self._build_references(ref_posture)
        self._build_dynamics_parameters()
        self.ee_frame = self._choose_ee_frame()
        self.ee_frame_id = self._frame_id(self.ee_frame)
        from .collision import SelfCollisionModel

        self.collision: SelfCollisionModel = SelfCollisionModel(self)
        #: the payload the Pinocchio model carries (kg, and its centre in the end-effector frame, m): see with_payload
        self.declared_payload_kg = 0.0
        self.declared_payload_com_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ construction
    def _check_config_names(self) -> None:
        cfg, joints = self.config, self._urdf.joints
        movable = [n for n, j in joints.items() if j.type in MOVABLE_TYPES]
        for key, names in (
            ("joints.controlled", cfg.controlled),
            ("joints.lock", cfg.lock),
            ("joints.include", cfg.include),
            ("limits.joint", cfg.joint_overrides),
            ("dynamics.armature", cfg.armature if isinstance(cfg.armature, dict) else {}),
            ("dynamics.damping", cfg.damping if isinstance(cfg.damping, dict) else {}),
            ("dynamics.friction", cfg.friction if isinstance(cfg.friction, dict) else {}),
        ):
            for n in names:
                if n not in joints or joints[n].type not in MOVABLE_TYPES:
                    raise ConfigError(
                        f"{key}.{n}", f"no movable joint '{n}' in {self.urdf_path.name} "
                        f"(movable joints: {', '.join(movable)})", cfg.source)
        links = set(self._urdf.links)
        for a, b in cfg.collision_disable:
            for ln in (a, b):
                if ln not in links:
                    raise ConfigError("collision.disable", f"no link '{ln}' in {self.urdf_path.name}", cfg.source)

    def _choose_joints(self) -> None:
        """Controlled joints = movable joints minus locked ones (config locks, mimic followers)."""
        cfg, joints = self.config, self._urdf.joints
        lock: dict[str, float | None] = dict(cfg.lock)
        if cfg.controlled:  # an explicit list: every other movable joint is held
            for n, j in joints.items():
                if j.type in MOVABLE_TYPES and n not in cfg.controlled:
                    lock.setdefault(n, None)
        if cfg.lock_mimic:
            for n, j in joints.items():
                if j.mimic is not None and j.type in MOVABLE_TYPES and n not in cfg.include and n not in lock:
                    lock[n] = None
        for n in (*cfg.include, *cfg.controlled):
            lock.pop(n, None)
        for n, j in joints.items():
            if j.type in ("floating", "planar") and n not in lock:
                raise RobotDescriptionError(
                    str(self.urdf_path), f"joint '{n}' is {j.type}: tether controls fixed-base arms with "
                    "revolute, continuous and prismatic joints only")
        self._lock_request = lock
        self._controlled = [n for n, j in joints.items() if j.type in MOVABLE_TYPES and n not in lock]
        if not self._controlled:
            raise RobotDescriptionError(str(self.urdf_path), "no controlled joint left (all fixed or locked)")

    def _write_limits(self) -> None:
        """Raw limits = URDF values with per-joint overrides; refuse a controlled joint lacking one."""
        cfg, joints = self.config, self._urdf.joints
        raw: dict[str, tuple[float, float, float, float]] = {}
        for n in self._controlled:
            j = joints[n]
            o = cfg.joint_overrides.get(n, JointOverride())
            tau = o.tau_max if o.tau_max is not None else j.effort
            vel = o.v_max if o.v_max is not None else j.velocity
            if tau is None:
                raise MissingLimitError(self.name, n, "effort")
            if vel is None:
                raise MissingLimitError(self.name, n, "velocity")
            if j.type == "continuous":
                if o.q_min is not None or o.q_max is not None:
                    raise ConfigError(f"limits.joint.{n}.q_min", "a continuous joint has no position limits; "
                                      "make it revolute in the URDF to bound it", cfg.source)
                lo, hi = -math.inf, math.inf
            else:
                lo = o.q_min if o.q_min is not None else j.lower
                hi = o.q_max if o.q_max is not None else j.upper
                if lo is None or hi is None:
                    raise MissingLimitError(self.name, n, "position")
                if not lo < hi:
                    raise ConfigError(f"limits.joint.{n}.q_min", f"q_min {lo} must be below q_max {hi}", cfg.source)
            raw[n] = (lo, hi, vel, tau)
            write_limits(j, lo, hi, vel, tau)
        # Locked joints keep whatever the URDF says; give Pinocchio finite effort/velocity anyway.
        self._raw_limits = raw

    def _build_pinocchio(self) -> None:
        try:
            full = pin.buildModelFromXML(self.urdf_xml)
        except (RuntimeError, ValueError) as exc:
            raise RobotDescriptionError(str(self.urdf_path), f"Pinocchio cannot build the model: {exc}") from None
        try:
            geom = pin.buildGeomFromUrdfString(
                full, self.urdf_xml, pin.COLLISION, package_dirs=[str(p) for p in self.package_dirs])
        except (RuntimeError, ValueError) as exc:
            raise RobotDescriptionError(str(self.urdf_path), f"cannot load collision geometry: {exc}") from None
        self.full_model = full
        # Locked joints' values: explicit, else the SRDF home posture, else 0, clipped into their range.
        q_full = pin.neutral(full)
        home_states = self._srdf.group_states
        locked: dict[str, float] = {}
        for n, v in self._lock_request.items():
            j = self._urdf.joints[n]
            if v is None:
                v = next((gs[n] for gs in home_states.values() if n in gs), 0.0)
            if j.lower is not None and j.upper is not None:
                v = min(max(v, j.lower), j.upper)
            locked[n] = float(v)
        for n in list(locked):  # mimic followers follow their (locked) leader
            j = self._urdf.joints[n]
            if j.mimic is not None and j.mimic[0] in locked and n not in self.config.lock:
                locked[n] = j.mimic[1] * locked[j.mimic[0]] + j.mimic[2]
        for n, v in locked.items():
            _set_joint_value(full, q_full, n, v)
        self.locked_joints: dict[str, float] = locked
        lock_ids = [full.getJointId(n) for n in locked]
        if lock_ids:
            model, geoms = pin.buildReducedModel(full, [geom], lock_ids, q_full)
            geom = geoms[0]
        else:
            model = full
        self.model: pin.Model = model
        self.data: pin.Data = model.createData()
        self.geometry_model: pin.GeometryModel = geom
        self.nq, self.nv = model.nq, model.nv
        joints: list[JointInfo] = []
        for jid in range(1, model.njoints):
            jm = model.joints[jid]
            name = model.names[jid]
            ujt = self._urdf.joints[name]
            kind = ujt.type
            if jm.nv != 1:
                raise RobotDescriptionError(
                    str(self.urdf_path), f"joint '{name}' has {jm.nv} DOFs; only 1-DOF joints are supported")
            joints.append(JointInfo(name, kind, jm.idx_q, jm.nq, jm.idx_v, jid, ujt.mimic))
        self.joints: list[JointInfo] = joints
        self.joint_names: list[str] = [j.name for j in joints]
        self._continuous = np.array([j.kind == "continuous" for j in joints])
        self._simple = not self._continuous.any() and self.nq == self.nv
        self._q_index = np.array([j.idx_q for j in joints])
        raw = np.array([self._raw_limits[n] for n in self.joint_names], dtype=float).reshape(-1, 4)
        self.urdf_limits = JointLimits(*(_readonly(raw[:, k]) for k in range(4)))
        m = self.config.position_margin
        q_min, q_max = raw[:, 0] + m, raw[:, 1] - m
        for i, n in enumerate(self.joint_names):
            if np.isfinite(q_min[i]) and not q_min[i] < q_max[i]:
                raise ConfigError("limits.position_margin", f"margin {m} leaves no range for joint '{n}' "
                                  f"[{raw[i, 0]}, {raw[i, 1]}]", self.config.source)
        self.limits = JointLimits(
            q_min=_readonly(q_min),
            q_max=_readonly(q_max),
            v_max=_readonly(raw[:, 2] * self.config.velocity_derating),
            tau_max=_readonly(raw[:, 3] * self.config.torque_derating),
        )

    def _build_references(self, ref_posture: str | None) -> None:
        refs: dict[str, np.ndarray] = {}
        srdf_names = list(self._srdf.group_states)
        neutral_full = pin.neutral(self.full_model)
        for name, values in self._srdf.group_states.items():
            q_full = neutral_full.copy()
            for jn, v in values.items():
                _set_joint_value(self.full_model, q_full, jn, v)
            refs[name] = self._reduce_q(q_full)
        for name, values in self.config.reference_configurations.items():
            if len(values) != self.nv:
                raise ConfigError(f"reference_configurations.{name}",
                                  f"has {len(values)} values, expected {self.nv} (one per joint: "
                                  f"{', '.join(self.joint_names)})", self.config.source)
            refs[name] = self.configuration(np.array(values))
        neutral = pin.neutral(self.model)
        refs.setdefault("neutral", neutral)
        if self.config.home is not None:
            if self.config.home not in refs:
                raise ConfigError("robot.home", f"no reference configuration '{self.config.home}' "
                                  f"(have: {', '.join(refs)})", self.config.source)
            home_name = self.config.home
        elif ref_posture is not None and ref_posture in refs:
            home_name = ref_posture
        elif "home" in refs:
            home_name = "home"
        else:  # the SRDF's first posture, else neutral
            home_name = srdf_names[0] if srdf_names else "neutral"
        outside = self._outside_limits(refs[home_name])
        if outside and self.config.home is not None:
            raise ConfigError("robot.home", f"reference configuration '{home_name}' puts {outside}",
                              self.config.source)
        if outside:  # a description's default posture outside its own limits: start where the limits allow
            inside = next((n for n, q in refs.items() if not self._outside_limits(q)), None)
            if inside is None:  # the posture with each offending joint moved 5 % of its range inside
                lo, hi = self.limits.q_min, self.limits.q_max
                bounded = np.isfinite(lo) & np.isfinite(hi)
                inset = np.where(bounded, 0.05 * np.where(bounded, hi - lo, 0.0), 0.0)
                pos = np.clip(self.joint_positions(refs[home_name]), lo + inset, hi - inset)
                inside = f"{home_name}_within_limits"
                refs[inside] = self.configuration(pos)
            warnings.warn(f"robot '{self.name}': its posture '{home_name}' puts {outside}; home is '{inside}' "
                          "instead", RobotWarning, stacklevel=3)
            home_name = inside
        for q in refs.values():
            q.setflags(write=False)
        self.reference_configurations: dict[str, np.ndarray] = refs
        self.home_name = home_name
        self.home = refs[home_name]
        self.neutral = refs["neutral"]

    def _outside_limits(self, q: np.ndarray) -> str:
        """'' if ``q`` is within the position limits, else which joint is where (for messages)."""
        pos = self.joint_positions(q)
        bad = np.flatnonzero((pos < self.limits.q_min) | (pos > self.limits.q_max))
        if not len(bad):
            return ""
        i = int(bad[0])
        return (f"joint '{self.joint_names[i]}' at {pos[i]:.4g} outside [{self.limits.q_min[i]:.4g}, "
                f"{self.limits.q_max[i]:.4g}]")

    def _build_dynamics_parameters(self) -> None:
        def per_joint(value: float | Mapping[str, float] | None, urdf_attr: str) -> np.ndarray:
            out = np.zeros(self.nv)
            for i, n in enumerate(self.joint_names):
                if value is None:
                    out[i] = getattr(self._urdf.joints[n], urdf_attr)
                elif isinstance(value, Mapping):
                    out[i] = value.get(n, getattr(self._urdf.joints[n], urdf_attr) if urdf_attr else 0.0)
                else:
                    out[i] = float(value)
            return out

        self.armature = _readonly(per_joint(self.config.armature, ""))  # "" -> 0 where a table omits a joint
        self.damping = _readonly(per_joint(self.config.damping, "damping"))
        self.friction = _readonly(per_joint(self.config.friction, "friction"))
        self.model.armature = np.array(self.armature)
        self.model.damping = np.array(self.damping)
        self.model.friction = np.array(self.friction)
        self.model.effortLimit = np.array(self.limits.tau_max)
        self.model.velocityLimit = np.array(self.limits.v_max)

    def _choose_ee_frame(self) -> str:
        m = self.model
        if self.config.ee_frame is not None:
            if not m.existFrame(self.config.ee_frame):
                raise ConfigError("robot.ee_frame", f"no frame '{self.config.ee_frame}' in the model",
                                  self.config.source)
            return self.config.ee_frame
        last_joint = m.njoints - 1
        bodies = [f.name for f in m.frames if f.type == pin.FrameType.BODY and f.parentJoint == last_joint]
        return bodies[-1] if bodies else m.frames[-1].name

    def _reduce_q(self, q_full: np.ndarray) -> np.ndarray:
        q = pin.neutral(self.model)
        for j in self.joints:
            fj = self.full_model.joints[self.full_model.getJointId(j.name)]
            q[j.idx_q : j.idx_q + j.nq] = q_full[fj.idx_q : fj.idx_q + fj.nq]
        return q

    # ------------------------------------------------------------------ spaces
    @property
    def positions_are_configuration(self) -> bool:
        """True when ``q`` is the joint positions themselves (nq == nv, no continuous joint)."""
        return self._simple

    def joint_positions(self, q: np.ndarray) -> np.ndarray:
        """Per-DOF joint positions (rad/m, length nv) of configuration ``q`` (length nq)."""
        if self._simple:
            return np.asarray(q, dtype=float)
        out = q[self._q_index].astype(float)
        for i in np.flatnonzero(self._continuous):
            k = self._q_index[i]
            out[i] = math.atan2(q[k + 1], q[k])
        return out

    def configuration(self, positions: np.ndarray) -> np.ndarray:
        """The configuration ``q`` (length nq) of per-DOF joint positions (length nv)."""
        positions = np.asarray(positions, dtype=float)
        if positions.shape != (self.nv,):
            raise ValueError(f"expected {self.nv} joint positions, got shape {positions.shape}")
        if self._simple:
            return positions.copy()
        q = np.zeros(self.nq)
        for i, j in enumerate(self.joints):
            if j.kind == "continuous":
                q[j.idx_q], q[j.idx_q + 1] = math.cos(positions[i]), math.sin(positions[i])
            else:
                q[j.idx_q] = positions[i]
        return q

    def random_configuration(self, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
        """A uniformly random configuration with every bounded joint inside [q_min+margin, q_max-margin]."""
        lo = np.where(np.isfinite(self.limits.q_min), self.limits.q_min + margin, -math.pi)
        hi = np.where(np.isfinite(self.limits.q_max), self.limits.q_max - margin, math.pi)
        return self.configuration(rng.uniform(lo, hi))

    def check_state(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Raise ValueError unless q has shape (nq,) and dq (nv,), both finite."""
        q = np.asarray(q)
        if q.shape != (self.nq,):
            raise ValueError(f"q has shape {q.shape}, expected ({self.nq},) (nq of {self.name})")
        if not np.isfinite(q).all():
            raise ValueError("q is not finite")
        if dq is not None:
            dq = np.asarray(dq)
            if dq.shape != (self.nv,):
                raise ValueError(f"dq has shape {dq.shape}, expected ({self.nv},) (nv of {self.name})")
            if not np.isfinite(dq).all():
                raise ValueError("dq is not finite")

    # ------------------------------------------------------------------ dynamics
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space inertia M(q) (kg m^2), armature included, full symmetric (nv x nv)."""
        M = pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T

    def mass_matrix_inverse(self, q: np.ndarray) -> np.ndarray:
        """M(q)^-1, full symmetric (nv x nv)."""
        Minv = pin.computeMinverse(self.model, self.data, q)
        return np.triu(Minv) + np.triu(Minv, 1).T

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Generalised gravity torque g(q) (Nm): the torque that holds the robot still at q."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def nonlinear_effects(self, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """h(q, dq) = C(q, dq) dq + g(q) (Nm), so that M ddq + h = tau."""
        return pin.nonLinearEffects(self.model, self.data, q, dq).copy()

    def forward_dynamics(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """ddq = M^-1 (tau - h) (rad/s^2) by the articulated-body algorithm."""
        return pin.aba(self.model, self.data, q, dq, tau).copy()

    def inverse_dynamics(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """tau = M ddq + h (Nm) by recursive Newton-Euler."""
        return pin.rnea(self.model, self.data, q, dq, ddq).copy()

    def frame_placement(self, q: np.ndarray, frame: str | None = None) -> np.ndarray:
        """World pose of a frame (the end-effector by default) as a 4x4 homogeneous matrix (m)."""
        fid = self.ee_frame_id if frame is None else self._frame_id(frame)
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, fid).homogeneous.copy()

    def frame_jacobian(self, q: np.ndarray, frame: str | None = None,
                       reference: pin.ReferenceFrame = pin.LOCAL_WORLD_ALIGNED) -> np.ndarray:
        """6 x nv Jacobian (linear rows first) of a frame, LOCAL_WORLD_ALIGNED by default."""
        fid = self.ee_frame_id if frame is None else self._frame_id(frame)
        return pin.computeFrameJacobian(self.model, self.data, q, fid, reference).copy()

    def ee_position(self, q: np.ndarray) -> np.ndarray:
        return self.frame_placement(q)[:3, 3]

    def frame_id(self, frame: str) -> int:
        """Frame index by name; a link (BODY) frame wins over a joint frame of the same name
        (KeyError if there is none)."""
        return self._frame_id(frame)

    def _frame_id(self, frame: str) -> int:
        """Frame index by name; a link (BODY) frame wins over a joint frame of the same name."""
        for ftype in (pin.FrameType.BODY, pin.FrameType.OP_FRAME, pin.FrameType.FIXED_JOINT, pin.FrameType.JOINT):
            if self.model.existFrame(frame, ftype):
                return self.model.getFrameId(frame, ftype)
        raise KeyError(f"robot '{self.name}' has no frame '{frame}'")

    # ------------------------------------------------------------------ twin
    def twin(self, timestep: float = 0.001, **kwargs: Any) -> Twin:
        """A MuJoCo model built from the same URDF; see :class:`tether.robots.twin.Twin`."""
        from .twin import Twin

        return Twin(self, timestep=timestep, **kwargs)

    def copy(self) -> Robot:
        """A Robot sharing the models but with its own Pinocchio data (for another thread)."""
        import copy as _copy

        other = _copy.copy(self)
        other.data = self.model.createData()
        from .collision import SelfCollisionModel

        other.collision = SelfCollisionModel(other, pairs=self.collision.pairs)
        return other

    def with_payload(self, mass_kg: float, com_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> Robot:
        """A Robot whose Pinocchio model carries a payload of ``mass_kg`` with its centre of mass at
        ``com_m`` (m, in the end-effector frame), a solid sphere of radius ``PAYLOAD_RADIUS_M``
        (as the twin's), merged into the inertia of the end-effector frame's parent joint. The
        description, twin, limits and kinematics are this robot's; only the model's inertia differs."""
        import copy as _copy

        from .collision import SelfCollisionModel

        mass = float(mass_kg)
        com = np.asarray(com_m, dtype=float).reshape(3)
        if not (math.isfinite(mass) and mass >= 0) or not np.isfinite(com).all():
            raise ValueError(f"payload {mass_kg!r} kg at {tuple(com_m)!r} m: need a finite mass >= 0 and a finite "
                             "centre of mass")
        other = _copy.copy(self)
        other.model = model = pin.Model(self.model)
        frame = model.frames[self.ee_frame_id]
        # the payload's centre in the parent joint's frame; sphere inertia about it
        at_joint = frame.placement.act(com)
        sphere = pin.Inertia(mass, at_joint, 0.4 * mass * PAYLOAD_RADIUS_M**2 * np.eye(3))
        model.inertias[frame.parentJoint] = model.inertias[frame.parentJoint] + sphere
        other.data = model.createData()
        other.collision = SelfCollisionModel(other, pairs=self.collision.pairs)
        other.declared_payload_kg, other.declared_payload_com_m = mass, tuple(float(x) for x in com)
        return other

    # ------------------------------------------------------------------ description
    @property
    def disabled_link_pairs(self) -> set[frozenset[str]]:
        return set(self._srdf.disabled_pairs) | {frozenset(p) for p in self.config.collision_disable}

    @property
    def srdf_has_collision_info(self) -> bool:
        return bool(self._srdf.disabled_pairs)

    @property
    def urdf_description(self) -> UrdfDescription:
        return self._urdf

    def describe(self) -> dict[str, Any]:
        """What `tether robots show` prints (JSON-able)."""
        return {
            "name": self.name,
            "joint_names": list(self.joint_names),
            "nq": self.nq,
            "nv": self.nv,
            "limits": self.limits.as_dict(),
            "units": [j.unit for j in self.joints],
            "collision_pairs": len(self.collision.pairs),
            "reference_configurations": {k: [float(x) for x in v] for k, v in self.reference_configurations.items()},
            "home": self.home_name,
            "ee_frame": self.ee_frame,
            "locked_joints": dict(self.locked_joints),
            "urdf": str(self.urdf_path),
            "srdf": str(self.srdf_path) if self.srdf_path else None,
            "config": self.config.source,
            "payload_kg": self.config.payload_kg,
        }

    def __repr__(self) -> str:
        return f"Robot({self.name!r}, nq={self.nq}, nv={self.nv}, joints={self.joint_names})"


def _set_joint_value(model: pin.Model, q: np.ndarray, joint: str, value: float) -> None:
    """Write a joint's position (rad or m) into configuration q, handling (cos, sin) joints."""
    jm = model.joints[model.getJointId(joint)]
    if jm.nq == 2 and jm.nv == 1:
        q[jm.idx_q], q[jm.idx_q + 1] = math.cos(value), math.sin(value)
    elif jm.nq == 1:
        q[jm.idx_q] = value
