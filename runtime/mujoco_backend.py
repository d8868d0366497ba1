"""The MuJoCo twin as a backend: physics at its own timestep, control every k substeps.

``MujocoTwin`` owns a :class:`tether.robots.twin.Twin` (``robot.twin(timestep=physics_dt)``). Each
``write`` applies one torque for ``control_dt / physics_dt`` physics substeps (an integer: checked),
so simulated time advances by exactly one control period per tick, in real time or as fast as
possible — the loop's clock decides. In real time an overrun skips whole periods of the clock; the
loop then calls :meth:`MujocoTwin.advance`, which steps the skipped periods with the last torque
held (what actuators do when a command is late), so the twin's time follows the wall clock.

Brakes (``write(..., brake=True)``, the safety layer's ``report.brake``) are modelled as a friction
brake on every joint: while engaged, the joint's friction loss is ``BRAKE_FRICTION_FACTOR`` (2) x
the actuator's torque limit, so it holds the arm against gravity and any torque the motor can make,
and decelerates a moving joint with a bounded torque (it slips, as a real brake does; from 2 rad/s a
Panda is stopped within ~20 ms). MuJoCo's friction loss is a soft constraint; it is stiffened while
engaged (``solref`` = 2 physics steps, ``solimp`` 0.9999..0.99999) so that a held arm creeps by
< 1e-5 rad/s instead of ~1e-2. Released, the joint's own parameters are restored.

Perturbations (sim-to-real checks, all off by default, see :class:`Perturbations`) change the twin
only: the Pinocchio model the safety layer uses stays nominal, which is the point.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from tether.robots.errors import TetherError
from tether.robots.model import PAYLOAD_RADIUS_M

from .backend import Backend, BackendFault, BackendStateError, JointState

if TYPE_CHECKING:
    from tether.robots import Robot
    from tether.robots.twin import Twin

#: brake holding torque as a multiple of each joint's actuator limit (Nm / Nm)
BRAKE_FRICTION_FACTOR = 2.0
#: friction-loss impedance while braked (MuJoCo solimp d0, d_width): near-rigid
BRAKE_SOLIMP = (0.9999, 0.99999)


class BackendConfigError(TetherError, ValueError):
    """A backend argument that cannot work (a physics step not dividing the control period, ...)."""


#: physics substeps per control period, at most (1 kHz control: a 1 us physics step)
MAX_SUBSTEPS = 1000
#: the longest command latency a perturbation may model (ticks): the twin keeps a FIFO of them
MAX_LATENCY_TICKS = 10_000


def check_physics_dt(physics_dt: float, control_dt: float) -> int:
    """Physics substeps per control period, or BackendConfigError unless the ratio is a whole number."""
    for name, v in (("physics dt", physics_dt), ("control period", control_dt)):
        if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
            raise BackendConfigError(f"{name} must be > 0 s, got {v!r}")
    ratio = control_dt / physics_dt
    k = round(ratio)
    if k < 1 or abs(ratio - k) > 1e-9 * max(1.0, ratio):
        raise BackendConfigError(f"physics dt {physics_dt:g} s does not divide the control period {control_dt:g} s "
                                 f"({ratio:.4g} steps); use the period / N")
    if k > MAX_SUBSTEPS:  # each is a MuJoCo step: a tick would take seconds, or forever
        raise BackendConfigError(f"physics dt {physics_dt:g} s is {ratio:.4g} steps per control period "
                                 f"{control_dt:g} s; at most {MAX_SUBSTEPS}")
    return int(k)


@dataclass(frozen=True)
class Perturbations:
    """Differences between the twin and the nominal model (the real robot is never the model).

    Dynamics (applied once, at construction):
        mass_scale: every link's mass and inertia x this (> 0).
        payload_kg: a mass (kg) rigidly attached at the end-effector site (a 3 cm solid sphere).
        friction_scale: joint friction loss x this; extra_friction_nm: Nm added on every joint
            (most robot configs have zero friction, so a scale alone would change nothing).
        damping_scale: joint viscous damping x this.
    Sensors and actuators (per tick, from the seeded RNG):
        q_noise_std: Gaussian noise on the read joint positions (rad, or m for prismatic joints).
        dq_noise_std: Gaussian noise on the read joint velocities (rad/s).
        q_quantum, dq_quantum: the read positions (rad, or m) and velocities (rad/s) rounded to a
            multiple of this step, after the noise, as an encoder or a 16/12-bit MIT reply does (0: exact).
        tau_noise_std: Gaussian torque error of the actuators (Nm), added *after* the safety layer
            (it is the actuator's error, not the controller's), then clipped to the actuator's
            ctrlrange (its physical torque limit).
        latency_ticks: the torque applied at tick k is the one written at tick k - latency_ticks (a
            FIFO; the first command fills it). Brakes are not delayed.
    Sim-to-real additions (all nominal by default):
        payload_com_m: the payload's centre of mass in the end-effector frame (m), from the EE site.
        armature_scale: every joint's reflected rotor inertia (MuJoCo armature) x this (> 0).
        torque_offset_nm: a constant actuator torque bias (Nm) added on every joint after the
            safety layer (a miscalibrated torque sensor or current offset); may be negative.
        period_jitter: each control period lasts (1 + u) periods, u uniform in +-period_jitter,
            rounded to whole physics steps (a controller whose period is not exact).
    """

    mass_scale: float = 1.0
    payload_kg: float = 0.0
    friction_scale: float = 1.0
    extra_friction_nm: float = 0.0
    damping_scale: float = 1.0
    q_noise_std: float = 0.0
    dq_noise_std: float = 0.0
    tau_noise_std: float = 0.0
    latency_ticks: int = 0
    q_quantum: float = 0.0
    dq_quantum: float = 0.0
    payload_com_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    armature_scale: float = 1.0
    torque_offset_nm: float = 0.0
    period_jitter: float = 0.0

    def __post_init__(self) -> None:
        com = self.payload_com_m
        if not (isinstance(com, list | tuple | np.ndarray) and len(com) == 3
                and all(isinstance(c, int | float) and not isinstance(c, bool) and math.isfinite(c) for c in com)):
            raise BackendConfigError(f"perturbation payload_com_m must be 3 finite numbers (m), got {com!r}")
        object.__setattr__(self, "payload_com_m", tuple(float(c) for c in com))
        for name, value in asdict(self).items():
            if name == "payload_com_m":
                continue
            if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                raise BackendConfigError(f"perturbation {name} must be a finite number, got {value!r}")
            if value < 0 and name != "torque_offset_nm":
                raise BackendConfigError(f"perturbation {name} must be >= 0, got {value!r}")
        if self.armature_scale <= 0:
            raise BackendConfigError(f"perturbation armature_scale must be > 0, got {self.armature_scale!r}")
        if self.period_jitter >= 1:
            raise BackendConfigError(f"perturbation period_jitter must be < 1 (a fraction), got {self.period_jitter!r}")
        if self.mass_scale <= 0:
            raise BackendConfigError(f"perturbation mass_scale must be > 0, got {self.mass_scale!r}")
        if not isinstance(self.latency_ticks, int):
            raise BackendConfigError(f"perturbation latency_ticks must be an integer, got {self.latency_ticks!r}")
        if self.latency_ticks > MAX_LATENCY_TICKS:
            raise BackendConfigError(f"perturbation latency_ticks must be <= {MAX_LATENCY_TICKS}, "
                                     f"got {self.latency_ticks!r}")

    @property
    def any(self) -> bool:
        return self != Perturbations()

    def as_dict(self) -> dict[str, Any]:
        """Only the fields that differ from nominal."""
        nominal = asdict(Perturbations())
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items() if v != nominal[k]}


#: the model arrays the dynamics perturbations change (restored by MujocoTwin.set_perturbations)
_PERTURBED_FIELDS = ("body_mass", "body_inertia", "body_ipos", "body_iquat", "dof_damping", "dof_frictionloss",
                     "dof_armature", "dof_solref", "dof_solimp")


class SubstepStates:
    """The twin's state after each physics substep since the last :meth:`clear`: full ``qpos`` /
    ``qvel`` rows and the penetrating robot-robot contacts of the rows that had any. The backend
    keeps them while it steps (copies only); a checker reads them after the write and clears them."""

    def __init__(self, twin: Twin, capacity: int = 8) -> None:
        self.twin = twin
        m = twin.model
        self.qpos = np.zeros((capacity, m.nq))
        self.qvel = np.zeros((capacity, m.nv))
        self.contacts: list[tuple[int, list[tuple[str, str, float]]]] = []  # (row, contacts) where any
        self.n = 0

    def clear(self) -> None:
        self.n = 0
        self.contacts.clear()

    def keep(self) -> None:
        """The twin's state now (after a physics step) as the next row."""
        n, d = self.n, self.twin.data
        if n == len(self.qpos):  # an overrun's skipped periods: more substeps than usual
            self.qpos = np.concatenate([self.qpos, np.zeros_like(self.qpos)])
            self.qvel = np.concatenate([self.qvel, np.zeros_like(self.qvel)])
        self.qpos[n] = d.qpos
        self.qvel[n] = d.qvel
        if d.ncon:
            c = self.twin.robot_contacts()
            if c:
                self.contacts.append((n, c))
        self.n = n + 1


def _as_slice(index: np.ndarray) -> slice | np.ndarray:
    """``index`` as a basic slice when it is a contiguous ascending run, else itself."""
    idx = np.asarray(index)
    if idx.ndim == 1 and len(idx) and np.array_equal(idx, np.arange(idx[0], idx[0] + len(idx))):
        return slice(int(idx[0]), int(idx[0]) + len(idx))
    return idx


class MujocoTwin(Backend):
    """The robot's MuJoCo twin behind the :class:`Backend` interface.

    Args:
        robot: the robot (``robot.twin`` builds the MuJoCo model from its URDF).
        physics_dt: physics timestep (s).
        control_dt: control period (s); None: set by the control loop from its rate.
        perturbations: see :class:`Perturbations`.
        seed: seeds the sensor/actuator noise; ``start`` re-seeds, so every run is reproducible.
        q0, dq0: the state ``start`` puts the twin in (default: the robot's home, at rest).
        twin_kwargs: passed to ``robot.twin`` (damping, armature, integrator, hard_stops, ...).
    """

    def __init__(self, robot: Robot, physics_dt: float = 0.001, control_dt: float | None = None,
                 perturbations: Perturbations | None = None, seed: int = 0, q0: np.ndarray | None = None,
                 dq0: np.ndarray | None = None, **twin_kwargs: Any) -> None:
        if not (isinstance(physics_dt, int | float) and math.isfinite(physics_dt) and physics_dt > 0):
            raise BackendConfigError(f"physics_dt must be > 0 s, got {physics_dt!r}")
        self._robot = robot
        self.physics_dt = float(physics_dt)
        self.perturbations = perturbations or Perturbations()
        self.seed = int(seed)
        self.q0 = np.array(robot.home if q0 is None else q0, dtype=float)
        self.dq0 = np.zeros(robot.nv) if dq0 is None else np.array(dq0, dtype=float)
        robot.check_state(self.q0, self.dq0)
        self.twin: Twin = robot.twin(timestep=self.physics_dt, **twin_kwargs)
        self.model: mujoco.MjModel = self.twin.model
        self.data: mujoco.MjData = self.twin.data
        self._dof = self.twin.dof_adr
        self._qpos = self.twin.qpos_adr
        # read() and write() every tick: views of MjData's arrays (fixed for its lifetime; each
        # attribute access builds a new view) and basic slices where the robot's joints are
        # contiguous (a slice and a copy cost less than an index array)
        d = self.data
        self._qpos_view, self._qvel_view, self._qfrc_view = d.qpos, d.qvel, d.qfrc_actuator
        self._ctrl_view = d.ctrl
        self._qpos_at, self._dof_at = _as_slice(self._qpos), _as_slice(self._dof)
        m = self.model
        # the compiled model's own values: set_perturbations starts from them (no recompile)
        self._unperturbed = {k: getattr(m, k).copy() for k in _PERTURBED_FIELDS}
        self._apply_dynamics_perturbations()
        self._nominal = (m.dof_damping.copy(), m.dof_frictionloss.copy(), m.dof_solref.copy(), m.dof_solimp.copy())
        tau_lim = np.abs(m.actuator_ctrlrange).max(axis=1)  # actuator i drives joint i (robots/twin.py)
        self._ctrl_lo, self._ctrl_hi = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1].copy()
        self.brake_friction_nm = BRAKE_FRICTION_FACTOR * tau_lim
        self.control_dt: float | None = None
        self.substeps = 0
        if control_dt is not None:
            self.set_control_period(control_dt)
        #: called after every physics substep with the Twin
        self.on_substep: Callable[[Twin], None] | None = None
        #: where set, every physics substep's state is kept in it (the violation monitor checks them after the write)
        self.substep_states: SubstepStates | None = None
        self.brake_engaged = False
        self.applied_torque = np.zeros(robot.nv)  # Nm, what the actuators applied at the last write
        self._fifo: deque[np.ndarray] = deque()
        self._rng = np.random.default_rng(self.seed)
        self._state = "created"

    # ------------------------------------------------------------------ Backend
    @property
    def robot(self) -> Robot:
        return self._robot

    @property
    def time(self) -> float:
        """Simulated time (s)."""
        return float(self.data.time)

    @property
    def name(self) -> str:
        return "mujoco"

    def set_control_period(self, dt: float) -> None:
        """Control period (s); must be a whole number of physics steps."""
        self.substeps = check_physics_dt(self.physics_dt, dt)
        self.control_dt = float(dt)

    def start(self) -> None:
        if self._state == "started":
            raise BackendStateError("MujocoTwin.start: already started")
        if self.control_dt is None:
            raise BackendStateError("MujocoTwin.start: no control period (pass control_dt or run it in a ControlLoop)")
        mujoco.mj_resetData(self.model, self.data)
        self._set_brake(False)
        self.twin.set_state(self.q0, self.dq0)
        self._fifo.clear()
        self._rng = np.random.default_rng(self.seed)
        self.applied_torque = np.zeros(self._robot.nv)
        self._state = "started"

    def read(self) -> JointState:
        if self._state != "started":
            raise BackendStateError(f"MujocoTwin.read: backend is {self._state}, call start() first")
        p = self.perturbations
        pos = self._qpos_view[self._qpos_at].copy()
        dq = self._qvel_view[self._dof_at].copy()
        if p.q_noise_std:
            pos = pos + self._rng.normal(0.0, p.q_noise_std, pos.shape)
        if p.dq_noise_std:
            dq += self._rng.normal(0.0, p.dq_noise_std, dq.shape)
        if p.q_quantum:
            pos = np.round(pos / p.q_quantum) * p.q_quantum
        if p.dq_quantum:
            dq = np.round(dq / p.dq_quantum) * p.dq_quantum
        q = pos if self._robot.positions_are_configuration else self._robot.configuration(pos)  # pos: a copy
        return JointState(q, dq, self._qfrc_view[self._dof_at].copy(), float(self.data.time))

    def write(self, tau: np.ndarray, brake: bool = False) -> None:
        if self._state != "started":
            raise BackendStateError(f"MujocoTwin.write: backend is {self._state}, call start() first")
        tau = np.asarray(tau, dtype=float)
        # (all(map(isfinite, ...)) on a short vector costs less than np.isfinite(...).all())
        if tau.shape != (self._robot.nv,) or not all(map(math.isfinite, tau.tolist())):
            # the safety layer never sends this; a real actuator would refuse the frame too
            raise BackendFault(f"refused torque command of shape {tau.shape} (finite: {np.isfinite(tau).all()})")
        p = self.perturbations
        applied = tau
        if p.latency_ticks:
            if not self._fifo:
                self._fifo.extend(tau.copy() for _ in range(p.latency_ticks))
            self._fifo.append(tau.copy())
            applied = self._fifo.popleft()
        if p.tau_noise_std or p.torque_offset_nm:
            noise = self._rng.normal(0.0, p.tau_noise_std, applied.shape) if p.tau_noise_std else 0.0
            applied = np.clip(applied + noise + p.torque_offset_nm, self._ctrl_lo, self._ctrl_hi)
        if bool(brake) != self.brake_engaged:
            self._set_brake(bool(brake))
        self.applied_torque = np.array(applied)
        self._ctrl_view[:] = applied
        substeps = self.substeps
        if p.period_jitter:
            j = p.period_jitter * substeps
            substeps = max(1, round(substeps + self._rng.uniform(-j, j)))
        self._step(substeps)

    def reset_state(self, q: np.ndarray, dq: np.ndarray) -> None:
        """Put the started twin at (q, dq) with the brakes released and no command in flight: a new
        episode on the same twin (its time and noise stream go on)."""
        if self._state != "started":
            raise BackendStateError(f"MujocoTwin.reset_state: backend is {self._state}, call start() first")
        self.twin.set_state(q, dq)
        if self.brake_engaged:
            self._set_brake(False)
        self._fifo.clear()

    def advance(self, periods: int) -> None:
        """The controller missed ``periods`` control periods (a real-time overrun): the actuators keep
        applying the last torque meanwhile, as hardware does, so the twin's time keeps up with the
        wall clock and an overrun has its physical consequence. The latency FIFO does not move (no
        command was written)."""
        if self._state != "started" or periods <= 0:
            return
        self.data.ctrl[:] = self.applied_torque
        self._step(periods * self.substeps)

    def _step(self, n: int) -> None:
        """``n`` physics steps with the current ctrl, each kept / reported where asked."""
        m, d, cb, kept = self.model, self.data, self.on_substep, self.substep_states
        if cb is None and kept is None:
            mujoco.mj_step(m, d, nstep=n)
            return
        for _ in range(n):
            mujoco.mj_step(m, d)
            if kept is not None:
                kept.keep()
            if cb is not None:
                cb(self.twin)

    def stop(self) -> None:
        """Torque off and brakes on (the twin keeps its state for inspection)."""
        if self._state == "started":
            self.data.ctrl[:] = 0.0
            self._set_brake(True)
        self._state = "stopped"

    @property
    def started(self) -> bool:
        return self._state == "started"

    def set_perturbations(self, perturbations: Perturbations) -> None:
        """Another twin of the same robot without compiling it again (a new episode's draw): the
        model's masses, inertias and joint parameters are reset to the compiled ones, then perturbed.
        Call it stopped (between runs); ``start`` then puts the twin at ``q0``."""
        if self._state == "started":
            raise BackendStateError("MujocoTwin.set_perturbations: stop the twin first")
        m = self.model
        self._set_brake(False)
        for k, v in self._unperturbed.items():
            getattr(m, k)[:] = v
        self.perturbations = perturbations
        self._apply_dynamics_perturbations(recompute=True)
        self._nominal = (m.dof_damping.copy(), m.dof_frictionloss.copy(), m.dof_solref.copy(), m.dof_solimp.copy())

    # ------------------------------------------------------------------ model changes
    def _set_brake(self, on: bool) -> None:
        m, dof = self.model, self._dof
        damping, friction, solref, solimp = self._nominal
        if on:
            m.dof_frictionloss[dof] = friction[dof] + self.brake_friction_nm
            m.dof_solref[dof, 0] = 2.0 * self.physics_dt  # the stiffest MuJoCo allows
            m.dof_solref[dof, 1] = 1.0
            m.dof_solimp[dof, 0], m.dof_solimp[dof, 1] = BRAKE_SOLIMP
        else:
            m.dof_damping[:] = damping
            m.dof_frictionloss[:] = friction
            m.dof_solref[:] = solref
            m.dof_solimp[:] = solimp
        self.brake_engaged = on

    def _apply_dynamics_perturbations(self, recompute: bool = False) -> None:
        p, m = self.perturbations, self.model
        if p.mass_scale != 1.0:
            m.body_mass[1:] *= p.mass_scale  # body 0 is the world
            m.body_inertia[1:] *= p.mass_scale
        if p.payload_kg > 0:
            self._add_payload(p.payload_kg, np.array(p.payload_com_m))
        m.dof_armature[self._dof] *= p.armature_scale
        m.dof_damping[self._dof] *= p.damping_scale
        m.dof_frictionloss[self._dof] = m.dof_frictionloss[self._dof] * p.friction_scale + p.extra_friction_nm
        if recompute or p.mass_scale != 1.0 or p.payload_kg > 0 or p.armature_scale != 1.0:
            mujoco.mj_setConst(m, self.data)  # derived quantities (subtree masses, ...) from the new masses
        mujoco.mj_forward(m, self.data)

    def _add_payload(self, mass: float, com_in_ee: np.ndarray | None = None) -> None:
        """Merge a solid sphere of ``mass`` at the EE site (offset by ``com_in_ee``, m, EE frame) into
        the site's body (mass, COM, inertia)."""
        m = self.model
        site = self.twin.ee_site
        b = int(m.site_bodyid[site])
        r = m.site_pos[site].copy()  # site position in the body frame
        if com_in_ee is not None and com_in_ee.any():
            Rs = np.zeros(9)
            mujoco.mju_quat2Mat(Rs, m.site_quat[site])
            r = r + Rs.reshape(3, 3) @ com_in_ee
        mb, cb = float(m.body_mass[b]), m.body_ipos[b].copy()
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, m.body_iquat[b])
        R = R.reshape(3, 3)
        Ib = R @ np.diag(m.body_inertia[b]) @ R.T  # body inertia about its COM, body frame
        total = mb + mass
        c = (mb * cb + mass * r) / total

        def shift(mk: float, d: np.ndarray) -> np.ndarray:  # parallel-axis term
            return mk * (float(d @ d) * np.eye(3) - np.outer(d, d))

        inertia = Ib + shift(mb, cb - c) + 0.4 * mass * PAYLOAD_RADIUS_M**2 * np.eye(3) + shift(mass, r - c)
        w, V = np.linalg.eigh(inertia)
        if np.linalg.det(V) < 0:
            V[:, 0] = -V[:, 0]
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, V.flatten())
        m.body_mass[b] = total
        m.body_ipos[b] = c
        m.body_iquat[b] = quat
        m.body_inertia[b] = w
