"""The baseline of `tether bench safety`: a direct Python CBF-QP, as one would first write it.

The safety layer's speed goal is stated against "a direct Python CBF-QP prototype looping over
Panda's 44 pairs". This is that prototype, so
that the benchmark can time it on the same states in the same run and report the ratio, which the
machine's speed swings (1.5-2x within minutes) do not move the way they move absolute figures.

Per tick, in plain NumPy and Pinocchio calls, with nothing cached between ticks:

- dynamics: ``M``, ``h`` and the joint Jacobians (``computeAllTerms``), ``M^-1`` (``np.linalg.inv``),
  the Jacobians' time variation; ``qdd = M^-1 (tau - h)``;
- per joint, exponential CBFs of relative degree 2 on the position (``b = q - q_min``,
  ``b'' + k1 b' + k0 b >= 0``, and the same for ``q_max``) and of relative degree 1 on the velocity
  (``v_max - |dq|``), each a row ``a^T tau <= c``;
- every checked pair: ``computeDistance``; closer than the influence distance, the closest points'
  Jacobians (joint Jacobian shifted to the point), ``d' = n^T (J_b - J_a) dq`` and
  ``d'' = n^T (J_b - J_a) qdd + n^T (dJ_b - dJ_a) dq``, and the ECBF ``d'' + k1 d' + k0 (d - d_min) >= 0``;
- the box ``|tau| <= tau_max`` and the rate ``|tau - tau_prev| <= rate_max dt``;
- the QP ``min |tau - tau_cmd|^2`` over these rows, with ``daqp.solve``.

It is a baseline for timing, not a safety layer: its gains are textbook ones, it has no braking
plan, no stop controller and no guarantee (tether's layer is what the fuzz tests check).
"""

from __future__ import annotations

import daqp
import numpy as np
import pinocchio as pin

from tether.robots import Robot


class DirectCbfQp:
    """``filter(q, dq, tau_cmd) -> tau``: the direct CBF-QP of the module docstring."""

    def __init__(self, robot: Robot, dt: float, d_min: float = 0.01, d_influence: float = 0.1,
                 rate_max: float | np.ndarray | None = None, k_position: tuple[float, float] = (400.0, 40.0),
                 k_velocity: float = 40.0, k_distance: tuple[float, float] = (400.0, 40.0)) -> None:
        self.robot, self.dt = robot, float(dt)
        self.model = robot.model
        self.data = self.model.createData()
        self.gm = robot.collision.geometry_model
        self.gd = pin.GeometryData(self.gm)
        self.pairs = list(robot.collision.pairs)
        lim = robot.limits
        self.q_min, self.q_max = np.asarray(lim.q_min, float), np.asarray(lim.q_max, float)
        self.v_max, self.tau_max = np.asarray(lim.v_max, float), np.asarray(lim.tau_max, float)
        self.rate_max = 100.0 * self.tau_max if rate_max is None else np.broadcast_to(rate_max, self.tau_max.shape)
        self.d_min, self.d_influence = float(d_min), float(d_influence)
        self.k_position, self.k_velocity, self.k_distance = k_position, float(k_velocity), k_distance
        self.tau_prev: np.ndarray | None = None

    def _point_jacobian(self, joint: int, point: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linear Jacobian and its time variation of a point fixed to ``joint``'s body (world frame)."""
        m, d, rf = self.model, self.data, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        J = pin.getJointJacobian(m, d, joint, rf)
        dJ = pin.getJointJacobianTimeVariation(m, d, joint, rf)
        r = pin.skew(point - d.oMi[joint].translation)
        return J[:3] - r @ J[3:], dJ[:3] - r @ dJ[3:]

    def filter(self, q: np.ndarray, dq: np.ndarray, tau_cmd: np.ndarray) -> np.ndarray:
        m, d = self.model, self.data
        nv = m.nv
        pin.computeAllTerms(m, d, q, dq)
        pin.computeJointJacobiansTimeVariation(m, d, q, dq)
        Minv = np.linalg.inv(d.M)
        h = d.nle.copy()
        qdd_free = -Minv @ h  # qdd = Minv tau + qdd_free
        rows_a, rows_c = [], []  # a^T tau <= c
        pos = self.robot.joint_positions(q)
        k0, k1 = self.k_position
        for i in range(nv):
            e = Minv[i]
            # lower position limit: qdd_i + k1 dq_i + k0 (q_i - q_min_i) >= 0
            rows_a.append(-e)
            rows_c.append(qdd_free[i] + k1 * dq[i] + k0 * (pos[i] - self.q_min[i]))
            # upper: -qdd_i - k1 dq_i + k0 (q_max_i - q_i) >= 0
            rows_a.append(e)
            rows_c.append(-qdd_free[i] - k1 * dq[i] + k0 * (self.q_max[i] - pos[i]))
            # velocity: qdd_i <= k (v_max - dq_i), -qdd_i <= k (v_max + dq_i)
            rows_a.append(e)
            rows_c.append(self.k_velocity * (self.v_max[i] - dq[i]) - qdd_free[i])
            rows_a.append(-e)
            rows_c.append(self.k_velocity * (self.v_max[i] + dq[i]) + qdd_free[i])
        pin.updateGeometryPlacements(m, d, self.gm, self.gd)
        kd0, kd1 = self.k_distance
        for k, p in enumerate(self.pairs):
            pin.computeDistance(self.gm, self.gd, k)
            res = self.gd.distanceResults[k]
            dist = res.min_distance
            if dist >= self.d_influence:
                continue
            pa, pb = np.array(res.getNearestPoint1()), np.array(res.getNearestPoint2())
            n = pb - pa
            norm = np.linalg.norm(n)
            n = n / norm if norm > 1e-9 else np.array(res.normal)
            Ja, dJa = self._point_jacobian(p.joint_a, pa)
            Jb, dJb = self._point_jacobian(p.joint_b, pb)
            Jd = n @ (Jb - Ja)
            c = n @ (dJb - dJa) @ dq
            # Jd qdd + c + k1 Jd dq + k0 (d - d_min) >= 0, qdd = Minv tau + qdd_free
            rows_a.append(-(Jd @ Minv))
            rows_c.append(Jd @ qdd_free + c + kd1 * (Jd @ dq) + kd0 * (dist - self.d_min))
        lo, hi = -self.tau_max, self.tau_max.copy()
        if self.tau_prev is not None:
            step = self.rate_max * self.dt
            lo, hi = np.maximum(lo, self.tau_prev - step), np.minimum(hi, self.tau_prev + step)
        A = np.array(rows_a)
        bu = np.concatenate([hi, np.array(rows_c)])
        bl = np.concatenate([lo, np.full(len(rows_c), -1e30)])
        H = np.eye(nv)
        f = -np.asarray(tau_cmd, dtype=float)
        x, _fval, exitflag, _info = daqp.solve(H, f, A, bu, bl, np.zeros(len(bu), dtype=np.int32))
        tau = np.clip(x, lo, hi) if exitflag == 1 else np.clip(tau_cmd, lo, hi)
        self.tau_prev = tau
        return tau
