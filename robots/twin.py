"""The MuJoCo twin: a MuJoCo model compiled from the same URDF XML that Pinocchio was built from.

What the twin does with the description (each is a MuJoCo default tether changes):
- mesh paths are absolute (MuJoCo cannot resolve ``package://``), static bodies are kept
  (``fusestatic = false``) so that every URDF link is a MuJoCo body of the same name;
- locked joints (grippers, mimic followers) are removed and their bodies welded at the locked
  value, so the twin has exactly the controlled model's DOFs; mimic equalities go with them;
- one torque motor per controlled joint, in ``joint_names`` order, ``ctrlrange = +-tau_max``
  (the URDF's physical limit, before derating);
- link pairs the self-collision model does not check are excluded from contacts;
- joint ranges are *not* enforced by default (``hard_stops=False``): the twin must show a limit
  violation if the safety layer allowed one, not hide it behind a simulated end stop.

Map between the twin and the robot (``Twin.qpos_adr[i]``, ``Twin.dof_adr[i]`` for joint i of
``robot.joint_names``): ``qpos[qpos_adr[i]]`` is joint i's position (rad/m) — for a continuous joint
Pinocchio's ``q`` holds (cos, sin) of it instead — and ``qvel[dof_adr[i]] == dq[i]``,
``ctrl[i] == tau[i]``. :meth:`Twin.set_state` and :meth:`Twin.state` do the conversion.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco
import numpy as np

from .errors import RobotDescriptionError
from .meshes import with_mujoco_meshes

if TYPE_CHECKING:
    from .model import Robot

INTEGRATORS = {
    "euler": mujoco.mjtIntegrator.mjINT_EULER,
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
    "rk4": mujoco.mjtIntegrator.mjINT_RK4,
}
EE_SITE = "tether_ee"
#: brake holding torque as a multiple of each joint's actuator limit, and its friction impedance
BRAKE_FRICTION_FACTOR = 2.0
BRAKE_SOLIMP = (0.9999, 0.99999)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, np.asarray(a, float), np.asarray(b, float))
    return out


def _rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    out = np.zeros(3)
    mujoco.mju_rotVecQuat(out, np.asarray(v, float), np.asarray(quat, float))
    return out


def _vector_param(current: object, value: float) -> object:
    """MuJoCo 4 made joint damping a polynomial (3 coefficients); the linear one comes first."""
    if np.ndim(current) == 0:
        return value
    out = np.zeros(np.shape(current))
    out[0] = value
    return out


def _per_joint(value: float | np.ndarray | None, default: np.ndarray, what: str) -> np.ndarray:
    if value is None:
        return np.array(default, dtype=float)
    arr = np.broadcast_to(np.asarray(value, dtype=float), default.shape).copy()
    if not np.isfinite(arr).all() or (arr < 0).any():
        raise ValueError(f"twin {what} must be finite and >= 0, got {value!r}")
    return arr


class Twin:
    """A MuJoCo model and data of ``robot``; see the module doc for the state map.

    Args:
        timestep: physics step (s); 1 ms or finer for the safety guarantees.
        armature, damping, frictionloss: per-joint (or one) value replacing the robot's
            (kg m^2, N m s/rad, N m). The robot's armature is also in Pinocchio's M(q); a different
            twin value is a deliberate model mismatch.
        integrator: "implicitfast" (default, stable with damping), "euler", "implicit" or "rk4".
        hard_stops: enforce joint ranges at the URDF limits (mechanical end stops).
        gravity: False turns gravity off.
    """

    def __init__(self, robot: Robot, timestep: float = 0.001, armature: float | np.ndarray | None = None,
                 damping: float | np.ndarray | None = None, frictionloss: float | np.ndarray | None = None,
                 integrator: str = "implicitfast", hard_stops: bool = False, gravity: bool = True) -> None:
        if not (timestep > 0 and np.isfinite(timestep)):
            raise ValueError(f"twin timestep must be > 0 s, got {timestep}")
        if integrator not in INTEGRATORS:
            raise ValueError(f"unknown integrator '{integrator}' (have: {', '.join(INTEGRATORS)})")
        self.robot = robot
        self.armature = _per_joint(armature, robot.armature, "armature")
        self.damping = _per_joint(damping, robot.damping, "damping")
        self.frictionloss = _per_joint(frictionloss, robot.friction, "frictionloss")
        spec = self._build_spec(robot, hard_stops, timestep)
        spec.option.timestep = timestep
        spec.option.integrator = INTEGRATORS[integrator]
        if not gravity:
            spec.option.gravity = [0.0, 0.0, 0.0]
        try:
            self.model: mujoco.MjModel = spec.compile()
        except ValueError as exc:
            raise RobotDescriptionError(str(robot.urdf_path), "MuJoCo cannot compile the twin: "
                                        + " ".join(str(exc).split())) from None
        self.spec = spec
        self.data: mujoco.MjData = mujoco.MjData(self.model)
        m = self.model
        jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in robot.joint_names]
        self.qpos_adr = np.array([m.jnt_qposadr[j] for j in jids])
        self.dof_adr = np.array([m.jnt_dofadr[j] for j in jids])
        self.ee_site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, EE_SITE)
        self.body_names = [m.body(i).name for i in range(m.nbody)]
        self._M = np.zeros((m.nv, m.nv))
        self.brakes_engaged = False
        self._solref_nominal = m.dof_solref.copy()
        self._solimp_nominal = m.dof_solimp.copy()
        self.set_state(robot.home, np.zeros(robot.nv))

    # ------------------------------------------------------------------ build
    def _build_spec(self, robot: Robot, hard_stops: bool, timestep: float) -> mujoco.MjSpec:
        try:
            spec = mujoco.MjSpec.from_string(with_mujoco_meshes(robot.urdf_xml))
        except ValueError as exc:
            raise RobotDescriptionError(str(robot.urdf_path), "MuJoCo cannot parse the URDF: "
                                        + " ".join(str(exc).split())) from None
        spec.compiler.fusestatic = False
        spec.compiler.discardvisual = True
        # Locked joints: weld the body at the locked value, then drop the joint (and any mimic equality).
        for name, value in robot.locked_joints.items():
            j = spec.joint(name)
            if j is None:
                continue
            body = j.parent
            axis = np.asarray(j.axis, float)
            axis = axis / np.linalg.norm(axis)
            quat, pos, jpos = np.asarray(body.quat, float), np.asarray(body.pos, float), np.asarray(j.pos, float)
            if j.type == mujoco.mjtJoint.mjJNT_SLIDE:
                body.pos = pos + _rotate(quat, axis * value)
            elif j.type == mujoco.mjtJoint.mjJNT_HINGE:
                rq = np.zeros(4)
                mujoco.mju_axisAngle2Quat(rq, axis, value)
                body.quat = _quat_mul(quat, rq)
                body.pos = pos + _rotate(quat, jpos - _rotate(rq, jpos))
            spec.delete(j)
        locked = set(robot.locked_joints)
        for eq in list(spec.equalities):
            if eq.type == mujoco.mjtEq.mjEQ_JOINT and ({eq.name1, eq.name2} & locked):
                spec.delete(eq)
        for i, name in enumerate(robot.joint_names):
            j = spec.joint(name)
            j.limited = mujoco.mjtLimited.mjLIMITED_TRUE if hard_stops else mujoco.mjtLimited.mjLIMITED_FALSE
            if hard_stops:
                j.range = [robot.urdf_limits.q_min[i], robot.urdf_limits.q_max[i]]
            j.armature = float(self.armature[i])
            j.damping = _vector_param(j.damping, float(self.damping[i]))
            j.frictionloss = float(self.frictionloss[i])
            # MuJoCo's friction loss is a soft velocity constraint (default time constant 20 ms):
            # while a joint decelerates faster than that constraint asks, its "friction" weakens
            # and even pushes the joint on, which dry friction never does. Its stiffest setting
            # (time constant of two physics steps) makes it Coulomb friction, f opposing motion.
            j.solref_friction = [2.0 * timestep, 1.0]
            tau = float(robot.urdf_limits.tau_max[i])
            act = spec.add_actuator()
            act.name = f"motor_{name}"
            act.target = name
            act.trntype = mujoco.mjtTrn.mjTRN_JOINT
            act.gainprm[0] = 1.0
            act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.ctrlrange = [-tau, tau]
        # End-effector site at the Pinocchio EE frame, on the body of the link carrying it.
        link, placement = self._ee_link_and_offset(robot)
        body = spec.body(link)
        site = body.add_site()
        site.name = EE_SITE
        site.pos = placement[:3, 3]
        q = np.zeros(4)
        mujoco.mju_mat2Quat(q, placement[:3, :3].flatten())
        site.quat = q
        # Contacts only between the link pairs the self-collision model checks.
        allowed = robot.collision.link_pairs
        links = [b.name for b in spec.bodies if b.name and b.name != "world" and b.first_geom() is not None]
        for a in range(len(links)):
            for b in range(a + 1, len(links)):
                if frozenset((links[a], links[b])) not in allowed:
                    spec.add_exclude(bodyname1=links[a], bodyname2=links[b])
        return spec

    @staticmethod
    def _ee_link_and_offset(robot: Robot) -> tuple[str, np.ndarray]:
        """The URDF link the EE frame is rigidly attached to, and the frame's pose in that link (4x4)."""
        import pinocchio as pin

        m = robot.model
        fid = robot.ee_frame_id
        f = m.frames[fid]
        links = set(robot.urdf_description.links)
        cur = fid
        while m.frames[cur].name not in links or m.frames[cur].type != pin.FrameType.BODY:
            parent = m.frames[cur].parentFrame
            if parent == cur:
                break
            cur = parent
        link_frame = m.frames[cur]
        rel = link_frame.placement.inverse() * f.placement if cur != fid else pin.SE3.Identity()
        return link_frame.name, rel.homogeneous

    # ------------------------------------------------------------------ state
    def set_state(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Put the twin at Pinocchio configuration q (nq) and velocity dq (nv), then mj_forward."""
        self.robot.check_state(q, dq)
        self.data.qpos[self.qpos_adr] = self.robot.joint_positions(q)
        self.data.qvel[self.dof_adr] = dq
        self.data.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """(q, dq) in the robot's convention (q of length nq, dq of length nv)."""
        return self.robot.configuration(self.data.qpos[self.qpos_adr]), self.data.qvel[self.dof_adr].copy()

    def positions(self) -> np.ndarray:
        """Joint positions per DOF (rad/m), ``joint_names`` order."""
        return self.data.qpos[self.qpos_adr].copy()

    @property
    def time(self) -> float:
        return float(self.data.time)

    def set_brakes(self, engaged: bool) -> None:
        """Model holding brakes: while engaged, every joint gets dry friction of twice its actuator
        limit, made near-rigid (``solref`` = 2 physics steps, ``solimp`` 0.9999..0.99999) so that a
        held arm creeps by less than 1e-4 rad/s and a moving joint slips to a stop with a bounded
        torque, as a real brake does. Released, the joint's own friction returns."""
        if engaged == self.brakes_engaged:
            return
        m, dof = self.model, self.dof_adr
        if engaged:
            m.dof_frictionloss[dof] = self.frictionloss + BRAKE_FRICTION_FACTOR * self.robot.urdf_limits.tau_max
            m.dof_solref[dof, 0] = 2.0 * m.opt.timestep  # the stiffest MuJoCo allows
            m.dof_solref[dof, 1] = 1.0
            m.dof_solimp[dof, 0], m.dof_solimp[dof, 1] = BRAKE_SOLIMP
        else:
            m.dof_frictionloss[dof] = self.frictionloss
            m.dof_solref[dof] = self._solref_nominal[dof]
            m.dof_solimp[dof] = self._solimp_nominal[dof]
        self.brakes_engaged = engaged

    def step(self, tau: np.ndarray, substeps: int = 1) -> None:
        """Apply joint torques tau (Nm, ``joint_names`` order) for ``substeps`` physics steps."""
        self.data.ctrl[:] = tau
        for _ in range(substeps):
            mujoco.mj_step(self.model, self.data)

    # ------------------------------------------------------------------ quantities for comparison
    def mass_matrix(self) -> np.ndarray:
        """M(q) (nv x nv) at the current state, rows/cols in ``joint_names`` order (armature included)."""
        if _FULLM_TAKES_DATA:  # mujoco >= 4.0
            mujoco.mj_fullM(self.model, self.data, self._M)
        else:
            mujoco.mj_fullM(self.model, self._M, self.data.qM)
        return self._M[np.ix_(self.dof_adr, self.dof_adr)].copy()

    def bias(self) -> np.ndarray:
        """Coriolis + centrifugal + gravity torques (Nm), i.e. Pinocchio's nonlinear effects."""
        return self.data.qfrc_bias[self.dof_adr].copy()

    def ee_pose(self) -> np.ndarray:
        """World pose of the end-effector site as a 4x4 matrix (m)."""
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[self.ee_site].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[self.ee_site]
        return T

    def robot_contacts(self) -> list[tuple[str, str, float]]:
        """Penetrating contacts between two robot bodies: (body_a, body_b, distance m)."""
        m, d = self.model, self.data
        if d.ncon == 0:
            return []
        dist = d.contact.dist[: d.ncon]
        geoms = d.contact.geom[: d.ncon]
        out = []
        for k in np.flatnonzero(dist < 0):
            ba, bb = m.geom_bodyid[geoms[k, 0]], m.geom_bodyid[geoms[k, 1]]
            if ba and bb:
                out.append((self.body_names[ba], self.body_names[bb], float(dist[k])))
        return out


def _fullm_takes_data() -> bool:
    m = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><joint/><geom size='1'/></body></worldbody></mujoco>")
    d = mujoco.MjData(m)
    try:
        mujoco.mj_fullM(m, d, np.zeros((1, 1)))
        return True
    except TypeError:
        return False


_FULLM_TAKES_DATA = _fullm_takes_data()
