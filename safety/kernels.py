"""The safety layer's arithmetic, compiled with numba (one Python call per step of the tick).

Each function works on small arrays (one entry per joint, or per collision pair) with plain loops,
so that it reads like the formulas in :mod:`tether.safety.constraints`: in NumPy each of the
tick's hundred-odd operations on 7-element arrays would cost a call of its own. Compiled code is
cached on disk (numba ``cache=True``), so only the first run compiles.
"""

from __future__ import annotations

import ctypes
import math
from ctypes import c_double, c_int, c_uint64

import numpy as np
from numba import njit, types

# ---------------------------------------------------------------------------- barrier scalars


@njit(cache=True)
def past_curve_bound(D: float, v: float, a: float, a_all: float = math.inf, band: float = 0.0) -> float:
    """Bound for a state already past the braking curve (the planned ``a`` no longer suffices):
    the deceleration that stops exactly at the boundary, ``v^2 / (2 D)``, at least ``a``. ``band``
    (m or rad) is how far a reading may be off (quantisation, noise): a reading that far past the
    boundary may still be inside, so D counts from ``-band``; and the bound asks no more than
    ``a_all`` (all the braking the limits give): a row no torque can meet would only make the
    least-miss QP trade other joints' rows for it. Where no torque achieves it, the QP's miss
    reports the state infeasible and the stop controller brakes."""
    vp = v if v > 0.0 else 0.0
    return -min(max(vp * vp / (2.0 * max(D + band, 1e-6)), a), max(a_all, a))


@njit(cache=True)
def stopping_deceleration(D: float, v: float, pre: float = 0.0, band: float = 0.0) -> float:
    """The constant deceleration (rad/s^2, m/s^2) that stops an approach at speed ``v`` within the
    distance ``D`` (the reading up to ``band`` off; the latency ``pre`` (s) travelled at v first)."""
    vp = v if v > 0.0 else 0.0
    return vp * vp / (2.0 * max(D - pre * vp + band, 1e-6))


@njit(cache=True)
def stopping_margin(D: float, v: float, u: float, a: float, j: float, T: float, pre: float = 0.0,
                    u_pre: float = 0.0, held: bool = True) -> float:
    """F(u): distance left after one tick at acceleration u toward the boundary and the plan from
    there: ramp the acceleration from u down to -a at jerk j (in t_r = (u + a) / j), then brake at
    a. The excursion is the farthest point reached: where the velocity falls to zero (during the
    ramp, or in the braking phase after it). F is decreasing in u.

    ``pre`` (s): the command latency; for that long before the tick at u, the acceleration already
    sent (``u_pre``) or u, whichever is larger, is held (sample-and-hold: a command acts for the
    latency plus one whole period, not from the instant it is computed). ``held``: toward the
    boundary, the position moves by at most the period at the end speed (a heavily damped joint
    reaches that speed at once); False: as a constant acceleration moves it (continuous time)."""
    if pre > 0.0:
        w = max(u, u_pre)
        D = D - pre * v - (pre * pre * w if w > 0.0 and held else 0.5 * pre * pre * w)
        v = v + pre * w
    u_r = max(u, -a)
    t_r = (u_r + a) / j
    v_n = v + T * u
    D_n = D - T * v - (T * T * u if u > 0.0 and held else 0.5 * T * T * u)
    # velocity during the ramp: v_n + u_r t - j t^2 / 2; it rises until t = u_r / j, then falls
    if v_n <= 0.0 and u_r <= 0.0:
        return D_n  # moving away and decelerating toward it: never comes closer
    disc = u_r * u_r + 2.0 * j * v_n
    if disc < 0.0:
        return D_n  # never moves toward the boundary again
    t0 = (u_r + math.sqrt(disc)) / j  # when it is back to zero for good
    if t0 <= t_r:
        x = v_n * t0 + 0.5 * u_r * t0 * t0 - j * t0 * t0 * t0 / 6.0
        return D_n - max(x, 0.0)
    x1 = v_n * t_r + 0.5 * u_r * t_r * t_r - j * t_r * t_r * t_r / 6.0
    v1 = v_n + u_r * t_r - 0.5 * j * t_r * t_r
    return D_n - max(x1 + v1 * v1 / (2.0 * a), 0.0)


@njit(cache=True)
def _fixed_start_bound(D: float, v: float, u_r: float, a: float, j: float, T: float) -> float:
    """A first guess of the bound: the largest u with F(u) = 0 when the plan's ramp starts from the
    fixed value u_r and ends moving (a quadratic). With w = v_n + e, e = (u_r - a) t_r / 2:
    w^2 + 2 a beta w - 2 a C <= 0, beta = T/2 + t_r, C = D - T v / 2 + beta e - (2 u_r - a) t_r^2 / 6."""
    u_r = max(u_r, -a)
    t_r = (u_r + a) / j
    e = 0.5 * (u_r - a) * t_r
    beta = 0.5 * T + t_r
    C = D - 0.5 * T * v + beta * e - (2.0 * u_r - a) * t_r * t_r / 6.0
    disc = (a * beta) ** 2 + 2.0 * a * C
    if disc < 0.0:
        return -a
    return (-a * beta + math.sqrt(disc) - e - v) / T


@njit(cache=True)
def approach_bound(D: float, v: float, u_now: float, a: float, j: float, T: float, jump: float, pre: float = 0.0,
                   a_all: float = math.inf, band: float = 0.0, held: bool = True) -> float:
    """Largest acceleration toward a boundary this tick that keeps the next state safe
    (:func:`stopping_margin` >= 0), among those the rate box can reach (<= u_now + jump).

    D distance (> 0 inside), v approach speed, u_now current acceleration toward it, a planned
    braking deceleration, j planned jerk, T control period, jump the most the acceleration can
    change in one tick, pre the command latency (s; u_now is held meanwhile) and ``held`` (see
    :func:`stopping_margin`). Every value returned is checked with F: the bound is the largest
    reachable acceleration if that is safe; else bracketed between -a (safe, if the state is
    viable) and it, starting from the closed-form guess and tightened by false position and
    bisection. A state where even -a is unsafe is past the braking curve (:func:`past_curve_bound`,
    with ``a_all`` and ``band``).
    """
    u_top = u_now + jump
    if stopping_margin(D, v, u_top, a, j, T, pre, u_now, held) >= 0.0:
        return u_top
    if stopping_margin(D, v, -a, a, j, T, pre, u_now, held) < 0.0:
        return min(-a, past_curve_bound(D - pre * max(v, 0.0), v, a, a_all, band))
    lo, hi = -a, u_top
    f_lo = stopping_margin(D, v, lo, a, j, T, pre, u_now, held)
    f_hi = stopping_margin(D, v, hi, a, j, T, pre, u_now, held)
    guess = _fixed_start_bound(D - pre * v, v, u_top, a, j, T + pre)
    if lo < guess < hi:
        fg = stopping_margin(D, v, guess, a, j, T, pre, u_now, held)
        if fg >= 0.0:
            lo, f_lo = guess, fg
        else:
            hi, f_hi = guess, fg
    for it in range(6):
        # false position, alternating with bisection (which guards against one-sided convergence)
        uc = lo + f_lo * (hi - lo) / (f_lo - f_hi) if it % 2 == 0 and f_lo > f_hi else 0.5 * (lo + hi)
        fc = stopping_margin(D, v, uc, a, j, T, pre, u_now, held)
        if fc >= 0.0:
            lo, f_lo = uc, fc
        else:
            hi, f_hi = uc, fc
    return lo


@njit(cache=True)
def velocity_bound(room: float, j: float, T: float, pre: float = 0.0, u_pre: float = -math.inf) -> float:
    """Largest acceleration that a velocity ``room = v_max - v`` below its limit allows: the
    acceleration must ramp down to zero at jerk j before the limit, so after one tick
    ``room - T u >= u^2 / (2 j)``: u <= -j T + sqrt((j T)^2 + 2 j room). Above the limit: come back.

    ``pre`` (s): the command latency, during which max(u, ``u_pre``) (the acceleration already sent)
    is held first: for u >= u_pre the same bound over T + pre, else over T from the room u_pre
    leaves after the latency."""
    if pre > 0.0:
        b = _velocity_bound_held(room, j, T + pre)
        if b >= u_pre:
            return b
        return _velocity_bound_held(room - pre * u_pre, j, T)
    return _velocity_bound_held(room, j, T)


@njit(cache=True)
def _velocity_bound_held(room: float, j: float, T: float) -> float:
    """:func:`velocity_bound` for an acceleration held for T (s)."""
    if room < 0.0:
        return room / T
    jT = j * T
    return -jT + math.sqrt(jT * jT + 2.0 * j * room)


@njit(cache=True)
def path_stop_scale(dq, jerk, T):  # noqa: ANN001,ANN201
    """lambda for a path-preserving stop qdd = -lambda dq: the largest value for which every joint's
    deceleration lambda |dq_i| stays within its jerk-limited profile :func:`velocity_bound` toward
    zero velocity (0 when at rest)."""
    lam = math.inf
    for i in range(dq.shape[0]):
        v = abs(dq[i])
        if v > 1e-9:
            lam = min(lam, velocity_bound(v, jerk[i], T) / v)
    return 0.0 if lam == math.inf else lam


# ---------------------------------------------------------------------------- the joint constraints' bounds


@njit(cache=True)
def tighten_box(new_lo, new_hi, lo, hi, lo_id, hi_id, base):  # noqa: ANN001,ANN201
    """Intersect the torque box [lo, hi] with [new_lo, new_hi] in place; where a side gets tighter,
    its name id becomes ``base + 2 i`` (lower) or ``base + 2 i + 1`` (upper). A tie keeps the
    earlier constraint's name."""
    for i in range(lo.shape[0]):
        if new_lo[i] > lo[i]:
            lo[i] = new_lo[i]
            lo_id[i] = base + 2 * i
        if new_hi[i] < hi[i]:
            hi[i] = new_hi[i]
            hi_id[i] = base + 2 * i + 1


@njit(cache=True)
def tighten_rate_box(tau_prev, rate_max, T, lo, hi, lo_id, hi_id, base):  # noqa: ANN001,ANN201
    """The torque-rate box |tau - tau_prev| <= rate_max T, intersected as :func:`tighten_box` does."""
    for i in range(lo.shape[0]):
        step = rate_max[i] * T
        if tau_prev[i] - step > lo[i]:
            lo[i] = tau_prev[i] - step
            lo_id[i] = base + 2 * i
        if tau_prev[i] + step < hi[i]:
            hi[i] = tau_prev[i] + step
            hi_id[i] = base + 2 * i + 1


@njit(cache=True)
def toward_limit(b, free, gain, side):  # noqa: ANN001,ANN201
    """An acceleration bound ``b`` (rad/s^2; ``side`` +1 an upper bound, -1 a lower one) made to hold
    where a torque's acceleration, qdd - free, may be up to ``gain`` x the model's (an arm lighter
    than its model, see :func:`dynamics_terms`): a bound that lets the joint speed up toward its
    limit from ``free`` shrinks toward ``free``; one that asks for braking stays as planned."""
    if (b - free) * side > 0.0:
        return free + (b - free) / gain
    return b


@njit(cache=True)
def tighten_position(positions, dq, qdd_prev, q_min, q_max, a, jerk, frac, jump, T, unknown, free, gain, box, qlo,
                     qhi, qlo_id, qhi_id, base, tolerance, pre=0.0, band=0.0, braking_fraction=1.0,
                     held=True):  # noqa: ANN001,ANN201
    """The position barrier's bounds on qdd (rad/s^2), intersected with [qlo, qhi] in place as
    :func:`tighten_box` does: each boundary approached with :func:`approach_bound` at braking
    ``a / frac`` and jerk ``jerk / frac`` (the command held for the latency ``pre`` (s) and one
    period), then tightened by ``unknown`` (the acceleration the model cannot predict), but never
    beyond ``a / braking_fraction`` (what every joint gets at once: a row no torque meets helps no
    one) -- unless the joint needs more to stop at the boundary (:func:`stopping_deceleration`; the
    braking planned where a stop starts shrinks on the way when gravity takes the torque), which the
    row then asks, up to what this joint's own torque box gives (``box``: sum_k |M^-1_ik| tau_max_k,
    from ``free``) -- and held for a torque's acceleration up to ``gain`` x the model's (:func:`toward_limit`,
    ``free`` the acceleration at zero torque). ``band``: how far a reading may be off (see
    :func:`past_curve_bound`). Returns the first joint beyond a limit by more than ``tolerance`` (-1: none)."""
    outside = -1
    for i in range(positions.shape[0]):
        a_i = a[i] / frac
        j_i = jerk[i] / frac
        a_every = a[i] / braking_fraction
        # the rate box's reach (jump) is no safety bound: only what lies below it is tightened
        reach = jump[i] + unknown[i]
        if math.isfinite(q_max[i]):
            a_all = max(min(box[i] - free[i], stopping_deceleration(q_max[i] - positions[i], dq[i], pre, band)),
                        a_every)
            b = approach_bound(q_max[i] - positions[i], dq[i], qdd_prev[i], a_i, j_i, T, reach, pre, a_all,
                               band, held) - unknown[i]
            b = max(toward_limit(b, free[i], gain[i], 1.0), -a_all)
            if b < qhi[i]:
                qhi[i] = b
                qhi_id[i] = base + 2 * i + 1
        if math.isfinite(q_min[i]):
            a_all = max(min(box[i] + free[i], stopping_deceleration(positions[i] - q_min[i], -dq[i], pre, band)),
                        a_every)
            b = -approach_bound(positions[i] - q_min[i], -dq[i], -qdd_prev[i], a_i, j_i, T, reach, pre, a_all,
                                band, held) + unknown[i]
            b = min(toward_limit(b, free[i], gain[i], -1.0), a_all)
            if b > qlo[i]:
                qlo[i] = b
                qlo_id[i] = base + 2 * i
        if outside < 0 and (positions[i] > q_max[i] + tolerance or positions[i] < q_min[i] - tolerance):
            outside = i
    return outside


@njit(cache=True)
def tighten_velocity(dq, v_plan, v_max, jerk, frac, T, unknown, free, gain, qlo, qhi, qlo_id, qhi_id, base,
                     tolerance, qdd_prev, pre=0.0, band=0.0):  # noqa: ANN001,ANN201
    """The velocity barrier's bounds on qdd (:func:`velocity_bound` toward ``v_plan`` at jerk
    ``jerk / frac``, the command held for the latency ``pre`` (s) and one period after the
    acceleration already sent, ``qdd_prev``; the reading up to ``band`` rad/s off), intersected and
    held for the inertia error (``free``, ``gain``) as :func:`tighten_position` does. Returns the
    first joint faster than ``v_max (1 + tolerance)`` (-1: none)."""
    outside = -1
    for i in range(dq.shape[0]):
        j_i = jerk[i] / frac
        b = toward_limit(velocity_bound(v_plan[i] - band - dq[i], j_i, T, pre, qdd_prev[i]) - unknown[i], free[i],
                         gain[i], 1.0)
        if b < qhi[i]:
            qhi[i] = b
            qhi_id[i] = base + 2 * i + 1
        b = toward_limit(-velocity_bound(v_plan[i] - band + dq[i], j_i, T, pre, -qdd_prev[i]) + unknown[i],
                         free[i], gain[i], -1.0)
        if b > qlo[i]:
            qlo[i] = b
            qlo_id[i] = base + 2 * i
        if outside < 0 and abs(dq[i]) > v_max[i] * (1.0 + tolerance):
            outside = i
    return outside


# ---------------------------------------------------------------------------- dynamics of one tick


@njit(cache=True)
def spd_inverse(M, out):  # noqa: ANN001,ANN201
    """``out = M^-1`` for a symmetric positive definite M, by its Cholesky factor M = L L^T
    (M^-1 = L^-T L^-1). False (out undefined) when M is not positive definite."""
    n = M.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        d = M[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False
        L[j, j] = math.sqrt(d)
        for i in range(j + 1, n):
            t = M[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    Li = np.zeros((n, n))  # L^-1, lower triangular
    for i in range(n):
        Li[i, i] = 1.0 / L[i, i]
        for j in range(i):
            t = 0.0
            for k in range(j, i):
                t -= L[i, k] * Li[k, j]
            Li[i, j] = t / L[i, i]
    for i in range(n):
        for j in range(i, n):
            t = 0.0
            for k in range(j, n):
                t += Li[k, i] * Li[k, j]
            out[i, j] = t
            out[j, i] = t
    return True


@njit(cache=True)
def braking_parameters(M, Minv, g, tau_max, rate_max, frac, dt, a_cap):  # noqa: ANN001,ANN201
    """Planned braking deceleration a, planned jerk j and the one-tick acceleration jump.

    a and j are chosen so that EVERY joint can brake (ramp its acceleration) at once, whatever the
    signs: any qdd in [-a, a] needs |M qdd + g| <= |M| a + |g| <= tau_max, any jerk in [-j, j]
    needs |M| j <= rate_max. Each is a nominal per-joint value (the joint alone: margin / M_ii)
    scaled by the largest factor that fits, times ``frac`` (headroom for Coriolis, model error and
    the state changing while braking). jump = dt |M^-1| rate_max bounds how much qdd can change
    in one tick within the rate box. a_cap <= 0: no cap.
    """
    n = g.shape[0]
    a = np.empty(n)
    jerk = np.empty(n)
    jump = np.empty(n)
    alpha = math.inf
    beta = math.inf
    for i in range(n):
        a[i] = max(tau_max[i] - abs(g[i]), 0.0) / M[i, i]
        jerk[i] = rate_max[i] / M[i, i]
    for i in range(n):
        need_a = 0.0
        need_j = 0.0
        s = 0.0
        for k in range(n):
            m = abs(M[i, k])
            need_a += m * a[k]
            need_j += m * jerk[k]
            s += abs(Minv[i, k]) * rate_max[k]
        margin = max(tau_max[i] - abs(g[i]), 0.0)
        alpha = min(alpha, margin / max(need_a, 1e-12))
        beta = min(beta, rate_max[i] / max(need_j, 1e-12))
        jump[i] = dt * s
    _fill_slack(M, a, alpha, tau_max, g, True)
    _fill_slack(M, jerk, beta, rate_max, g, False)
    for i in range(n):
        a[i] = frac * a[i]
        if a_cap > 0.0:
            a[i] = min(a[i], a_cap)
        a[i] = max(a[i], 1e-3)
        jerk[i] = max(frac * jerk[i], 1e-3)
    return a, jerk, jump


@njit(cache=True)
def _fill_slack(M, x, factor, limit, g, use_gravity):  # noqa: ANN001,ANN202
    """x <- factor * x (feasible for every row |M| x <= limit - |g|), then raise each x_k, up to its
    nominal value, by what the tightest row leaves for it. In place."""
    n = x.shape[0]
    nominal = x.copy()
    factor = min(factor, 1.0)
    for k in range(n):
        x[k] = factor * nominal[k]
    slack = np.empty(n)
    for i in range(n):
        used = 0.0
        for k in range(n):
            used += abs(M[i, k]) * x[k]
        room = limit[i] - (abs(g[i]) if use_gravity else 0.0)
        slack[i] = max(room, 0.0) - used
    for k in range(n):
        grow = nominal[k] - x[k]
        for i in range(n):
            m = abs(M[i, k])
            if m > 0.0:
                grow = min(grow, max(slack[i], 0.0) / m)
        if grow > 0.0:
            x[k] += grow
            for i in range(n):
                slack[i] -= abs(M[i, k]) * grow


@njit(cache=True)
def accelerations(Minv, h, tau_prev):  # noqa: ANN001,ANN201
    """qdd_free = -M^-1 h (acceleration at zero torque) and qdd_prev = M^-1 tau_prev + qdd_free."""
    n = h.shape[0]
    free = np.empty(n)
    prev = np.empty(n)
    for i in range(n):
        s = 0.0
        t = 0.0
        for k in range(n):
            s += Minv[i, k] * h[k]
            t += Minv[i, k] * tau_prev[k]
        free[i] = -s
        prev[i] = t - s
    return free, prev


@njit(cache=True)
def command_satisfies(tau, lo, hi, Minv, qdd_free, qlo, qhi, G, h_rows):  # noqa: ANN001,ANN201
    """True when tau meets the box, the joint-acceleration bounds and every row G tau <= h."""
    n = tau.shape[0]
    for i in range(n):
        if not (lo[i] <= tau[i] <= hi[i]):
            return False
    for i in range(n):
        qdd = qdd_free[i]
        for k in range(n):
            qdd += Minv[i, k] * tau[k]
        if not (qlo[i] <= qdd <= qhi[i]):
            return False
    for r in range(h_rows.shape[0]):
        s = 0.0
        for k in range(n):
            s += G[r, k] * tau[k]
        if s > h_rows[r]:
            return False
    return True


# ---------------------------------------------------------------------------- self-collision rows


@njit(cache=True)
def _cross(a0, a1, a2, b0, b1, b2):  # noqa: ANN001,ANN202
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True)
def _point_motion(J, dJ, dq, sup, r, p0, p1, p2):  # noqa: ANN001,ANN202
    """Motion of a body-fixed point p (world, m) moved by the DOFs with ``sup[r, i] == 1``: its
    velocity v_p = v_o + w x p, the body's angular velocity w, and its velocity-product acceleration
    (at qdd = 0) c_p = dv_o + dw x p + w x v_p, from the joint Jacobians ``J`` and ``dJ`` (WORLD
    frame, at the origin). Returns (v_p, w, c_p) as nine scalars."""
    v0 = v1 = v2 = w0 = w1 = w2 = 0.0
    av0 = av1 = av2 = aw0 = aw1 = aw2 = 0.0
    for i in range(dq.shape[0]):
        if sup[r, i] == 0:
            continue
        qi = dq[i]
        v0 += J[0, i] * qi
        v1 += J[1, i] * qi
        v2 += J[2, i] * qi
        w0 += J[3, i] * qi
        w1 += J[4, i] * qi
        w2 += J[5, i] * qi
        av0 += dJ[0, i] * qi
        av1 += dJ[1, i] * qi
        av2 += dJ[2, i] * qi
        aw0 += dJ[3, i] * qi
        aw1 += dJ[4, i] * qi
        aw2 += dJ[5, i] * qi
    c0, c1, c2 = _cross(w0, w1, w2, p0, p1, p2)
    vp0, vp1, vp2 = v0 + c0, v1 + c1, v2 + c2
    e0, e1, e2 = _cross(aw0, aw1, aw2, p0, p1, p2)
    f0, f1, f2 = _cross(w0, w1, w2, vp0, vp1, vp2)
    return vp0, vp1, vp2, w0, w1, w2, av0 + e0 + f0, av1 + e1 + f1, av2 + e2 + f2


@njit(cache=True)
def distance_terms(J, dJ, dq, support_a, support_b, Pa, Pb, N):  # noqa: ANN001,ANN201
    """Distance rate Jacobian Jd (m x n) and velocity-product term c (m) of pairs with closest
    points Pa, Pb (world, m) and unit normals N from a to b: d' = Jd dq, d'' = Jd qdd + c.

    J, dJ: Pinocchio's joint Jacobians and their time variation in the WORLD frame (spatial, at
    the world origin); support_*[k, i] is 1 when DOF i moves the body of side a/b of pair k. For a
    body-fixed point p: v_p = v_o + w x p, velocity-product acceleration (qdd = 0)
    a_p = dv_o + dw x p + w x v_p. The normal turns too: d'' = n (a_b - a_a) + n' (v_b - v_a), with
    n' = ((w_a + w_b) / 2) x n (the normal carried by the two bodies; exact when they move as one,
    where the centripetal terms and n' (v_b - v_a) cancel); the sliding of the closest points over
    the surfaces is neglected.
    """
    m = Pa.shape[0]
    n = dq.shape[0]
    Jd = np.zeros((m, n))
    c = np.zeros(m)
    for r in range(m):
        n0, n1, n2 = N[r, 0], N[r, 1], N[r, 2]
        wsum0 = wsum1 = wsum2 = 0.0
        dv0 = dv1 = dv2 = 0.0
        for side in range(2):
            sgn = 1.0 if side == 1 else -1.0
            sup = support_b if side == 1 else support_a
            P = Pb if side == 1 else Pa
            p0, p1, p2 = P[r, 0], P[r, 1], P[r, 2]
            # (p x n): the angular columns' contribution to n . (w x p) = w . (p x n)
            x0, x1, x2 = _cross(p0, p1, p2, n0, n1, n2)
            for i in range(n):
                if sup[r, i] == 0:
                    continue
                Jd[r, i] += sgn * (n0 * J[0, i] + n1 * J[1, i] + n2 * J[2, i] + x0 * J[3, i] + x1 * J[4, i]
                                   + x2 * J[5, i])
            vp0, vp1, vp2, w0, w1, w2, a0, a1, a2 = _point_motion(J, dJ, dq, sup, r, p0, p1, p2)
            c[r] += sgn * (n0 * a0 + n1 * a1 + n2 * a2)
            wsum0 += 0.5 * w0
            wsum1 += 0.5 * w1
            wsum2 += 0.5 * w2
            dv0 += sgn * vp0
            dv1 += sgn * vp1
            dv2 += sgn * vp2
        nd0, nd1, nd2 = _cross(wsum0, wsum1, wsum2, n0, n1, n2)
        c[r] += nd0 * dv0 + nd1 * dv1 + nd2 * dv2
    return Jd, c


@njit(cache=True)
def collision_rows(J, dJ, dq, support_a, support_b, Pa, Pb, N, dist, d_min, tau_max, rate_max, jump,
                   qdd_prev, Minv, qdd_free, frac, T, d_full):  # noqa: ANN001,ANN201
    """Rows G tau <= h (and each row's planned deceleration) keeping pairs (see
    :func:`distance_terms`) at least d_min apart.

    The approach acceleration -d'' is bounded like a joint approaching a limit (distance
    dist - d_min, d_min per row). Its braking is what the torque limits give along this pair's
    direction, w = Jd M^-1: a = frac (sum_k |w_k| tau_max_k - |Jd qdd_free|) (the whole torque
    budget turned to pulling the pair apart, less what holding the arm takes), jerk frac
    sum_k |w_k| rate_max_k; frac leaves the rest for the joints' own barriers.

    Also returns the same rows' bounds with all the braking the limits give (frac = 1) keeping
    the pairs ``d_full`` apart (``h_full``: what SafetyLayer._solve checks before it calls a miss
    infeasible; cheap beside the rows, so computed with them), and how long that braking
    takes to end each pair's approach (s): reversing the approach acceleration at the jerk bound,
    then braking the approach speed, ``(max(u_now, 0) + a) / j + max(v, 0) / a`` (what a miss of
    the row can cost). Returns (G, h, scale, h_full, t_full).
    """
    Jd_all, c_all = distance_terms(J, dJ, dq, support_a, support_b, Pa, Pb, N)
    return approach_rows(Jd_all, c_all, dist, d_min, dq, tau_max, rate_max, jump, qdd_prev, Minv, qdd_free, frac, T,
                         d_full)


@njit(cache=True)
def approach_rows(Jd_all, c_all, dist, d_min, dq, tau_max, rate_max, jump, qdd_prev, Minv, qdd_free, frac, T,
                  d_full):  # noqa: ANN001,ANN201
    """Rows G tau <= h keeping distances ``dist`` (m) above ``d_min``, from their rate Jacobians ``Jd_all``
    and velocity-product terms ``c_all`` (d' = Jd dq, d'' = Jd qdd + c): :func:`collision_rows`' maths, for
    any distance the model gives (pairs, safety planes). Returns (G, h, scale, h_full, t_full)."""
    m = dist.shape[0]
    n = dq.shape[0]
    G = np.empty((m, n))
    h = np.empty(m)
    scale = np.empty(m)
    h_full = np.empty(m)
    t_full = np.empty(m)
    for r in range(m):
        c = c_all[r]
        v_app = 0.0
        jump_d = 0.0
        hold = 0.0
        u_now = -c
        for i in range(n):
            v_app -= Jd_all[r, i] * dq[i]
            jump_d += abs(Jd_all[r, i]) * jump[i]
            u_now -= Jd_all[r, i] * qdd_prev[i]
            hold += Jd_all[r, i] * qdd_free[i]
        a_d = 0.0
        j_d = 0.0
        for k in range(n):
            w = 0.0
            for i in range(n):
                w += Jd_all[r, i] * Minv[i, k]
            G[r, k] = -w
            a_d += abs(w) * tau_max[k]
            j_d += abs(w) * rate_max[k]
        a_all = max(a_d - abs(hold), 1e-6)
        j_all = max(j_d, 1e-6)
        a_d = max(frac * (a_d - abs(hold)), 1e-6)
        j_d = max(frac * j_d, 1e-6)
        u = approach_bound(dist[r] - d_min[r], v_app, u_now, a_d, j_d, T, jump_d)
        # -(Jd (Minv tau + qdd_free) + c) <= u  <=>  (-Jd Minv) tau <= u + Jd qdd_free + c
        h[r] = u + c + hold
        scale[r] = a_d
        h_full[r] = approach_bound(dist[r] - d_full[r], v_app, u_now, a_all, j_all, T, jump_d) + c + hold
        t_full[r] = (max(u_now, 0.0) + a_all) / j_all + max(v_app, 0.0) / a_all
    return G, h, scale, h_full, t_full


# ---------------------------------------------------------------------------- the layer's fused steps


@njit(cache=True)
def all_finite(a, b):  # noqa: ANN001,ANN201
    for x in a:
        if not math.isfinite(x):
            return False
    for x in b:  # noqa: SIM110 (numba compiles the loop, not a generator)
        if not math.isfinite(x):
            return False
    return True


@njit(cache=True)
def all_finite3(a, b, c):  # noqa: ANN001,ANN201
    """No NaN/Inf in a, b or c (the layer's state and command, in one call)."""
    return all_finite(a, b) and all_finite(c, c[:0])


@njit(cache=True)
def active_codes(tau, lo, hi, tau_max, Minv, qdd_free, qlo, qhi, ids, G, h_rows, row_base):  # noqa: ANN001,ANN201
    """Binding constraints at tau, as name ids: a box or acceleration bound that binds gives the
    id of the constraint that set it (``ids``: rows lo, hi, qlo, qhi), collision-style row r gives
    ``row_base + r``."""
    n = tau.shape[0]
    out = np.empty(2 * n + h_rows.shape[0], dtype=np.int64)
    k = 0
    for i in range(n):
        tol = 1e-7 * tau_max[i]
        if tau[i] >= hi[i] - tol:
            out[k] = ids[1, i]
            k += 1
        elif tau[i] <= lo[i] + tol:
            out[k] = ids[0, i]
            k += 1
    for i in range(n):
        qdd = qdd_free[i]
        for c in range(n):
            qdd += Minv[i, c] * tau[c]
        tol = 1e-6 * (1.0 + abs(qhi[i] - qlo[i]))
        if qdd >= qhi[i] - tol:
            out[k] = ids[3, i]
            k += 1
        elif qdd <= qlo[i] + tol:
            out[k] = ids[2, i]
            k += 1
    for r in range(h_rows.shape[0]):
        s = 0.0
        for c in range(n):
            s += G[r, c] * tau[c]
        if s >= h_rows[r] - 1e-6 * (1.0 + abs(h_rows[r])):
            out[k] = row_base + r
            k += 1
    return out[:k]


#: rows of dynamics_terms' work buffer
W_A, W_J, W_JUMP, W_FREE, W_PREV, W_H, W_UNKNOWN, W_DQ, W_TAU_PREV, W_GAIN, W_BOX = range(11)
#: the work buffer's first row of M^-1 (its last nv rows): one array holds the tick's terms
W_MINV = 11
#: joint speed (rad/s) over which dry friction builds up (tanh), as MuJoCo's regularised friction loss
FRICTION_SPEED = 0.01


#: envelope (dynamics_terms' ``envelope``): mass/inertia error (fraction), friction and damping error
#: (fraction), friction error (Nm), payload (kg) the model may be missing, gravity (m/s^2), and the
#: period the damping acts implicitly over (s; 0: at the instant the torque is set)
E_MASS, E_FRICTION, E_FRICTION_NM, E_PAYLOAD, E_GRAVITY, E_HOLD = range(6)


@njit(cache=True)
def dynamics_terms(Mu, h, g, tau_prev, dq, damping, friction, tau_max, rate_max, frac, T, a_cap, M, Minv, work,
                   h_rigid, bounds, ids, d_hat, d_extra, envelope, Jp, d_bound):  # noqa: ANN001,ANN201
    """What every constraint needs at one tick, in one call, into preallocated buffers: M, M^-1
    (from M's Cholesky factor), ``h_rigid`` (``h`` as Pinocchio gives it), the rows W_* of ``work``
    (:func:`braking_parameters`, :func:`accelerations`, ``h`` with the joints' damping and friction,
    and the acceleration the model cannot predict); and the empty problem the constraints then
    tighten (``bounds``: lo, hi, qlo, qhi = -inf, inf, -inf, inf; ``ids`` -1). False when M is not
    positive definite (a broken model: nothing can be controlled).

    ``h`` is Pinocchio's C dq + g; the joints' own viscous damping and dry friction (from the robot
    description, which the twin and the hardware have too) are added: h + b dq + f tanh(dq / v_f),
    and the estimated disturbance ``d_hat`` taken off (the arm obeys M qdd + h = tau + d).

    The acceleration the model cannot predict (``work[W_UNKNOWN]``), by which the acceleration
    bounds are tightened (a robust barrier), for a disturbance d within the declared ``envelope``
    and ``d_extra`` (Nm, an observer's bound on |d - d_hat|): a mass and inertia error e scales the
    rigid terms C dq + g, e |(M^-1 h)_i|; a payload m at the point whose linear Jacobian is ``Jp``
    (3 x n, world) adds m |(M^-1 Jp^T g)_i|; the joints' damping and friction may be off by a
    fraction and some Nm, and a joint at rest holds with any friction torque in [-f, f], which no
    model predicts: these and ``d_extra`` are per joint, through sum_k |M^-1_ik| d_k. ``d_bound``
    (written, Nm per joint) is the envelope's own bound on d: e |h| + m |Jp^T g| + the friction terms.
    A mass and inertia error also scales what a torque does, which no additive bound covers (it grows
    with the torque being chosen): ``work[W_GAIN]`` is the most a torque's acceleration may be on the
    arm as a multiple of the model's, which the barriers hold for (:func:`toward_limit`).
    ``work[W_BOX]``: how far the torque box reaches in each joint's acceleration, sum_k |M^-1_ik|
    tau_max_k (the most a position barrier asks of a joint past its braking curve).
    """
    n = h.shape[0]
    h_full = work[W_H]  # h with the joints' damping and friction, less the estimated disturbance
    for i in range(n):
        h_rigid[i] = h[i]
        h_full[i] = h[i] + (damping[i] * dq[i] + friction[i] * math.tanh(dq[i] / FRICTION_SPEED)) - d_hat[i]
        bounds[0, i] = -math.inf
        bounds[1, i] = math.inf
        bounds[2, i] = -math.inf
        bounds[3, i] = math.inf
        for r in range(4):
            ids[r, i] = -1
    for i in range(n):
        for k in range(n):
            M[i, k] = Mu[i, k] if k >= i else Mu[k, i]
    # the damping acts implicitly over the held period (as the twin's integrator and the hardware
    # do): M + T b. A joint whose damping outweighs its inertia within a period moves at the speed
    # its torque and damping balance at, not at the acceleration of the instant the torque is set.
    for i in range(n):
        M[i, i] += envelope[E_HOLD] * damping[i]
    if not spd_inverse(M, Minv):
        return False
    d_fric = np.empty(n)
    e_m, e_f, e_nm = envelope[E_MASS], envelope[E_FRICTION], envelope[E_FRICTION_NM]
    m_pay, g0 = envelope[E_PAYLOAD], envelope[E_GRAVITY]
    for i in range(n):
        tanh_i = abs(math.tanh(dq[i] / FRICTION_SPEED))
        # per joint (Nm): what the joints' friction and damping may be off by, and at rest, the
        # friction torque in [-f, f] that holds the joint; d_bound adds the rigid terms' bounds
        d_fric[i] = e_f * (abs(damping[i] * dq[i]) + friction[i] * tanh_i) + e_nm + friction[i] * (1.0 - tanh_i)
        d_bound[i] = d_fric[i] + e_m * abs(h[i]) + m_pay * g0 * abs(Jp[2, i])
    a, jerk, jump = braking_parameters(M, Minv, g, tau_max, rate_max, frac, T, a_cap)
    free, prev = accelerations(Minv, h_full, tau_prev)
    for i in range(n):
        work[W_DQ, i] = dq[i]
        work[W_TAU_PREV, i] = tau_prev[i]
        # the rigid terms' errors have known directions: a mass error e scales C dq + g (the
        # acceleration error e |M^-1 h|), a payload m adds m Jp^T g (at most m |(M^-1 Jp^T g)_i|);
        # the friction terms and the observer's bound are per joint (sum_k |M^-1_ik| d_k)
        rigid = 0.0
        pay = 0.0
        delta = 0.0
        box = 0.0
        for k in range(n):
            box += abs(Minv[i, k]) * tau_max[k]
            rigid += Minv[i, k] * h[k]
            pay += Minv[i, k] * Jp[2, k]
            delta += abs(Minv[i, k]) * (d_fric[k] + d_extra[k])
        work[W_A, i] = a[i]
        work[W_J, i] = jerk[i]
        work[W_JUMP, i] = jump[i]
        work[W_FREE, i] = free[i]
        work[W_PREV, i] = prev[i]
        work[W_UNKNOWN, i] = delta + e_m * abs(rigid) + m_pay * g0 * abs(pay)
        # an arm lighter than its model by e_m: a torque's acceleration up to 1 / (1 - e) x the plan,
        # e the inertia's share of M_ii times e_m (M carries the held period's damping, unscaled)
        e_i = e_m * max(M[i, i] - envelope[E_HOLD] * damping[i], 0.0) / M[i, i]
        work[W_GAIN, i] = 1.0 / (1.0 - e_i)
        work[W_BOX, i] = box
    return True


@njit(cache=True)
def _select_stale(distances, moved, link_pair_id, threshold, level, out, count):  # noqa: ANN001,ANN202
    """Append to ``out`` (from ``count``; returns the new count and the index of the nearest kept
    distance) the stale pairs (``moved > 0``) whose lower bound ``distance - moved`` is below the
    nearest kept distance of all pairs, or below both ``threshold`` and the nearest kept distance
    of its own link pair (``level``: a buffer, one entry per link pair); their ``moved`` restarts
    at 0 (the caller computes them now). Once none is left, the nearest pair and, for every link
    pair within ``threshold``, its nearest geometry pair are exact: no other pair can be nearer."""
    m = distances.shape[0]
    level[:] = np.inf
    nearest = 0
    for p in range(m):
        d, lp = distances[p], link_pair_id[p]
        if d < level[lp]:
            level[lp] = d
        if d < distances[nearest]:
            nearest = p
    overall = distances[nearest]
    for p in range(m):
        if moved[p] > 0.0:
            b = distances[p] - moved[p]
            if b < overall or (b < threshold and b < level[link_pair_id[p]]):
                out[count] = p
                count += 1
                moved[p] = 0.0
    return count, nearest


@njit(cache=True)
def _relative_pose(poses, a, b, out):  # noqa: ANN001,ANN202
    """``out``: the pose of geometry b in the frame of geometry a: ``[0:9]`` R_a^T R_b (row-major),
    ``[9:12]`` R_a^T (t_b - t_a); ``poses`` as :func:`tether.safety.constraints.placement_block`
    (per geometry the world rotation, column-major: R[k, j] = row[3 j + k], then the translation)."""
    for i in range(3):
        for j in range(3):
            v = 0.0
            for k in range(3):
                v += poses[a, 3 * i + k] * poses[b, 3 * j + k]
            out[3 * i + j] = v
        v = 0.0
        for k in range(3):
            v += poses[a, 3 * i + k] * (poses[b, 9 + k] - poses[a, 9 + k])
        out[9 + i] = v


@njit(cache=True)
def relative_poses(poses, pair_geoms, rel):  # noqa: ANN001,ANN201
    """``rel[p]``: :func:`_relative_pose` of pair p's geometries (``pair_geoms[p]`` = a, b)."""
    for p in range(pair_geoms.shape[0]):
        _relative_pose(poses, pair_geoms[p, 0], pair_geoms[p, 1], rel[p])


@njit(cache=True)
def coherence_select(lever, positions, previous, moved, distances, threshold, refresh, link_pair_id, level,
                     out, poses, pair_geoms, centers, radii, rel):  # noqa: ANN001,ANN201
    """Temporal coherence step: ``moved`` grows by a bound on how far each pair approached since the
    last call; pair ``refresh`` and the pairs :func:`_select_stale` picks go to ``out``, ``moved``
    restarting at 0; ``previous`` becomes ``positions`` (the next call's previous). Returns (count,
    the index of the nearest kept distance).

    The bound is ``lever @ |positions - previous|`` (any path between the two configurations), or,
    with the placements (``poses`` not empty; ``rel``: each pair's :func:`relative_poses` at the
    last call, updated here), the smaller of that and how far geometry b moved in a's frame between
    the two calls, which bounds the change of their distance (the distance of two sets moves by at
    most the largest displacement of a point of one relative to the other):
    ``|R1 c + t1 - (R0 c + t0)| + r ||R1 - R0||``, ``(c, r)`` b's bounding sphere in its own frame,
    ``||R1 - R0||_2 = sqrt(3 - <R0, R1>)`` for rotations (plus a rounding allowance): a tighter bound,
    so fewer pairs are computed."""
    m, n = lever.shape
    with_poses = poses.shape[0] > 0
    r1 = np.empty(12)
    count = 0
    for p in range(m):
        b = 0.0
        for k in range(n):
            b += lever[p, k] * abs(positions[k] - previous[k])
        if with_poses:
            g = pair_geoms[p, 1]
            _relative_pose(poses, pair_geoms[p, 0], g, r1)
            r0 = rel[p]
            trace = 0.0
            for i in range(9):
                trace += r0[i] * r1[i]
            shift = 0.0
            for i in range(3):
                x = r1[9 + i] - r0[9 + i]
                for j in range(3):
                    x += (r1[3 * i + j] - r0[3 * i + j]) * centers[g, j]
                shift += x * x
            turn = math.sqrt(max(0.0, 3.0 - trace) + 1e-14)  # 1e-14: the trace's rounding (~1e-15)
            b = min(b, math.sqrt(shift) + radii[g] * turn + 1e-9)
            r0[:] = r1
        moved[p] += b
        if p == refresh:
            out[count] = p
            count += 1
            moved[p] = 0.0
    for k in range(n):
        previous[k] = positions[k]
    return _select_stale(distances, moved, link_pair_id, threshold, level, out, count)


@njit(cache=True)
def stale_pairs(distances, moved, link_pair_id, threshold, level, out, computed, fresh):  # noqa: ANN001,ANN201
    """After pairs ``out[:computed]`` were computed: their distances from ``fresh`` (the results'
    min_distance, per pair; ``computed`` 0: the caller has put them in ``distances``), then the
    pairs still to compute (:func:`_select_stale`), their count and the index of the nearest kept
    distance (exact when the count is 0)."""
    for a in range(computed):
        i = out[a]
        distances[i] = fresh[i]
    return _select_stale(distances, moved, link_pair_id, threshold, level, out, 0)


@njit(cache=True)
def assemble_qp(Minv, qdd_free, qlo, qhi, lo, hi, G, h_rows, joints):  # noqa: ANN001,ANN201
    """daqp's arrays: simple bounds (the box) first, then the rows Minv tau in [qlo, qhi] - qdd_free
    of ``joints`` (indices, in order) and G tau <= h. Bounds are clipped to +-1e30 (daqp's infinity)."""
    n = Minv.shape[0]
    kept = joints.shape[0]
    m = h_rows.shape[0]
    A = np.empty((kept + m, n))
    bu = np.empty(n + kept + m)
    bl = np.empty(n + kept + m)
    for i in range(n):
        bu[i] = hi[i]
        bl[i] = lo[i]
    for r in range(kept):
        i = joints[r]
        for k in range(n):
            A[r, k] = Minv[i, k]
        bu[n + r] = min(qhi[i] - qdd_free[i], 1e30)
        bl[n + r] = max(qlo[i] - qdd_free[i], -1e30)
    for r in range(m):
        for k in range(n):
            A[kept + r, k] = G[r, k]
        bu[n + kept + r] = min(h_rows[r], 1e30)
        bl[n + kept + r] = -1e30
    return A, bu, bl


@njit(cache=True)
def least_miss_qp(H, f, G, bu_rows, bl_rows, lo, hi, full_lo, full_hi, v_max, slack_weight):  # noqa: ANN001,ANN201
    """daqp's arrays of the least-miss QP over ``x = (tau, e)``, one slack ``e_r >= 0`` per row of
    ``G`` (joint rows first, then pair rows)::

        min 0.5 tau' (H / s) tau + (f / s)' tau + 0.5 w sum_r (k_r e_r)^2      s = max diag H
        lo <= tau <= hi,  e >= 0                                               (simple bounds)
        G tau - e <= bu_rows,  G tau + e >= bl_rows                            (planned rows, missed by e)
        full_lo <= G tau <= full_hi                                            (full bounds, hard)

    ``k_r`` puts each miss on its row's scale: 1 / v_max for joints (rad/s^2 per v_max), 2 for
    pairs (per 0.5 m/s^2). Bounds are clipped to +-1e30 (daqp's infinity)."""
    r, n = G.shape
    nj = v_max.shape[0]
    m = n + r
    s = 0.0
    for i in range(n):
        s = max(s, H[i, i])
    Hs = np.zeros((m, m))
    fs = np.zeros(m)
    for i in range(n):
        for k in range(n):
            Hs[i, k] = H[i, k] / s
        fs[i] = f[i] / s
    for j in range(r):
        kj = 1.0 / v_max[j] if j < nj else 2.0
        Hs[n + j, n + j] = slack_weight * kj * kj
    A = np.zeros((3 * r, m))
    bu = np.empty(m + 3 * r)
    bl = np.empty(m + 3 * r)
    for i in range(n):
        bu[i] = hi[i]
        bl[i] = lo[i]
    for j in range(r):
        bu[n + j] = 1e30
        bl[n + j] = 0.0
        for k in range(n):
            g = G[j, k]
            A[j, k] = g
            A[r + j, k] = g
            A[2 * r + j, k] = g
        A[j, n + j] = -1.0
        A[r + j, n + j] = 1.0
        bu[m + j] = bu_rows[j]
        bl[m + j] = -1e30
        bu[m + r + j] = 1e30
        bl[m + r + j] = bl_rows[j]
        bu[m + 2 * r + j] = min(full_hi[j], 1e30)
        bl[m + 2 * r + j] = max(full_lo[j], -1e30)
    return Hs, fs, A, bu, bl


@njit(cache=True)
def motion_cost(Minv, weight, target):  # noqa: ANN001,ANN201
    """The QP's cost in the motion a torque causes: ``H = Minv^T diag(weight) Minv`` and
    ``f = -H target`` (``0.5 tau' H tau + f' tau`` is sum_i weight_i (qdd_i - qdd_target_i)^2 / 2
    up to a constant, for qdd_target the motion of ``target``)."""
    n = Minv.shape[0]
    H = np.zeros((n, n))
    for i in range(n):
        for k in range(i, n):
            acc = 0.0
            for r in range(n):
                acc += Minv[r, i] * weight[r] * Minv[r, k]
            H[i, k] = acc
            H[k, i] = acc
    f = np.empty(n)
    for i in range(n):
        acc = 0.0
        for k in range(n):
            acc -= H[i, k] * target[k]
        f[i] = acc
    return H, f


@njit(cache=True)
def least_miss_problem(H, f, G, bu_rows, bl_rows, lo, hi, flo, fhi, v_max, qdd_free, h_full,
                       slack_weight):  # noqa: ANN001,ANN201
    """SafetyLayer._solve's least-miss QP in one call: the full bounds (``flo``, ``fhi`` on qdd:
    the joint constraints' bounds with all the braking; the rows' ``h_full``) as bounds on
    ``G tau``, then :func:`least_miss_qp`. Returns (Hs, fs, A, bu, bl)."""
    n = flo.shape[0]
    m = h_full.shape[0]
    full_lo = np.empty(n + m)
    full_hi = np.empty(n + m)
    for i in range(n):
        full_lo[i] = flo[i] - qdd_free[i]
        full_hi[i] = fhi[i] - qdd_free[i]
    for j in range(m):
        full_lo[n + j] = -1e30
        full_hi[n + j] = h_full[j]
    return least_miss_qp(H, f, G, bu_rows, bl_rows, lo, hi, full_lo, full_hi, v_max, slack_weight)


@njit(cache=True)
def clip_if_finite(x, lo, hi):  # noqa: ANN001,ANN201
    """(all of x finite, its first len(lo) entries clipped to [lo, hi]) -- the solver's answer,
    made exact on the box (x may carry more variables, e.g. slacks, after the torque)."""
    n = lo.shape[0]
    out = np.empty(n)
    for i in range(x.shape[0]):
        v = x[i]
        if not math.isfinite(v):
            return False, out
        if i < n:
            out[i] = min(max(v, lo[i]), hi[i])
    return True, out


@njit(cache=True)
def nearest_per_link_pair(distances, threshold, link_pair_id, out):  # noqa: ANN001,ANN201
    """Pairs closer than ``threshold``, nearest first, one per link pair (its nearest geometry
    pair): their indices go to ``out``; returns the count."""
    m = distances.shape[0]
    count = 0
    for p in range(m):
        if distances[p] < threshold:
            out[count] = p
            count += 1
    # insertion sort by distance (a handful of pairs)
    for a in range(1, count):
        v = out[a]
        b = a - 1
        while b >= 0 and distances[out[b]] > distances[v]:
            out[b + 1] = out[b]
            b -= 1
        out[b + 1] = v
    kept = 0
    for a in range(count):
        lp = link_pair_id[out[a]]
        seen = False
        for b in range(kept):
            if link_pair_id[out[b]] == lp:
                seen = True
                break
        if not seen:
            out[kept] = out[a]
            kept += 1
    return kept


@njit(cache=True)
def unit_normals(Pa, Pb, N):  # noqa: ANN001,ANN201
    """Normalise the normals (from a to b) in place; a touching pair without one is pushed along
    the centre line, else up."""
    for r in range(N.shape[0]):
        nn = math.sqrt(N[r, 0] ** 2 + N[r, 1] ** 2 + N[r, 2] ** 2)
        if nn < 1e-9:
            for c in range(3):
                N[r, c] = Pb[r, c] - Pa[r, c]
            nn = math.sqrt(N[r, 0] ** 2 + N[r, 1] ** 2 + N[r, 2] ** 2)
            if nn < 1e-9:
                N[r, 0], N[r, 1], N[r, 2] = 0.0, 0.0, 1.0
                nn = 1.0
        for c in range(3):
            N[r, c] /= nn


@njit(cache=True)
def closest_from_results(block, near, Pa, Pb, N):  # noqa: ANN001,ANN201
    """Nearest points and unit normals (from a to b) of the pairs ``near`` from the view of coal's
    results (constraints.result_block: min_distance, normal, point on a, point on b per row), into
    Pa, Pb, N; a normal is normalised as by :func:`unit_normals`."""
    for r in range(near.shape[0]):
        i = near[r]
        for c in range(3):
            N[r, c] = block[i, 1 + c]
            Pa[r, c] = block[i, 4 + c]
            Pb[r, c] = block[i, 7 + c]
    unit_normals(Pa, Pb, N)


@njit(cache=True)
def binding_rows(G, h, scale, tau_prev, rate_step, min_scale, max_rows, out):  # noqa: ANN001,ANN201
    """Rows that can bind this tick, the ``max_rows`` most urgent, into ``out`` (count returned).

    A row can bind when the torque can change the pair's distance (scale > min_scale) and the
    previous torque does not meet it with more room than the rate box can use up
    (room = h - G tau_prev - |G| rate_step < 0). Urgency is room / scale (how far, in the row's
    own braking deceleration, the previous torque misses it): a pair closing in fast comes before
    pairs resting at their clearance, whatever their distances.
    """
    m, n = G.shape
    urgency = np.empty(m)
    cand = np.empty(m, dtype=np.int64)
    count = 0
    for r in range(m):
        if not scale[r] > min_scale:
            continue
        room = h[r]
        for k in range(n):
            room -= G[r, k] * tau_prev[k] + abs(G[r, k]) * rate_step[k]
        if room < 0.0:
            cand[count] = r
            urgency[count] = room / scale[r]
            count += 1
    order = np.argsort(urgency[:count])
    kept = min(count, max_rows)
    for a in range(kept):
        out[a] = cand[order[a]]
    return kept


@njit(cache=True)
def near_pair_rows(J, dJ, dq, support_a, support_b, near, Pa, Pb, N, distances, d_min, tau_max, rate_max, jump,
                   qdd_prev, Minv, qdd_free, frac, T, tau_prev, min_scale, max_rows, full_fraction, G_out,
                   pairs_out, h_out, scale_out, h_full_out, t_full_out, room_out):  # noqa: ANN001,ANN201
    """:func:`collision_rows` of pairs ``near`` (indices into the per-pair arrays ``support_*``,
    ``distances``, ``d_min``; ``Pa``, ``Pb``, ``N`` per entry of ``near``; the full rows keep
    ``full_fraction`` x d_min), then :func:`binding_rows` (the torque-rate step ``rate_max T``), in
    one call. The rows that can bind this tick, most urgent first, go to the caller's buffers (at
    least len(near) rows each; each array returned would be boxed): G, their pairs,
    h, scale, h_full, t_full and room (each pair's distance less its full rows' distance, m).
    Returns how many."""
    d_near = distances[near]
    d_full = full_fraction * d_min[near]
    G, h, scale, h_full, t_full = collision_rows(J, dJ, dq, support_a[near], support_b[near], Pa, Pb, N, d_near,
                                                 d_min[near], tau_max, rate_max, jump, qdd_prev, Minv, qdd_free,
                                                 frac, T, d_full)
    keep = np.empty(near.shape[0], dtype=np.int64)
    kept = binding_rows(G, h, scale, tau_prev, rate_max * T, min_scale, max_rows, keep)
    for a in range(kept):
        r = keep[a]
        G_out[a, :] = G[r, :]
        pairs_out[a] = near[r]
        h_out[a] = h[r]
        scale_out[a] = scale[r]
        h_full_out[a] = h_full[r]
        t_full_out[a] = t_full[r]
        room_out[a] = d_near[r] - d_full[r]
    return kept


@njit(cache=True)
def near_rows_from_results(block, distances, threshold, link_pair_id, idx_buf, J, dJ, dq, support_a, support_b,
                           d_min, tau_max, rate_max, jump, qdd_prev, Minv, qdd_free, frac, T, tau_prev, min_scale,
                           max_rows, full_fraction, G_out, pairs_out, h_out, scale_out, h_full_out, t_full_out,
                           room_out):  # noqa: ANN001,ANN201
    """The collision rows of a tick in one call: :func:`nearest_per_link_pair` (into ``idx_buf``),
    their closest points from the view of coal's results (:func:`closest_from_results`), then
    :func:`near_pair_rows` into the caller's buffers. Returns how many rows (0: no pair within
    ``threshold``). One call: each compiled call costs its dispatch and argument unboxing."""
    n_near = nearest_per_link_pair(distances, threshold, link_pair_id, idx_buf)
    if n_near == 0:
        return 0
    near = idx_buf[:n_near].copy()
    Pa, Pb, N = np.empty((n_near, 3)), np.empty((n_near, 3)), np.empty((n_near, 3))
    closest_from_results(block, near, Pa, Pb, N)
    return near_pair_rows(J, dJ, dq, support_a, support_b, near, Pa, Pb, N, distances, d_min, tau_max, rate_max,
                          jump, qdd_prev, Minv, qdd_free, frac, T, tau_prev, min_scale, max_rows, full_fraction,
                          G_out, pairs_out, h_out, scale_out, h_full_out, t_full_out, room_out)


@njit(cache=True)
def pass_or_qp(tau, lo, hi, Minv, qdd_free, qlo, qhi, G, h_rows, weight):  # noqa: ANN001,ANN201
    """One call for a command: (True, empty arrays) when ``tau`` meets every constraint
    (:func:`command_satisfies`), else (False, H, f, A, bu, bl): the QP of :func:`motion_cost` and
    :func:`assemble_qp` for it, less the joint rows that no torque in the box can violate (the
    range of (Minv tau)_i over the box lies inside the row's bounds): the same feasible set and
    solution, a smaller problem (with the torque-rate box, most rows are such)."""
    if command_satisfies(tau, lo, hi, Minv, qdd_free, qlo, qhi, G, h_rows):
        return True, np.empty((0, 0)), np.empty(0), np.empty((0, 0)), np.empty(0), np.empty(0)
    H, f = motion_cost(Minv, weight, tau)
    n = Minv.shape[0]
    keep = np.empty(n, dtype=np.int64)
    kept = 0
    for i in range(n):
        r_lo = 0.0
        r_hi = 0.0
        for k in range(n):
            a, b = Minv[i, k] * lo[k], Minv[i, k] * hi[k]
            r_lo += min(a, b)
            r_hi += max(a, b)
        if not (r_lo >= qlo[i] - qdd_free[i] and r_hi <= qhi[i] - qdd_free[i]):
            keep[kept] = i
            kept += 1
    A, bu, bl = assemble_qp(Minv, qdd_free, qlo, qhi, lo, hi, G, h_rows, keep[:kept])
    return False, H, f, A, bu, bl


@njit(cache=True)
def solution_terms(x, tau_cmd, lo, hi, tau_max, Minv, qdd_free, qlo, qhi, ids, G, h_rows, row_base, A, bu,
                   bl):  # noqa: ANN001,ANN201
    """The QP's answer made exact on the box, with what the report needs, in one call:
    (valid, tau, :func:`active_codes` at tau, |tau - tau_cmd|). Not valid: not finite, or a row
    ``bl <= A tau <= bu`` (the QP's, after the box) missed by more than the solver's tolerance."""
    finite, tau = clip_if_finite(x, lo, hi)
    if not finite:
        return False, tau, np.empty(0, dtype=np.int64), 0.0
    n = tau.shape[0]
    for r in range(A.shape[0]):
        v = 0.0
        for k in range(n):
            v += A[r, k] * tau[k]
        if v > bu[n + r] + 1e-6 * (1.0 + abs(bu[n + r])) or v < bl[n + r] - 1e-6 * (1.0 + abs(bl[n + r])):
            return False, tau, np.empty(0, dtype=np.int64), 0.0
    change = 0.0
    for i in range(n):
        change += (tau[i] - tau_cmd[i]) ** 2
    codes = active_codes(tau, lo, hi, tau_max, Minv, qdd_free, qlo, qhi, ids, G, h_rows, row_base)
    return True, tau, codes, math.sqrt(change)


@njit(cache=True)
def stop_acceleration(M, h, dq, lo, hi, positions, q_min, q_max, jerk, T):  # noqa: ANN001,ANN201
    """Target acceleration of the stop controller and the weight of each joint in reaching it.

    A path-preserving stop, qdd = -lambda dq, with lambda as large as every joint's jerk-limited
    profile toward rest allows (:func:`path_stop_scale`) and raised as far as the box (torque and
    rate limits) allows for M qdd + h: no joint's speed rises, coupled joints brake together
    instead of a saturated joint speeding another up. A joint moving toward a limit brakes at least
    at what stops it there, |dq|^2 / (2 D), and weighs in 100 times more. At most |dq| / T.
    Returns (qdd target, weights, whether tau = M qdd + h is inside the box).
    """
    n = dq.shape[0]
    lam = path_stop_scale(dq, jerk, T)
    m = np.empty(n)
    for i in range(n):
        s = 0.0
        for k in range(n):
            s += M[i, k] * dq[k]
        m[i] = s
    # raise lambda within the box: lo <= h - lambda m <= hi
    l_hi = math.inf
    for i in range(n):
        if m[i] > 1e-12:
            l_hi = min(l_hi, (h[i] - lo[i]) / m[i])
        elif m[i] < -1e-12:
            l_hi = min(l_hi, (h[i] - hi[i]) / m[i])
    if math.isfinite(l_hi) and l_hi > lam:
        lam = l_hi
    lam = min(lam, 1.0 / T)
    qdd = np.empty(n)
    weight = np.ones(n)
    for i in range(n):
        qdd[i] = -lam * dq[i]
        v = dq[i]
        D = math.inf
        if v > 1e-9 and math.isfinite(q_max[i]):
            D = q_max[i] - positions[i]
        elif v < -1e-9 and math.isfinite(q_min[i]):
            D = positions[i] - q_min[i]
        if math.isfinite(D):
            need = min(v * v / (2.0 * max(D, 1e-4)), abs(v) / T)
            if D < 0.0:  # already past the limit (model error, a payload): come back, PD-like
                need = max(need, 2500.0 * -D + 100.0 * abs(v))
            if need > abs(qdd[i]):
                qdd[i] = -need if v > 0 else need
                weight[i] = 100.0
    inside = True
    for i in range(n):
        t = h[i]
        for k in range(n):
            t += M[i, k] * qdd[k]
        if t < lo[i] or t > hi[i]:
            inside = False
    return qdd, weight, inside


# ---------------------------------------------------------------------------- daqp's C entry point
# (resolved and checked in tether.safety.qp; nothing below runs until it is)


class DAQPProblem(ctypes.Structure):
    """daqp 0.11.0's DAQPProblem (csrc/include/types.h); pointers as 64-bit addresses."""

    _fields_ = [("n", c_int), ("m", c_int), ("ms", c_int),
                ("H", c_uint64), ("f", c_uint64), ("A", c_uint64), ("bupper", c_uint64), ("blower", c_uint64),
                ("sense", c_uint64), ("break_points", c_uint64), ("nh", c_int), ("problem_type", c_int)]


class DAQPSettings(ctypes.Structure):
    """daqp 0.11.0's DAQPSettings (types.h), filled by its daqp_default_settings."""

    _fields_ = ([(k, c_double) for k in ("primal_tol", "dual_tol", "zero_tol", "pivot_tol", "progress_tol")]
                + [("cycle_tol", c_int), ("iter_limit", c_int)]
                + [(k, c_double) for k in ("fval_bound", "eps_prox", "eta_prox", "rho_soft", "rel_subopt",
                                           "abs_subopt", "sing_tol", "refactor_tol", "time_limit", "w_soft")]
                + [("eq_reduction", c_int), ("presolve", c_int)])


class DAQPResult(ctypes.Structure):
    """daqp 0.11.0's DAQPResult (csrc/include/api.h)."""

    _fields_ = [("x", c_uint64), ("lam", c_uint64), ("fval", c_double), ("soft_slack", c_double),
                ("exitflag", c_int), ("iter", c_int), ("nodes", c_int), ("solve_time", c_double),
                ("setup_time", c_double)]


_PROBLEM = np.dtype(DAQPProblem)
_RESULT = np.dtype(DAQPResult)
# void daqp_quadprog(DAQPResult*, DAQPProblem*, DAQPSettings*), linked by name (so that numba's disk
# cache stays valid from one process to the next)
_daqp_quadprog = types.ExternalFunction("daqp_quadprog", types.void(types.uintp, types.uintp, types.uintp))


@njit(cache=True, nogil=True)
def daqp_solve(H, f, A, bupper, blower, sense, settings):  # noqa: ANN001,ANN201
    """daqp_quadprog on C-contiguous arrays, as daqp.solve calls it (``settings``: the bytes of a
    DAQPSettings): (x, exitflag). Only through tether.safety.qp, which admits no other array type."""
    n, m = H.shape[0], bupper.shape[0]
    # C reads n x n, n, (m - ms) x n and m entries through the pointers: sizes checked here
    if H.shape[1] != n or f.shape[0] != n or A.shape[1] != n or A.shape[0] > m or blower.shape[0] != m \
            or sense.shape[0] != m:
        raise ValueError("daqp_solve: array sizes do not match (H n x n, f n, A rows <= m, bounds and sense m)")
    x, lam = np.empty(n), np.empty(max(m, 1))
    problem, result = np.zeros(1, dtype=_PROBLEM), np.zeros(1, dtype=_RESULT)
    p, r = problem[0], result[0]
    p.n, p.m, p.ms = n, m, m - A.shape[0]
    p.H, p.f, p.A = H.ctypes.data, f.ctypes.data, A.ctypes.data
    p.bupper, p.blower, p.sense = bupper.ctypes.data, blower.ctypes.data, sense.ctypes.data
    r.x, r.lam = x.ctypes.data, lam.ctypes.data
    _daqp_quadprog(result.ctypes.data, problem.ctypes.data, settings.ctypes.data)
    return x, result[0].exitflag


@njit(cache=True, nogil=True)
def command_qp(settings, tau, lo, hi, Minv, qdd_free, qlo, qhi, G, h_rows, weight, tau_max, ids, row_base, sense,
               tau_out, codes_out):  # noqa: ANN001,ANN201
    """A command's whole check in one call: :func:`pass_or_qp`, its QP (:func:`daqp_solve`, every
    row hard) and :func:`solution_terms`. Returns (passes, solved, number of codes, change, exitflag):
    passes: ``tau`` meets every constraint as it is; solved: the QP's answer, checked, is in
    ``tau_out`` and its active name ids in ``codes_out[:number]`` (``codes_out``: at least 2 n +
    rows). Results go to the caller's buffers: each array a compiled function returns costs a
    boxing of its Python type, every call."""
    passes, H, f, A, bu, bl = pass_or_qp(tau, lo, hi, Minv, qdd_free, qlo, qhi, G, h_rows, weight)
    if passes:
        return True, False, 0, 0.0, 1
    x, exitflag = daqp_solve(H, f, A, bu, bl, sense[: bu.shape[0]], settings)
    if exitflag != 1:
        return False, False, 0, 0.0, exitflag
    solved, tau_safe, codes, change = solution_terms(x, tau, lo, hi, tau_max, Minv, qdd_free, qlo, qhi, ids, G,
                                                     h_rows, row_base, A, bu, bl)
    tau_out[:] = tau_safe
    n_codes = codes.shape[0]
    codes_out[:n_codes] = codes
    return False, solved, n_codes, change, exitflag

# ---------------------------------------------------------------------------- Cartesian points


@njit(cache=True)
def frame_points(placements, joints, offsets):  # noqa: ANN001,ANN201
    """World positions (k, 3) of points ``offsets[k]`` (m) in the frames of joints ``joints[k]``,
    from the joints' world placements ``placements`` (one row per joint: the rotation column-major,
    then the translation; see tether.safety.constraints.joint_placement_block)."""
    k = joints.shape[0]
    P = np.empty((k, 3))
    for r in range(k):
        row = placements[joints[r]]
        o0, o1, o2 = offsets[r, 0], offsets[r, 1], offsets[r, 2]
        for a in range(3):
            P[r, a] = row[a] * o0 + row[3 + a] * o1 + row[6 + a] * o2 + row[9 + a]
    return P


@njit(cache=True)
def point_terms(J, dJ, dq, support, P):  # noqa: ANN001,ANN201
    """Jacobians (k, 3, n), velocities (k, 3) and velocity-product accelerations (k, 3, at qdd = 0)
    of body-fixed points P (world, m): v_p = J_p dq, a_p = J_p qdd + c_p, with (as in
    :func:`distance_terms`) v_p = v_o + w x p and c_p = dv_o + dw x p + w x v_p, from the joint
    Jacobians ``J`` and their time variation ``dJ`` (WORLD frame, at the origin); ``support[k, i]``
    is 1 when DOF i moves point k."""
    k = P.shape[0]
    n = dq.shape[0]
    Jp = np.zeros((k, 3, n))
    V = np.zeros((k, 3))
    C = np.zeros((k, 3))
    for r in range(k):
        p0, p1, p2 = P[r, 0], P[r, 1], P[r, 2]
        for i in range(n):
            if support[r, i] == 0:
                continue
            c0, c1, c2 = _cross(J[3, i], J[4, i], J[5, i], p0, p1, p2)
            Jp[r, 0, i] = J[0, i] + c0
            Jp[r, 1, i] = J[1, i] + c1
            Jp[r, 2, i] = J[2, i] + c2
        V[r, 0], V[r, 1], V[r, 2], _w0, _w1, _w2, C[r, 0], C[r, 1], C[r, 2] = _point_motion(J, dJ, dq, support, r,
                                                                                          p0, p1, p2)
    return Jp, V, C


@njit(cache=True)
def plane_rows(P, Jp, C, work, row_point, normals, plane_offsets, margins, d_full, tau_max, rate_max, T, frac,
               min_scale, G_out, vec_out, idx_out, distances_out):  # noqa: ANN001,ANN201
    """The safety planes' rows (SafetyPlanes). Row r keeps point ``row_point[r]`` (world position,
    Jacobian and velocity-product acceleration in ``P``, ``Jp``, ``C``: :func:`point_terms`) at least
    ``margins[r]`` on the side of ``normals[r]`` of the plane n . p = ``plane_offsets[r]``: distance
    d = n . p - offset, d' = n . J_p dq, d'' = n . (J_p qdd + c_p) (the plane does not move), bounded
    by :func:`approach_rows`; then :func:`binding_rows`. Every row's distance goes to
    ``distances_out``; the rows that can bind this tick, most urgent first, to ``G_out``, ``vec_out``
    rows 0-4 (h, scale, h_full, t_full, room) and ``idx_out`` (their row). Returns (how many, the
    row nearest its plane)."""
    m = row_point.shape[0]
    n = work.shape[1]
    dq, tau_prev, Minv = work[W_DQ], work[W_TAU_PREV], work[W_MINV:]
    Jd = np.zeros((m, n))
    c = np.zeros(m)
    for r in range(m):
        p = row_point[r]
        n0, n1, n2 = normals[r, 0], normals[r, 1], normals[r, 2]
        distances_out[r] = n0 * P[p, 0] + n1 * P[p, 1] + n2 * P[p, 2] - plane_offsets[r]
        for i in range(n):
            Jd[r, i] = n0 * Jp[p, 0, i] + n1 * Jp[p, 1, i] + n2 * Jp[p, 2, i]
        c[r] = n0 * C[p, 0] + n1 * C[p, 1] + n2 * C[p, 2]
    G, h, scale, h_full, t_full = approach_rows(Jd, c, distances_out, margins, dq, tau_max, rate_max, work[W_JUMP],
                                                work[W_PREV], Minv, work[W_FREE], frac, T, d_full)
    keep = np.empty(m, dtype=np.int64)
    kept = binding_rows(G, h, scale, tau_prev, rate_max * T, min_scale, m, keep)
    for a in range(kept):
        r = keep[a]
        G_out[a, :] = G[r, :]
        idx_out[a] = r
        vec_out[0, a] = h[r]
        vec_out[1, a] = scale[r]
        vec_out[2, a] = h_full[r]
        vec_out[3, a] = t_full[r]
        vec_out[4, a] = distances_out[r] - d_full[r]
    return kept, int(np.argmin(distances_out))


@njit(cache=True)
def tcp_speed_rows(p, Jp, V, C, work, directions, tau_max, rate_max, T, frac, component_plan, component_max, G_out,
                   vec_out, idx_out):  # noqa: ANN001,ANN201
    """The TCP speed rows (TcpSpeedLimit) of point ``p`` (see :func:`point_terms`): its velocity
    component along each fixed unit direction e_k (``directions``, (m, 3)) is kept under
    ``component_plan`` like a joint velocity (:func:`velocity_bound`, at the jerk the rate limits
    give along e_k, times ``frac``): (e' J_p M^-1) tau <= bound - e . (J_p qdd_free + c_p). Along
    fixed directions the held acceleration cannot turn the velocity out of the bound between ticks
    (a bound on the speed's own rate can: the acceleration across the velocity adds to the speed).
    The full form plans toward ``component_max`` with all the jerk. Outputs as :func:`plane_rows`;
    returns how many rows can bind this tick."""
    n = work.shape[1]
    m = directions.shape[0]
    tau_prev, Minv, qdd_free, qdd_prev = work[W_TAU_PREV], work[W_MINV:], work[W_FREE], work[W_PREV]
    JM = np.zeros((3, n))  # J_p M^-1: the point's acceleration per unit torque
    free = np.zeros(3)  # J_p qdd_free and J_p qdd_prev: the point's acceleration at zero and previous torque
    prev = np.zeros(3)
    for a in range(3):
        for i in range(n):
            free[a] += Jp[p, a, i] * qdd_free[i]
            prev[a] += Jp[p, a, i] * qdd_prev[i]
        for k in range(n):
            for i in range(n):
                JM[a, k] += Jp[p, a, i] * Minv[i, k]
    G = np.empty((m, n))
    h = np.empty(m)
    scale = np.empty(m)
    v_e = np.empty(m)
    j_e = np.empty(m)
    c_e = np.empty(m)
    for r in range(m):
        e0, e1, e2 = directions[r, 0], directions[r, 1], directions[r, 2]
        v_e[r] = e0 * V[p, 0] + e1 * V[p, 1] + e2 * V[p, 2]
        c_e[r] = e0 * (C[p, 0] + free[0]) + e1 * (C[p, 1] + free[1]) + e2 * (C[p, 2] + free[2])  # c_e + hold
        a_e = 0.0
        j = 0.0
        for k in range(n):
            w = e0 * JM[0, k] + e1 * JM[1, k] + e2 * JM[2, k]
            G[r, k] = w
            a_e += abs(w) * tau_max[k]
            j += abs(w) * rate_max[k]
        j_e[r] = j
        h[r] = velocity_bound(component_plan - v_e[r], max(frac * j, 1e-6), T) - c_e[r]
        hold = e0 * free[0] + e1 * free[1] + e2 * free[2]
        scale[r] = max(frac * (a_e - abs(hold)), 1e-6)
    keep = np.empty(m, dtype=np.int64)
    kept = binding_rows(G, h, scale, tau_prev, rate_max * T, 0.0, m, keep)
    for a in range(kept):  # the full form of the rows kept only
        r = keep[a]
        e0, e1, e2 = directions[r, 0], directions[r, 1], directions[r, 2]
        u_now = e0 * (C[p, 0] + prev[0]) + e1 * (C[p, 1] + prev[1]) + e2 * (C[p, 2] + prev[2])
        j_all = max(j_e[r], 1e-6)
        G_out[a, :] = G[r, :]
        idx_out[a] = r
        vec_out[0, a] = h[r]
        vec_out[1, a] = scale[r]
        vec_out[2, a] = velocity_bound(component_max - v_e[r], j_all, T) - c_e[r]
        vec_out[3, a] = max(u_now, 0.0) / j_all
        vec_out[4, a] = 0.0
    return kept


@njit(cache=True)
def cartesian_rows(placements, J, dJ, work, ints, floats, T, frac, G_out, vec_out, idx_out):  # noqa: ANN001,ANN201
    """The Cartesian constraints' rows of a tick in one call (each array argument costs its unboxing,
    every call): the points' kinematics once (:func:`frame_points`, :func:`point_terms`), then
    :func:`plane_rows` and :func:`tcp_speed_rows`, the planes' rows that can bind first in the
    outputs and the TCP's right after them.

    Packed (tether.safety.cartesian.CartesianRows): ``ints`` = k points, m_p plane rows, m_t speed
    directions, the TCP's point | joints (k) | row_point (m_p) | support (k x nv); ``floats`` =
    offsets (k x 3) | normals (m_p x 3) | plane_offsets | margins | d_full (m_p each) | directions
    (m_t x 3) | tau_max | rate_max (nv each) | min_scale, component_plan, component_max. Every plane
    row's distance goes to ``vec_out[5, :m_p]``, the TCP's speed to ``vec_out[5, m_p]``. Returns
    (plane rows, TCP rows, the plane row nearest its plane)."""
    n = work.shape[1]
    k, mp, mt, tcp = ints[0], ints[1], ints[2], ints[3]
    joints, row_point = ints[4:4 + k], ints[4 + k:4 + k + mp]
    support = ints[4 + k + mp:4 + k + mp + k * n].reshape((k, n))
    o = 0
    offsets = floats[o:o + 3 * k].reshape((k, 3))
    o += 3 * k
    normals = floats[o:o + 3 * mp].reshape((mp, 3))
    o += 3 * mp
    plane_offsets, margins, d_full = floats[o:o + mp], floats[o + mp:o + 2 * mp], floats[o + 2 * mp:o + 3 * mp]
    o += 3 * mp
    directions = floats[o:o + 3 * mt].reshape((mt, 3))
    o += 3 * mt
    tau_max, rate_max = floats[o:o + n], floats[o + n:o + 2 * n]
    o += 2 * n
    min_scale, component_plan, component_max = floats[o], floats[o + 1], floats[o + 2]
    P = frame_points(placements, joints, offsets)
    Jp, V, C = point_terms(J, dJ, work[W_DQ], support, P)
    kept_p, nearest = 0, 0
    if mp:
        kept_p, nearest = plane_rows(P, Jp, C, work, row_point, normals, plane_offsets, margins, d_full, tau_max,
                                     rate_max, T, frac, min_scale, G_out, vec_out, idx_out, vec_out[5, :mp])
    kept_t = 0
    if mt:
        vec_out[5, mp] = math.sqrt(V[tcp, 0] ** 2 + V[tcp, 1] ** 2 + V[tcp, 2] ** 2)
        kept_t = tcp_speed_rows(tcp, Jp, V, C, work, directions, tau_max, rate_max, T, frac, component_plan,
                                component_max, G_out[kept_p:], vec_out[:, kept_p:], idx_out[kept_p:])
    return kept_p, kept_t, nearest


# ---------------------------------------------------------------------------- the joint constraints, in one call

#: kernel codes of the joint constraints (JointConstraint.kernel_code), for tighten_joint_bounds
JC_TORQUE, JC_TORQUE_RATE, JC_POSITION, JC_VELOCITY = range(4)


@njit(cache=True)
def tighten_joint_bounds(program, params, positions, dq, tau_prev, work, T, frac, full, values,
                         ids):  # noqa: ANN001,ANN201
    """Every built-in joint constraint's kernel in turn, in one call: the loop SafetyLayer would run
    over their ``tighten`` methods, generated from its list (``program`` rows: kernel code, name
    base, first row of its parameters in ``params``; see JointConstraint.program_row). ``full``:
    the least-miss QP's bounds (all the braking, ``frac``; acceleration constraints only; nothing
    unknown). Returns (program row, joint) of the first state outside the safe set, or (-1, -1)."""
    n = dq.shape[0]
    a, jerk, jump, prev = work[W_A], work[W_J], work[W_JUMP], work[W_PREV]
    unknown = np.zeros(n) if full else work[W_UNKNOWN]
    gain = np.ones(n) if full else work[W_GAIN]
    free = work[W_FREE]
    div = frac if full else 1.0
    lo, hi, qlo, qhi = values[0], values[1], values[2], values[3]
    first, where = -1, -1
    for k in range(program.shape[0]):
        code, base, p = program[k, 0], program[k, 1], program[k, 2]
        out = -1
        if code == JC_TORQUE:
            if not full:
                tighten_box(params[p], params[p + 1], lo, hi, ids[0], ids[1], base)
        elif code == JC_TORQUE_RATE:
            if not full:
                tighten_rate_box(tau_prev, params[p], T, lo, hi, ids[0], ids[1], base)
        elif code == JC_POSITION:  # params: q_min, q_max, tolerance, latency (s), reading band, held
            out = tighten_position(positions, dq, prev, params[p], params[p + 1], a, jerk, div, jump, T, unknown,
                                   free, gain, work[W_BOX], qlo, qhi, ids[2], ids[3], base, params[p + 2, 0],
                                   params[p + 3, 0], params[p + 4, 0], frac, params[p + 5, 0] > 0.0)
        elif code == JC_VELOCITY:  # params: v_plan, v_max, tolerance, latency (s), reading band
            out = tighten_velocity(dq, params[p], params[p + 1], jerk, div, T, unknown, free, gain, qlo, qhi, ids[2],
                                   ids[3],
                                   base, params[p + 2, 0], prev, params[p + 3, 0], params[p + 4, 0])
        if out >= 0 and first < 0:
            first, where = k, out
    return first, where


@njit(cache=True)
def tick_terms(Mu, h, g, tau_prev, positions, dq, damping, friction, tau_max, rate_max, frac, T, a_cap, M, Minv, work,
               h_rigid, values, ids, program, params, d_hat, d_extra, envelope, Jp, d_bound):  # noqa: ANN001,ANN201
    """:func:`dynamics_terms`, then :func:`tighten_joint_bounds` (the built-in joint constraints'
    own kernels, in the layer's order), in one call: every compiled call costs its dispatch and the
    unboxing of each argument. Returns (M positive definite, and tighten_joint_bounds' (program row,
    joint) of the first state outside the safe set)."""
    if not dynamics_terms(Mu, h, g, tau_prev, dq, damping, friction, tau_max, rate_max, frac, T, a_cap, M, Minv,
                          work, h_rigid, values, ids, d_hat, d_extra, envelope, Jp, d_bound):
        return False, -1, -1
    k, joint = tighten_joint_bounds(program, params, positions, dq, tau_prev, work, T, frac, False, values, ids)
    return True, k, joint
