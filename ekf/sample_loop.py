"""The estimator's sample loop, compiled: the reorder buffer and the samples it releases, so
that a chunk of a replay (or one live sample) is one call and no Python runs per sample.

Samples enter as rows of floats (R_*; :func:`rows_from_decoder` builds them from the CAN
decoder's output arrays, ekf/estimator.py from sample objects). The loop (:func:`run`):

- pushes each row into the buffer (one with a non-finite sensor time is counted and dropped:
  it would hold up the buffer for good), ordered on (sensor time, priority, arrival): thrust first
  (it is an input), then the conversion, the depth, the TCM2 (the K_* kinds below);
- releases the rows the newest sensor time has left ``reorder_window_s`` behind, and on each:
  a row older than the filter time is counted late and dropped; a MotionPak conversion is
  ekf/conversion.py's step; a THRUST_CMD is the model's input from now on; a depth reading is
  predicted to and fused (fuse_depth: gated, or censored near the surface's zero; a gate
  recovery goes to Python);
- stops and returns to Python (ekf/estimator.py) where Python decides: a TCM2 word (10 Hz,
  the heading logic), the first conversion after a start or reset, a mode change, a row the
  guard flags, a depth reading gated too often, a full buffer, and in
  live use every row (its subscriber reads the filter at that row). Python handles the stop
  and calls again: the loop resumes where it stopped.
"""
from __future__ import annotations

import math

import numba
import numpy as np

import gateway.contract.kernel_cache  # noqa: F401  (before any kernel: numba's cache keyed by every kernel source)
from drivers import can_kernel as ck
from ekf import conversion as cv
from ekf import kernels as kn

jit = numba.njit(cache=True)

# ---------------------------------------------------------------- a sample as a row
R_T, R_KIND, R_FLAGS, R_REF = 0, 1, 2, 3
R_V = 4                   # the values: conversion gyro 3, specific force 3, temperature;
RW = 11                   # depth: depth_m; thrust: the five commanded forces, N
# Kinds are the release priorities of simultaneous samples.
K_THRUST, K_IMU, K_DEPTH, K_TCM2 = 0, 1, 2, 3
# Depth row flags; a thrust row's flag 1: enabled and not emergency-stopped.
D_VALID, D_CLIPPED = 1, 2

# ---------------------------------------------------------------- run's flags and stops
RUN_INITIALISED, RUN_MODEL, RUN_LIVE, RUN_FLUSH = 1, 2, 4, 8
DONE = 0
STOP_STATUS = 1           # the guard flagged the row just written (S_OUT_STATUS; S_OUT's t)
STOP_IMU = 2              # a conversion while not initialised (S_OUT: the row)
STOP_MODE = 3             # the next conversion needs a mode change first (still buffered; S_OUT's t)
STOP_TCM2 = 4             # a TCM2 word (S_OUT: its row, R_REF the object's)
STOP_DEPTH_RECOVER = 6    # a depth reading gated the N-th time in a row (S_OUT: the row)
STOP_ROW = 7              # live: a row was written
STOP_FULL = 8             # the buffer is full: grow rb
STOP_TCM2_LATE = 9        # a TCM2 word dropped late (counted; S_OUT: its row, R_REF the object's)


@jit
def pop(es, rb, out):
    """The buffer's first row into ``out`` (es S_OUT), removed."""
    h = int(es[cv.S_HEAD])
    for c in range(RW):
        out[c] = rb[h, c]
    es[cv.S_HEAD] = h + 1
    es[cv.S_COUNT] -= 1.0
    if es[cv.S_COUNT] == 0.0:
        es[cv.S_HEAD] = 0.0


@jit
def push(es, rb, row):
    """A row into the buffer in arrival order: appended when it is the latest, else after
    every buffered row whose (t, kind) is not greater. False: no room (nothing done)."""
    h, n = int(es[cv.S_HEAD]), int(es[cv.S_COUNT])
    if h + n == rb.shape[0]:
        if h == 0:
            return False
        for i in range(n):          # compact to the front
            for c in range(RW):
                rb[i, c] = rb[h + i, c]
        es[cv.S_HEAD] = 0.0
        h = 0
    t, kind = row[R_T], row[R_KIND]
    end = h + n
    if n == 0 or t > es[cv.S_TAIL_T]:
        es[cv.S_TAIL_T] = t
        i = end
    elif t == es[cv.S_TAIL_T] and kind >= rb[end - 1, R_KIND]:
        i = end
    else:
        i = end
        while i > h and (rb[i - 1, R_T] > t or (rb[i - 1, R_T] == t and rb[i - 1, R_KIND] > kind)):
            i -= 1
        for k in range(end, i, -1):
            for c in range(RW):
                rb[k, c] = rb[k - 1, c]
    for c in range(RW):
        rb[i, c] = row[c]
    es[cv.S_COUNT] = n + 1
    if t > es[cv.S_NEWEST]:
        es[cv.S_NEWEST] = t
    return True


@jit
def releasable(ec, es, rb, flush):
    """True when the buffer's first row is due: the newest sensor time is the reorder window
    past it (or ``flush``)."""
    if es[cv.S_COUNT] == 0.0:
        return False
    return flush or rb[int(es[cv.S_HEAD]), R_T] <= es[cv.S_NEWEST] - ec[cv.C_WINDOW]


@jit
def depth(par, mem, ec, es, t, flags, z, tf, model):
    """A depth reading z (m) at sensor time t, initialised: skipped if flagged invalid or
    clipped; else predicted to (within the tolerance: at the filter time) and fused
    (fuse_depth). Returns (DONE, or STOP_DEPTH_RECOVER: the gate's recovery after
    C_DEPTH_RECOVERY_N rejections in a row, which Python does; the filter time)."""
    es[cv.S_SEEN_DEPTH] = t
    if not flags & D_VALID or flags & D_CLIPPED:
        es[cv.K_SKIPPED_DEPTH] += 1.0
        return DONE, tf
    tf = cv.predict_to(par, mem, es, t, tf, ec[cv.C_TOL], model)
    es[cv.S_HAVE_DEPTH] = 1.0
    es[cv.S_LAST_DEPTH] = z
    return fuse_depth(par, mem, ec, es, z), tf


@jit
def fuse_depth(par, mem, ec, es, z):
    """The depth update, counting the gate's rejections in a row: DONE, or
    STOP_DEPTH_RECOVER at the C_DEPTH_RECOVERY_N-th (not counted: Python widens the depth
    variance to the innovation with its depth model, and fuses again).

    A reading near zero (under C_DEPTH_SURFACE) may be the surface's: a gauge reads zero out
    of the water however high it is, so it says "here or above". With the state above it,
    nothing is fused (counted K_SKIPPED_SURFACE): the process model has no free surface, and
    the censored update's pull upwards would add up while a vehicle floats at the surface.
    With the state below it, the reading is fused censored (kernels.gauge_posterior; counted
    K_DEPTH_CENSORED, not gated): a state coming back to the surface with a wide sd moves
    by that sd's own spread, where the ordinary update pinned it to zero with the reading's
    sd and gated the readings after it. Unless the ordinary gate rejects the reading (a zero
    at depth is a fault, not the surface), or it is the first reading since a start: the
    drivers' surface zero makes the start the surface, so that reading is a depth."""
    if z <= ec[cv.C_DEPTH_SURFACE] and es[cv.S_DEPTH_ANCHORED]:
        xn, P, _, _, _, _, work = kn.unpack(mem)
        mu, s2, r_var = kn.depth_prediction(par, xn, P, work, z)
        if mu <= z:
            es[cv.K_SKIPPED_SURFACE] += 1.0
            return DONE
        nis = (z - mu) ** 2 / (s2 + r_var)
        thr = par[kn.P_GATE]
        if nis <= thr:
            kn.depth_surface_rows(work, mu, s2, z, r_var)
            kn.update(kn.U_FUSE, par, mem, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1, False)
            es[cv.K_DEPTH_CENSORED] += 1.0
            es[cv.S_DEPTH_REJECTS] = 0.0
            cv.outcome(es, cv.L_DEPTH, nis, thr, True)
            return DONE
    m, nis, thr, ok = kn.update(kn.U_DEPTH, par, mem, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, False)
    if ok:
        es[cv.S_DEPTH_REJECTS] = 0.0
        es[cv.S_DEPTH_ANCHORED] = 1.0
    else:
        es[cv.S_DEPTH_REJECTS] += 1.0
        if es[cv.S_DEPTH_REJECTS] >= ec[cv.C_DEPTH_RECOVERY_N]:
            cv.outcome(es, cv.L_DEPTH, nis, thr, False)
            return STOP_DEPTH_RECOVER
    cv.record(es, cv.L_DEPTH, m, nis, thr, ok)
    return DONE


@jit
def run(par, mem, ec, es, rb, rows, j, block, n, tf, flags):
    """Push rows[j:] and process what the buffer releases (module docstring); rows go to
    block[n:]. Returns (DONE or a STOP_*, the next row to push, the rows written, the filter
    time). The caller makes room in block for every row pushed and buffered, plus one."""
    initialised = (flags & RUN_INITIALISED) != 0
    model = (flags & RUN_MODEL) != 0
    live = (flags & RUN_LIVE) != 0
    flush = (flags & RUN_FLUSH) != 0
    out = es[cv.S_OUT:cv.S_OUT + RW]
    mflag = cv.F_MODEL if model else 0
    while True:
        while releasable(ec, es, rb, flush):
            h = int(es[cv.S_HEAD])
            t = rb[h, R_T]
            kind = int(rb[h, R_KIND])
            if initialised and t < tf - 1e-9:
                pop(es, rb, out)
                es[cv.K_LATE] += 1.0
                if kind == K_TCM2:     # Python lets go of its object
                    return STOP_TCM2_LATE, j, n, tf
                continue
            if kind == K_IMU:
                if not initialised:
                    pop(es, rb, out)
                    return STOP_IMU, j, n, tf
                if cv.thrust_fresh(ec, es, t) != model:
                    out[R_T] = t
                    return STOP_MODE, j, n, tf
                pop(es, rb, out)
                es[cv.S_SEEN_IMU] = t
                v = R_V
                status, tf = cv.conversion(par, mem, ec, es, block, n, t, tf, int(out[R_FLAGS]) | mflag,
                                           out[v], out[v + 1], out[v + 2], out[v + 3], out[v + 4], out[v + 5],
                                           out[v + 6])
                if status != cv.OK:
                    es[cv.S_OUT_STATUS] = status
                    return STOP_STATUS, j, n, tf
                n += 1
                if live:
                    return STOP_ROW, j, n, tf
            elif kind == K_THRUST:
                pop(es, rb, out)
                on = (int(out[R_FLAGS]) & 1) != 0
                es[cv.S_HAVE_TH] = 1.0
                es[cv.S_TH_T] = t
                es[cv.S_TH_ON] = 1.0 if on else 0.0
                for k in range(5):
                    es[cv.S_FORCE_CMD + k] = out[R_V + k] if on else 0.0
            elif kind == K_DEPTH:
                pop(es, rb, out)
                if initialised:
                    code, tf = depth(par, mem, ec, es, t, int(out[R_FLAGS]), out[R_V], tf, model)
                    if code != DONE:
                        return code, j, n, tf
            else:
                pop(es, rb, out)
                return STOP_TCM2, j, n, tf
        if j >= rows.shape[0]:
            return DONE, j, n, tf
        if not math.isfinite(rows[j, R_T]):   # it would never be released, nor what is behind it
            es[cv.K_BAD_TIME] += 1.0
        elif not push(es, rb, rows[j]):
            return STOP_FULL, j, n, tf
        j += 1


def rows_from_decoder(O: np.ndarray, OF: np.ndarray) -> np.ndarray:
    """Sample rows (R_*) of the CAN decoder's output arrays (drivers/can_kernel.py O_*, OF;
    calibrated), in their order: the values the drivers' sample objects would carry
    (drivers/motionpak.py, depth.py, thrust.py samples)."""
    n = len(O)
    rows = np.zeros((n, RW))
    kind = O[:, ck.O_KIND]
    rows[:, R_T] = OF[:, 0]
    mp, dp, th = kind == ck.O_MP, kind == ck.O_DEPTH, kind == ck.O_THRUST
    rows[mp, R_KIND], rows[dp, R_KIND], rows[th, R_KIND] = K_IMU, K_DEPTH, K_THRUST
    # conversion: frames present (mask bits gyro 1, accel 2, aux 4), validity, clipped axes
    m = O[mp, ck.O_MP_MASK]
    fl = np.where(O[mp, ck.O_MP_VALID] != 0, cv.F_VALID, 0)
    fl |= np.where(m & 1, cv.F_GYRO | (O[mp, ck.O_MP_GCLIP] << cv.F_GCLIP_SHIFT), 0)
    fl |= np.where(m & 2, cv.F_ACCEL | (O[mp, ck.O_MP_ACLIP] << cv.F_ACLIP_SHIFT), 0)
    fl |= np.where(m & 4, cv.F_TEMP, 0)
    rows[mp, R_FLAGS] = fl
    v = OF[mp, 1:8].copy()
    v[(m & 1) == 0, 0:3] = 0.0
    v[(m & 2) == 0, 3:6] = 0.0
    v[(m & 4) == 0, 6] = 0.0
    rows[mp, R_V:R_V + 7] = v
    rows[dp, R_FLAGS] = np.where(O[dp, ck.O_D_VALID] != 0, D_VALID, 0) | np.where(O[dp, ck.O_D_CLIPPED] != 0,
                                                                                 D_CLIPPED, 0)
    rows[dp, R_V] = OF[dp, 1]
    rows[th, R_FLAGS] = (O[th, ck.O_T_ENABLED] != 0) & (O[th, ck.O_T_ESTOP] == 0)
    rows[th, R_V:R_V + 5] = OF[th, 1:6]
    return rows
