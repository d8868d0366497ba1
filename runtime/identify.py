"""System identification of the twin from recorded runs (``tether identify``).

What is fitted, per joint: Coulomb friction ``fc`` (Nm, MuJoCo's frictionloss), viscous friction
``b`` (Nm s/rad, MuJoCo's joint damping: viscous friction and damping are one term, ``b dq``),
armature ``ia`` (kg m^2, reflected rotor inertia); for the arm: a payload (mass kg and centre of
mass, m, in the end-effector frame, a solid sphere as the twin models it) and the command latency
(whole ticks). The link inertias are the robot's (its URDF); what differs from them is the payload.

The model, per tick k of a recording (q, dq and the torque sent ``tau`` at the tick rate)::

    tau[k - L] = RNEA_rigid(q, dq, ddq) + Y_ee(q, dq, ddq) pi(m, c) + ia ddq + b dq + fc sign(dq)

evaluated at the middle of the tick (the torque is held over it): ``q, dq`` the mean of ticks k and
k+1 (a simulated arm's: half a physics step earlier, where its integrator evaluates the forces),
``ddq = (dq[k+1] - dq[k]) / dt``. ``RNEA_rigid`` is Pinocchio's inverse dynamics without
armature, ``Y_ee`` the columns of ``pinocchio.computeJointTorqueRegressor`` of the joint carrying
the end-effector, ``pi(m, c)`` the sphere's 10 inertial parameters at ``c``. Recordings over CAN
are quantised: q, dq and tau are first low-pass filtered with the same zero-phase Butterworth
filter (``scipy.signal.sosfiltfilt``). Equations of a joint moving slower than ``min_speed`` are
left out (there dry friction sticks and ``sign(dq)`` says nothing). For each latency 0..max the fit
is ``scipy.optimize.least_squares`` (bounded: every parameter >= 0 but the centre of mass); the
latency with the least residual is kept. Uncertainty: one standard deviation from the Jacobian at
the solution, ``sqrt(diag(s^2 (J^T J)^-1))``, ``s^2`` the residual variance (rows are treated as
independent, so it is a lower bound where the filter correlates them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pinocchio as pin
from scipy import linalg, optimize, signal

from tether.robots.errors import TetherError

from .mujoco_backend import PAYLOAD_RADIUS_M
from .twin_config import TwinConfig

if TYPE_CHECKING:
    from tether.robots import Robot

__all__ = ["IdentificationError", "Identification", "Run", "identify", "load_run", "replay_error"]

#: defaults: equations of slower joints are left out (rad/s); low-pass cutoff (Hz) of quantised runs
MIN_SPEED_RAD_S = 0.05
CUTOFF_HZ = 20.0
MAX_LATENCY_TICKS = 5
#: a fitted payload lighter than this (kg) is none (its centre of mass is not reported)
NO_PAYLOAD_KG = 0.01


class IdentificationError(TetherError, ValueError):
    """A recording identification cannot use (no torques, another robot, too short, ...)."""


@dataclass
class Run:
    """One recording's joint data at its tick rate: q (n, nq), dq (n, nv), tau sent (n, nv)."""

    path: str
    rate_hz: float
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    quantised: bool  # recorded over CAN (HIL or hardware): filtered before the fit
    physics_dt_s: float = 0.0  # a simulated arm's physics step (0: hardware, continuous time)


def load_run(path: str | Path, robot: Robot) -> Run:
    """A recording's q, dq and torque sent, or IdentificationError naming what is missing."""
    from .recording import read_recording

    p = Path(path)
    if not p.is_file():
        raise IdentificationError(f"{path}: no such file")
    try:
        data = read_recording(p)
    except (ValueError, OSError) as exc:
        raise IdentificationError(f"{path}: not a tether recording ({exc})") from None
    name = data.info.get("robot")
    if name != robot.name:
        raise IdentificationError(f"{path} is a recording of robot {name!r}, not {robot.name!r}")
    if data.joint_names != list(robot.joint_names):
        raise IdentificationError(f"{path}: its joints {data.joint_names} are not {robot.name}'s {robot.joint_names}")
    rate = data.info.get("rate_hz")
    if not isinstance(rate, int | float) or not rate > 0:
        raise IdentificationError(f"{path}: the recording has no control rate")
    cols: dict[str, np.ndarray] = {}
    ticks = None
    for quantity in ("q", "dq", "tau_safe"):
        series = [data.joint(j, quantity) for j in robot.joint_names]
        if any(len(s) == 0 for s in series):
            what = "torques sent (tau_safe)" if quantity == "tau_safe" else quantity
            raise IdentificationError(f"{path}: the recording has no {what}; identification needs q, dq and "
                                      "the torque sent at every tick")
        t = series[0].tick
        if ticks is None:
            ticks = t
        n = min(len(ticks), len(t))
        ticks = ticks[:n]
        cols[quantity] = np.stack([s.values[:n] for s in series], axis=1)
    n = min(len(v) for v in cols.values())
    if n < 50:
        raise IdentificationError(f"{path}: {n} ticks are too few to identify anything (record a few seconds of "
                                  "`--policy excite`)")
    q, dq, tau = (cols[k][:n] for k in ("q", "dq", "tau_safe"))
    # a run ends with a stop (brakes, zero torque): keep the ticks before the first stop only
    stops = [s.tick for s in data.stops]
    if stops:
        end = int(np.searchsorted(ticks[:n], min(stops)))
        if end >= 50:
            q, dq, tau = q[:end], dq[:end], tau[:end]
    if not (np.isfinite(q).all() and np.isfinite(dq).all() and np.isfinite(tau).all()):
        raise IdentificationError(f"{path}: the recording has non-finite q, dq or torque values")
    if not robot.positions_are_configuration:
        raise IdentificationError(f"{robot.name} has continuous joints; identification handles bounded joints only")
    physics_dt = data.info.get("physics_dt_s")
    physics_dt = float(physics_dt) if isinstance(physics_dt, int | float) and 0 < physics_dt < 1.0 / rate else 0.0
    return Run(str(path), float(rate), q, dq, tau, quantised=data.info.get("backend") == "can",
               physics_dt_s=physics_dt)


# ------------------------------------------------------------------------ the regression


def _payload_parameters(mass: float, com_joint: np.ndarray) -> np.ndarray:
    """Pinocchio's 10 dynamic parameters of a solid sphere of ``mass`` at ``com_joint`` (joint frame)."""
    inertia = pin.Inertia(mass, com_joint, 0.4 * mass * PAYLOAD_RADIUS_M**2 * np.eye(3))
    return inertia.toDynamicParameters()


class _Regression:
    """Every tick's regressor rows (latency-free), then per latency the stacked linear system
    ``Y_ee pi + [ia | b | fc] columns = tau[k - L] - RNEA_rigid``."""

    def __init__(self, robot: Robot, runs: Sequence[Run], min_speed: float, cutoff_hz: float) -> None:
        model = robot.model.copy()
        model.armature[:] = 0.0  # the fit's own armature column replaces it
        data = model.createData()
        ee_joint = robot.model.frames[robot.ee_frame_id].parentJoint
        self.ee_frame = robot.model.frames[robot.ee_frame_id].placement  # joint -> EE frame
        cols = slice(10 * (ee_joint - 1), 10 * ee_joint)
        self.nv = robot.nv
        self.runs: list[dict[str, np.ndarray]] = []
        for run in runs:
            q, dq, tau = run.q, run.dq, run.tau
            dt = 1.0 / run.rate_hz
            if run.quantised and cutoff_hz < 0.5 * run.rate_hz:
                sos = signal.butter(4, cutoff_hz, fs=run.rate_hz, output="sos")
                q, dq, tau = (signal.sosfiltfilt(sos, x, axis=0) for x in (q, dq, tau))
            qm, dqm = 0.5 * (q[:-1] + q[1:]), 0.5 * (dq[:-1] + dq[1:])
            # a simulated arm's semi-implicit Euler evaluates its forces half a physics step before
            # the tick's middle (at the positions before each step's update)
            qm = qm - 0.5 * run.physics_dt_s * dqm
            ddq = (dq[1:] - dq[:-1]) / dt
            Y = np.empty((len(qm), self.nv, 10))
            rigid = np.empty((len(qm), self.nv))
            for i in range(len(qm)):
                Y[i] = pin.computeJointTorqueRegressor(model, data, qm[i], dqm[i], ddq[i])[:, cols]
                rigid[i] = pin.rnea(model, data, qm[i], dqm[i], ddq[i])
            keep = np.abs(dqm) >= min_speed
            if run.quantised:
                # the filter smears a dry-friction step over ~1 / cutoff around each reversal, where
                # sign(dq) of the filtered speed is not the filtered friction: leave those ticks out
                half = int(math.ceil(run.rate_hz / cutoff_hz))
                flips = np.diff(np.signbit(dqm).astype(np.int8), axis=0) != 0
                near = np.zeros_like(keep)
                for shift in range(-half, half + 1):
                    lo_, hi_ = max(0, shift), min(len(flips), len(flips) + shift)
                    near[lo_:hi_] |= flips[lo_ - shift:hi_ - shift]
                keep &= ~near
            self.runs.append({"Y": Y, "rigid": rigid, "ddq": ddq, "dq": dqm, "tau": tau, "keep": keep})

    def system(self, latency: int) -> _Equations:
        nv = self.nv
        ys, bs, ddqs, dqs, joints = [], [], [], [], []
        for r in self.runs:
            k = np.arange(latency, len(r["dq"]))
            keep = r["keep"][k]
            ys.append(r["Y"][k][keep])
            bs.append((r["tau"][k - latency] - r["rigid"][k])[keep])
            ddqs.append(r["ddq"][k][keep])
            dqs.append(r["dq"][k][keep])
            joints.append(np.broadcast_to(np.arange(nv), keep.shape)[keep])
        joint = np.concatenate(joints)
        ddq, dq = np.concatenate(ddqs), np.concatenate(dqs)
        rows = len(joint)
        D = np.zeros((rows, 3 * nv))  # armature | viscous | Coulomb, one column per joint each
        r_ = np.arange(rows)
        D[r_, joint] = ddq
        D[r_, nv + joint] = dq
        D[r_, 2 * nv + joint] = np.sign(dq)
        return _Equations(np.concatenate(ys), D, np.concatenate(bs), np.bincount(joint, minlength=nv), self.ee_frame)


@dataclass
class _Equations:
    Y: np.ndarray  # (rows, 10): the EE joint's regressor columns, for the payload's parameters
    D: np.ndarray  # (rows, 3 nv): armature, viscous and Coulomb columns
    b: np.ndarray  # (rows,): torque applied less the rigid body's
    rows_per_joint: np.ndarray
    ee_frame: Any

    def theta(self, p: np.ndarray) -> np.ndarray:
        """(payload's 10 parameters, joint parameters) of the fit's vector p = [m, c_ee (3), joints]."""
        c_joint = self.ee_frame.act(np.asarray(p[1:4]))
        return np.concatenate([_payload_parameters(max(p[0], 0.0), c_joint), p[4:]])

    def residual(self, p: np.ndarray) -> np.ndarray:
        th = self.theta(p)
        return self.Y @ th[:10] + self.D @ th[10:] - self.b


@dataclass
class Identification:
    """A fit's result; :meth:`twin_config` is what ``--out`` writes, :meth:`summary` what ``--json`` prints."""

    robot: str
    rate_hz: float
    latency_ticks: int
    p: np.ndarray  # [m, c_ee (3), armature (nv), viscous (nv), Coulomb (nv)]
    std: np.ndarray
    rms_residual_nm: float
    residual_by_latency: dict[int, float]
    joint_names: list[str]
    rows: int

    def twin_config(self) -> TwinConfig:
        nv = len(self.joint_names)
        ia, b, fc = self.p[4:4 + nv], self.p[4 + nv:4 + 2 * nv], self.p[4 + 2 * nv:]
        joints = {j: {"armature": float(ia[i]), "damping": float(b[i]), "friction": float(fc[i])}
                  for i, j in enumerate(self.joint_names)}
        return TwinConfig(robot=self.robot, rate_hz=self.rate_hz, latency_ticks=self.latency_ticks,
                          payload_kg=float(self.p[0]), payload_com_m=tuple(float(c) for c in self.p[1:4]),
                          joints=joints)

    def summary(self) -> dict[str, Any]:
        nv = len(self.joint_names)

        def per_joint(offset: int) -> dict[str, dict[str, float]]:
            return {j: {"value": float(self.p[offset + i]), "std": float(self.std[offset + i])}
                    for i, j in enumerate(self.joint_names)}

        return {
            "robot": self.robot, "rate_hz": self.rate_hz, "equations": self.rows,
            "residual_rms_nm": self.rms_residual_nm,
            "residual_rms_nm_by_latency": {str(k): v for k, v in self.residual_by_latency.items()},
            "parameters": {
                "payload_kg": {"value": float(self.p[0]), "std": float(self.std[0])},
                "payload_com": {"value": self.p[1:4].tolist(), "std": self.std[1:4].tolist(), "frame": "end-effector",
                                "unit": "m"},
                "armature": per_joint(4), "damping": per_joint(4 + nv), "friction_coulomb": per_joint(4 + 2 * nv),
                "latency_ticks": {"value": self.latency_ticks, "std": 0.0},
            },
            "units": {"armature": "kg m^2", "damping": "Nm s/rad (viscous friction)", "friction_coulomb": "Nm",
                      "payload_kg": "kg", "latency_ticks": f"ticks of {self.rate_hz:g} Hz"},
        }


def identify(robot: Robot, runs: Sequence[Run], *, max_latency: int = MAX_LATENCY_TICKS,
             min_speed: float = MIN_SPEED_RAD_S, cutoff_hz: float = CUTOFF_HZ) -> Identification:
    """Fit the twin's joint friction, damping, armature, payload and latency to ``runs`` (module doc)."""
    if not runs:
        raise IdentificationError("no recording to identify from")
    rates = {r.rate_hz for r in runs}
    if len(rates) > 1:
        raise IdentificationError(f"the recordings have different rates {sorted(rates)}; identify runs of one rate")
    nv = robot.nv
    n_p = 4 + 3 * nv
    lo = np.concatenate([[0.0], [-1.0] * 3, np.zeros(3 * nv)])
    hi = np.concatenate([[np.inf], [1.0] * 3, np.full(3 * nv, np.inf)])
    regression = _Regression(robot, runs, min_speed, cutoff_hz)
    # the latency: the one whose linear fit (the payload's 10 parameters free) leaves the least residual
    by_latency: dict[int, float] = {}
    linear: dict[int, np.ndarray] = {}
    for latency in range(max_latency + 1):
        eq = regression.system(latency)
        if len(eq.b) < 10 * n_p or (eq.rows_per_joint < 3 * 3).any():
            slow = [robot.joint_names[i] for i in np.flatnonzero(eq.rows_per_joint < 9)]
            raise IdentificationError(f"too little motion to identify from ({len(eq.b)} equations"
                                      + (f"; {', '.join(slow)} barely move" if slow else "")
                                      + "): record `--policy excite` for a few seconds")
        A = np.hstack([eq.Y, eq.D])
        x, *_ = linalg.lstsq(A, eq.b, lapack_driver="gelsy")
        by_latency[latency] = float(np.sqrt(np.mean((A @ x - eq.b) ** 2)))
        linear[latency] = x
    latency = min(by_latency, key=by_latency.__getitem__)
    eq = regression.system(latency)
    # then the payload as the sphere the twin models (mass, centre of mass), bounded, from the linear fit
    x = linear[latency]
    m0 = max(float(x[0]), 1e-3)
    c0 = np.clip(eq.ee_frame.actInv(np.asarray(x[1:4]) / m0), -0.9, 0.9)
    p0 = np.clip(np.concatenate([[m0], c0, x[10:]]), lo + 1e-9, np.minimum(hi, 1e6))
    sol = optimize.least_squares(eq.residual, p0, bounds=(lo, hi), method="trf", x_scale="jac")
    rms = float(math.sqrt(np.mean(sol.fun**2)))
    J = sol.jac
    dof = max(len(sol.fun) - n_p, 1)
    s2 = float(sol.fun @ sol.fun) / dof
    cov = s2 * np.linalg.pinv(J.T @ J)
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    p = sol.x.copy()
    if p[0] < NO_PAYLOAD_KG:  # no payload: its centre of mass means nothing
        p[1:4], std[1:4] = 0.0, np.nan
    return Identification(robot=robot.name, rate_hz=runs[0].rate_hz, latency_ticks=latency, p=p, std=std,
                          rms_residual_nm=rms, residual_by_latency=by_latency, joint_names=list(robot.joint_names),
                          rows=len(eq.b))


# ------------------------------------------------------------------------ replay


def replay_error(robot: Robot, run: Run, twin_config: TwinConfig | None, window_s: float = 0.5,
                 physics_dt: float = 0.001) -> float:
    """RMS joint-position error (rad) of a twin replaying ``run``'s torques open loop.

    Every ``window_s`` the twin is put at the recorded state, then fed the recorded torques (shifted
    by the twin's latency) for the window; the error is against the recorded positions. ``None``:
    the robot's own twin, no payload, no latency.
    """
    from .mujoco_backend import MujocoTwin, Perturbations

    dt = 1.0 / run.rate_hz
    kwargs = twin_config.twin_kwargs(robot) if twin_config is not None else {}
    pert = twin_config.perturbations(run.rate_hz) if twin_config is not None else Perturbations()
    latency = pert.latency_ticks
    pert = Perturbations(payload_kg=pert.payload_kg, payload_com_m=pert.payload_com_m)  # latency applied here
    twin = MujocoTwin(robot, physics_dt=physics_dt, control_dt=dt, perturbations=pert, **kwargs)
    twin.start()
    window = max(1, round(window_s * run.rate_hz))
    errors = []
    for start in range(latency, len(run.q) - window - 1, window):
        twin.reset_state(run.q[start], run.dq[start])
        for k in range(start, start + window):
            twin.write(run.tau[k - latency])
            q, _ = twin.twin.state()
            errors.append(robot.joint_positions(q) - robot.joint_positions(run.q[k + 1]))
    twin.stop()
    if not errors:
        raise IdentificationError(f"{run.path}: too short to replay in windows of {window_s:g} s")
    return float(np.sqrt(np.mean(np.square(errors))))
