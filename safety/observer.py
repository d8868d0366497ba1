"""MomentumObserver: the generalized torque the model does not explain, from q, dq and the torque sent.

The layer's model says ``M(q) qdd + h(q, dq) = tau`` with ``h = C(q, dq) dq + g(q) + b dq +
f tanh(dq / v_f)`` (Pinocchio's bias terms, the joints' damping and friction). A real arm adds a
generalized disturbance ``d`` (Nm per joint: a payload, mass error, friction error, a contact)::

    M(q) qdd + h(q, dq) = tau + d

The generalized-momentum observer (De Luca and Mattone; Haddadin et al., "Robot collisions: a
survey on detection, isolation, and identification") estimates ``d`` without joint accelerations.
With p = M(q) dq and dM/dt = C + C^T::

    dp/dt = tau + d + C^T(q, dq) dq - g(q) - b dq - f tanh(dq / v_f)
    r(t)  = K_O (p(t) - p(0) - integral_0^t (tau + C^T dq - g - b dq - f tanh + r) ds)

so that dr/dt = K_O (d - r): r is d through a first-order low-pass of bandwidth K_O (rad/s).

Discrete form, for a torque held over each control period (zero-order hold), as the layer sends it:
over one period, exactly, p_k - p_{k-1} = M_avg (dq_k - dq_{k-1}) + (M_k - M_{k-1}) dq_avg, and
the integral of C^T dq is that of (dM/dt - C) dq, whose dM/dt dq part is (M_k - M_{k-1}) dq_avg
to second order. The momentum balance over the period is then::

    d_k = M_avg (dq_k - dq_{k-1}) / dt + (h_k + h_{k-1}) / 2 - tau_applied      (the period's mean d)
    r_k = r_{k-1} + alpha (d_k - r_{k-1}),   alpha = 1 - exp(-K_O dt)

(the exact discretisation of dr/dt = K_O (d - r)). It needs only M and h, which the layer computes
every tick anyway: no Coriolis matrix, no extra Pinocchio call. ``tau_applied`` is the torque that
acted over the period: one sent between ``latency_min_ticks`` and ``latency_ticks`` ticks before the
previous tick, or a mix of them (a command that lands within a period). Where the latency is known
only to that range, the period's torque is only known to lie, per joint, in ``[tau_lo, tau_hi]``
(the least and largest of those torques), so d_k is known to an interval::

    d_k in [base_k - tau_hi, base_k - tau_lo],   base_k = M_avg (dq_k - dq_{k-1}) / dt + (h_k + h_{k-1}) / 2

and the update uses the point of it nearest the estimate (the estimate moves only when no torque the
latency allows explains the period with it): a command that changes fast is not read as a disturbance
that flips sign each tick, which, planned with, would tighten every barrier by the torque's change.

``bound`` is how far d may be from ``d_hat`` while the estimate is in use, measured, not assumed.
On a disturbance changing at a steady rate, the estimate lags the period's mean by |d_k - r_k| and
the disturbance moves on by |r_k - r_{k-1}| per period; the estimate is used until the end of the
next period, 1.5 periods after the middle of the one it measured (plus the latency), so::

    bound_k = max(2 (|d_k - r_k| + (1.5 + latency_ticks) |r_k - r_{k-1}|), decay bound_{k-1}, floor,
                  min(spread_k, |r_k|))

twice the steady-rate figure (a disturbance that also curves), held and decaying over ten of the
observer's time constants, and never below ``bound_floor`` (the model's own discretisation).
``spread_k`` is how far the interval's farther end is from r_k (0 where the latency is known): d may
be anywhere in it, and the bound covers it up to |r_k|, so that [r_k - bound_k, r_k + bound_k]
always holds 0 and the barriers' interval ``[d_hat - bound - e, d_hat + bound + e]`` holds
``[-e, e]``: on an arm inside the declared envelope (``|d| <= e``) the guarantee never rests on an
estimate the latency leaves unsure, however fast the command changes.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

#: rows of the observer's per-joint array (parameters, then state): one array, one argument
(R_DAMPING, R_FRICTION, R_D_MAX, R_BOUND_FLOOR, R_FLOOR, R_HAT, R_BOUND, R_ENVELOPE, R_QDD, R_H_PREV, R_DQ_PREV,
 R_SCRATCH) = range(12)
#: entries of its scalar parameters
S_FRICTION_SPEED, S_ALPHA, S_DECAY, S_HORIZON, S_DT, S_MASS_ERROR, S_FRICTION_ERROR = range(7)


@njit(cache=True)
def observer_step(Mu, h, dq, sent, last, least, most, M_prev, rows, scalars, started):  # noqa: ANN001,ANN201
    """One discrete momentum-observer update in place (see the module doc). ``Mu``: M(q) with its
    upper triangle filled (Pinocchio's); ``h``: Pinocchio's C dq + g; ``sent``: a ring of the torques
    sent, the last at row ``last``: the period's torque lies, per joint, between the least and the
    largest of those sent ``least`` to ``most`` ticks before the last; ``M_prev`` and the rows
    R_H_PREV (h with damping and friction), R_DQ_PREV: the previous tick's, rewritten; R_HAT: the
    estimate, |.| at most R_D_MAX; R_BOUND: its error bound, at least R_BOUND_FLOOR. ``started``
    False: only the previous-tick terms are stored.

    Also the model's own envelope at this state (R_ENVELOPE, Nm): mass_error x (|h| + |M| |qdd|,
    qdd the period's measured acceleration, in R_QDD) + friction_error x (b |dq| + f) + R_FLOOR.
    Returns max_i |estimate_i| / envelope_i."""
    n = h.shape[0]
    damping, friction, d_max, bound_floor, floor = rows[R_DAMPING], rows[R_FRICTION], rows[R_D_MAX], \
        rows[R_BOUND_FLOOR], rows[R_FLOOR]
    r, bound, envelope, qdd, h_prev, dq_prev, h_full = rows[R_HAT], rows[R_BOUND], rows[R_ENVELOPE], rows[R_QDD], \
        rows[R_H_PREV], rows[R_DQ_PREV], rows[R_SCRATCH]
    friction_speed, alpha, decay, horizon, dt = scalars[S_FRICTION_SPEED], scalars[S_ALPHA], scalars[S_DECAY], \
        scalars[S_HORIZON], scalars[S_DT]
    mass_error, friction_error = scalars[S_MASS_ERROR], scalars[S_FRICTION_ERROR]
    for i in range(n):
        h_full[i] = h[i] + damping[i] * dq[i] + friction[i] * math.tanh(dq[i] / friction_speed)
        qdd[i] = (dq[i] - dq_prev[i]) / dt if started else 0.0
    share = 0.0
    n_sent = sent.shape[0]
    for i in range(n):
        s = 0.0
        a = 0.0
        for k in range(n):
            m_now = Mu[i, k] if k >= i else Mu[k, i]
            s += 0.5 * (m_now + M_prev[i, k]) * qdd[k]
            a += abs(m_now) * abs(qdd[k])
        if started:
            tau_lo = tau_hi = sent[(last - least) % n_sent, i]
            for back in range(least + 1, most + 1):
                tau = sent[(last - back) % n_sent, i]
                tau_lo = min(tau_lo, tau)
                tau_hi = max(tau_hi, tau)
            base = s + 0.5 * (h_full[i] + h_prev[i])
            d_k = min(max(r[i], base - tau_hi), base - tau_lo)  # the nearest consistent value
            r_new = min(max(r[i] + alpha * (d_k - r[i]), -d_max[i]), d_max[i])
            step = r_new - r[i]
            r[i] = r_new
            # the period's d may be anywhere in its interval; covering that spread only up to |r| keeps
            # [r - bound, r + bound] around 0, so the envelope's own bound still holds the true d
            spread = max(abs(base - tau_hi - r_new), abs(base - tau_lo - r_new))
            bound[i] = max(2.0 * (abs(d_k - r_new) + horizon * abs(step)), decay * bound[i], bound_floor[i],
                           min(spread, abs(r_new)))
        envelope[i] = (mass_error * (abs(h[i]) + a) + friction_error * (damping[i] * abs(dq[i]) + friction[i])
                       + floor[i])
        share = max(share, abs(r[i]) / max(envelope[i], 1e-12))
    for i in range(n):
        for k in range(n):
            M_prev[i, k] = Mu[i, k] if k >= i else Mu[k, i]
        h_prev[i] = h_full[i]
        dq_prev[i] = dq[i]
    return share


class MomentumObserver:
    """Estimates the generalized disturbance ``d_hat`` (Nm per joint) the model does not explain.

    Args:
        nv: joints.
        dt: control period (s).
        bandwidth_hz: the estimate's bandwidth, K_O / (2 pi): higher follows faster and passes
            more sensor noise.
        damping, friction: the joints' viscous damping (Nm s/rad) and dry friction (Nm) of the model.
        friction_speed: rad/s over which dry friction builds up (tanh), as the layer's model.
        latency_ticks: ticks between a torque being sent and it acting (the torque of a period is
            the one sent that many ticks before its start): the largest, where it is a range.
        latency_min_ticks: the least (default: ``latency_ticks``, a latency known exactly); below it, the
            period's torque may be any of (or between) those sent ``latency_min_ticks`` to
            ``latency_ticks`` ticks before its start (see the module doc).
        d_max: Nm per joint, the largest estimate (a reading's glitch, differentiated, must not
            become a disturbance larger than the actuators could ever counter); None: no limit.
        mass_error, friction_error, floor: the model's envelope (see :func:`observer_step`) that
            :meth:`update` measures the estimate against (fractions, and Nm per joint).
        bound_floor: Nm per joint, the least ``bound``.

    Feed it once per tick with :meth:`update`: the measured state's M (upper triangle filled) and
    h = C dq + g from Pinocchio, dq, and the torque sent at the previous tick; ``d_hat`` and
    ``bound`` are then valid for that state. :meth:`reset` when the plant does not follow the model
    plus a smooth disturbance (brakes engaged, power off, a tick without a state).
    """

    def __init__(self, nv: int, dt: float, bandwidth_hz: float, damping: np.ndarray, friction: np.ndarray,
                 friction_speed: float, latency_ticks: int = 0, d_max: np.ndarray | None = None,
                 latency_min_ticks: int | None = None,
                 mass_error: float = 0.25, friction_error: float = 1.0, floor: np.ndarray | None = None,
                 bound_floor: np.ndarray | None = None) -> None:
        if not (math.isfinite(bandwidth_hz) and bandwidth_hz > 0):
            raise ValueError(f"observer bandwidth must be > 0 Hz, got {bandwidth_hz!r}")
        if not (isinstance(latency_ticks, int) and latency_ticks >= 0):
            raise ValueError(f"latency_ticks must be an integer >= 0, got {latency_ticks!r}")
        if latency_min_ticks is None:
            latency_min_ticks = latency_ticks
        if not (isinstance(latency_min_ticks, int) and 0 <= latency_min_ticks <= latency_ticks):
            raise ValueError(f"latency_min_ticks must be an integer in 0..{latency_ticks}, got {latency_min_ticks!r}")
        self.latency_min_ticks = latency_min_ticks
        self.nv, self.dt, self.bandwidth_hz = nv, float(dt), float(bandwidth_hz)
        gain = 2.0 * math.pi * self.bandwidth_hz  # K_O, 1/s
        self.latency_ticks = latency_ticks
        self._rows = rows = np.zeros((R_SCRATCH + 1, nv))
        rows[R_DAMPING], rows[R_FRICTION] = damping, friction
        rows[R_D_MAX] = np.inf if d_max is None else d_max
        rows[R_BOUND_FLOOR] = 0.0 if bound_floor is None else bound_floor
        rows[R_FLOOR] = 0.0 if floor is None else floor
        self._scalars = np.zeros(7)
        self._scalars[[S_FRICTION_SPEED, S_ALPHA, S_DECAY, S_HORIZON, S_DT, S_MASS_ERROR, S_FRICTION_ERROR]] = (
            friction_speed, 1.0 - math.exp(-gain * self.dt),
            math.exp(-gain * self.dt / 10.0),  # the bound's peak, held over ten time constants
            1.5 + latency_ticks,  # periods from the middle of the one measured to the end of the one it is used in
            self.dt, mass_error, friction_error)
        self.d_hat = rows[R_HAT]  # Nm, the estimate (a view: rewritten in place)
        self.bound = rows[R_BOUND]  # Nm, |d - d_hat| while it is in use
        self.envelope = rows[R_ENVELOPE]  # Nm, the model's envelope at the last update
        self.qdd = rows[R_QDD]  # rad/s^2, the last period's measured acceleration
        self._M_prev = np.zeros((nv, nv))
        self._sent = np.zeros((latency_ticks + 1, nv))  # a ring of the torques sent, the last at _last
        self._last, self._count = -1, 0
        self.started = False

    def reset(self) -> None:
        """Forget the estimate and the history: the next update starts it again from zero."""
        self.d_hat[:] = 0.0
        self.bound[:] = 0.0
        self._last, self._count = -1, 0
        self.started = False

    def update(self, M_upper: np.ndarray, h: np.ndarray, dq: np.ndarray, tau_sent: np.ndarray | None) -> float:
        """Update the estimate at the state whose M (upper triangle filled), h = C dq + g and dq are
        given; ``tau_sent``: the torque sent at the previous tick (None at the first). Returns the
        estimate's largest share of ``envelope``."""
        sent = self._sent
        if self.started and tau_sent is not None:
            self._last = (self._last + 1) % sent.shape[0]
            sent[self._last] = tau_sent
            self._count += 1
        share = observer_step(M_upper, h, dq, sent, self._last, self.latency_min_ticks, self.latency_ticks,
                              self._M_prev, self._rows, self._scalars, self._count >= sent.shape[0])
        self.started = True
        return share
