"""The depth gauge near the surface: a censored (Tobit) reading, as one pseudo-measurement the
filter's ordinary update fuses.
"""
from __future__ import annotations

import math

from ekf.kernels.layout import ERR_SIZE, WORK_H, WORK_R, WORK_Y, jit
from ekf.kernels.updates import depth_rows

_LOG_2PI = math.log(2.0 * math.pi)


@jit
def log_ndtr(x):
    """log Phi(x) of the standard normal: through erfc, and its asymptotic series far in the
    lower tail, where erfc underflows (Phi(x) ~ phi(x) / -x (1 - 1/x^2 + 3/x^4))."""
    if x > -20.0:
        return math.log(0.5 * math.erfc(-x / math.sqrt(2.0)))
    x2 = x * x
    return -0.5 * x2 - math.log(-x) - 0.5 * _LOG_2PI + math.log1p(-1.0 / x2 + 3.0 / (x2 * x2))


@jit
def gauge_posterior(mu, s2, r, R):
    """Mean and variance of a depth h with prior N(mu, s2) after a gauge reading r near the
    surface (the censored, Tobit, likelihood). A gauge reads r = max(h, 0) + n, n ~ N(0, R):
    out of the water it reads zero however high it is, so

        p(r | h) = N(r; 0, R)  for h <= 0,     N(r; h, R)  for h > 0,

    and the posterior is two truncated Gaussians: A, the prior cut to h <= 0 (weight
    N(r; 0, R) Phi(-mu/s)); B, the usual update N(m_B, v_B) cut to h > 0 (weight
    N(r; mu, s2 + R) Phi(m_B / sqrt(v_B))). Far below the surface this is the ordinary update;
    far above it is no update; in between (a vehicle crossing the surface with a wide depth
    sd) it moves the state by the prior's own spread instead of pinning it to zero."""
    s = math.sqrt(s2)
    v_b = s2 * R / (s2 + R)
    m_b = mu + s2 / (s2 + R) * (r - mu)
    sb = math.sqrt(v_b)
    log_a = -0.5 * r * r / R - 0.5 * math.log(R) + log_ndtr(-mu / s)
    log_b = -0.5 * (r - mu) ** 2 / (s2 + R) - 0.5 * math.log(s2 + R) + log_ndtr(m_b / sb)
    top = max(log_a, log_b)
    w_a, w_b = math.exp(log_a - top), math.exp(log_b - top)
    p_a = w_a / (w_a + w_b)
    mean = var = 0.0
    for part in range(2):
        # X ~ N(m, sd^2) cut to X <= 0 (sign -1, part A) or X > 0 (+1, B), a = sign m / sd:
        # E = m + sign sd lam, Var = sd^2 (1 - a lam - lam^2), lam = phi(a) / Phi(a)
        m, sd, sign, p = (mu, s, -1.0, p_a) if part == 0 else (m_b, sb, 1.0, 1.0 - p_a)
        a = sign * m / sd
        lam = math.exp(-0.5 * a * a - 0.5 * _LOG_2PI - log_ndtr(a))
        e = m + sign * sd * lam
        mean += p * e
        var += p * (sd * sd * max(1.0 - a * lam - lam * lam, 0.0) + e * e)
    return mean, max(var - mean * mean, 0.0)


@jit
def depth_prediction(par, xn, P, work, depth_m):
    """The depth model's predicted reading mu (m), its variance s2 = H P H^T and the
    reading's variance R; H, y and R left in work (depth_rows)."""
    depth_rows(par, xn, work, depth_m)
    H = work[WORK_H:WORK_H + ERR_SIZE]
    s2 = 0.0
    for i in range(ERR_SIZE):
        if H[i] != 0.0:
            for j in range(ERR_SIZE):
                if H[j] != 0.0:
                    s2 += H[i] * P[i, j] * H[j]
    return depth_m - work[WORK_Y], s2, work[WORK_R]


@jit
def depth_surface_rows(work, mu, s2, depth_m, r_var):
    """A reading near the surface's zero as the one pseudo-measurement that gives the state
    gauge_posterior's mean m and variance v along H (fused by update's UPDATE_FUSE, 1 row, not
    gated):

        R* = s2 v / (s2 - v),   y* = (m - mu) (s2 + R*) / s2

    (prior mu, s2 = H P H^T and R from depth_prediction, whose H stays in work; v kept under
    s2: the posterior is never wider)."""
    m, v = gauge_posterior(mu, s2, depth_m, r_var)
    v = min(v, 0.999 * s2)
    r_star = s2 * v / (s2 - v)
    work[WORK_Y] = (m - mu) * (s2 + r_star) / s2
    work[WORK_R] = r_star
