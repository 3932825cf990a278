"""The estimator's sample loop, compiled: the reorder buffer and the samples it releases, so
that a chunk of a replay (or one live sample) is one call and no Python runs per sample.

Samples enter as rows of floats (ekf/kernels/layout.py SAMPLE; tools/replay.py rows_from_decoder
builds them from the CAN decoder's output arrays, ekf/estimator.py from sample objects). The loop
(:func:`run`):

- pushes each row into the buffer (one with a non-finite sensor time is counted and dropped:
  it would hold up the buffer for good), ordered on (sensor time, priority, arrival): thrust first
  (it is an input), then the conversion, the depth, the TCM2 (layout.py KIND_*);
- releases the rows the newest sensor time has left ``reorder_window_s`` behind, and on each:
  a row older than the filter time is counted late and dropped; a MotionPak conversion is
  ekf/conversion.py's step; a THRUST_CMD is the model's input from now on; a depth reading is
  predicted to and fused (fuse_depth: gated, or censored near the surface's zero; a gate
  recovery goes to Python);
- a TCM2 word, initialised: predicted to and its field kept; while Python says the heading
  logic has nothing to decide (RUN_TCM2: heading seeded, vector fusion, the compass guard
  OK), its field checked against the site field (the guard's check) and fused, then in
  model mode the inclinometer (release_tcm2); the words so taken are listed for Python
  (HELD_TCM2_DONE: the guard's window of outcomes, the sample objects to let go);
- stops and returns to Python (ekf/estimator.py) where Python decides: any other TCM2 word
  (the heading logic), the first conversion after a start or reset, a mode change, a row the
  guard flags, a depth reading gated too often, a full buffer, and in
  live use every row (its subscriber reads the filter at that row). Python handles the stop
  and calls again: the loop resumes where it stopped.
"""
from __future__ import annotations

import math

import numba

import gateway.contract.kernel_cache  # noqa: F401  (before any kernel: numba's cache keyed by every kernel source)
from ekf import conversion as cv
from ekf.kernels import censored_depth as depth_gauge
from ekf.kernels import layout as lay
from ekf.kernels import quaternion as qk
from ekf.kernels import updates as upd
from ekf.kernels.layout import (DEPTH_CLIPPED, DEPTH_VALID, KIND_DEPTH, KIND_IMU, KIND_TCM2, KIND_THRUST, SAMPLE_DEPTH,
                                SAMPLE_FIELD, SAMPLE_FLAGS, SAMPLE_FORCE, SAMPLE_GYRO, SAMPLE_KIND, SAMPLE_PITCH,
                                SAMPLE_REF, SAMPLE_ROLL, SAMPLE_SPECIFIC_FORCE, SAMPLE_T, SAMPLE_TEMPERATURE,
                                SAMPLE_WIDTH, TCM2_FIELD, TCM2_TILT, THRUST_ON)

jit = numba.njit(cache=True)

# ---------------------------------------------------------------- run's flags and stops
RUN_INITIALISED, RUN_MODEL, RUN_LIVE, RUN_FLUSH, RUN_TCM2 = 1, 2, 4, 8, 16
DONE = 0
STOP_STATUS = 1           # the guard flagged the row just written (HELD_OUT_STATUS; HELD_OUT's t)
STOP_IMU = 2              # a conversion while not initialised (HELD_OUT: the row)
STOP_MODE = 3             # the next conversion needs a mode change first (still buffered; HELD_OUT's t)
STOP_TCM2 = 4             # a TCM2 word (HELD_OUT: its row, SAMPLE_REF the object's)
STOP_DEPTH_RECOVER = 6    # a depth reading gated the N-th time in a row (HELD_OUT: the row)
STOP_ROW = 7              # live: a row was written
STOP_FULL = 8             # the buffer is full: grow rb
STOP_TCM2_LATE = 9        # a TCM2 word dropped late (counted; HELD_OUT: its row, SAMPLE_REF the object's)
STOP_TCM2_GATED = 10      # the gate refused a TCM2 word's field (counted; HELD_OUT: its row): the guard's
                          # outcome and the inclinometer are Python's
STOP_TCM2_DONE = 11       # HELD_TCM2_DONE is full (the word still buffered)


@jit
def pop(held, rb, out):
    """The buffer's first row into ``out`` (held HELD_OUT), removed."""
    h = int(held[cv.HELD_HEAD])
    for c in range(SAMPLE_WIDTH):
        out[c] = rb[h, c]
    held[cv.HELD_HEAD] = h + 1
    held[cv.HELD_COUNT] -= 1.0
    if held[cv.HELD_COUNT] == 0.0:
        held[cv.HELD_HEAD] = 0.0


@jit
def push(held, rb, row):
    """A row into the buffer in arrival order: appended when it is the latest, else after
    every buffered row whose (t, kind) is not greater. False: no room (nothing done)."""
    h, n = int(held[cv.HELD_HEAD]), int(held[cv.HELD_COUNT])
    if h + n == rb.shape[0]:
        if h == 0:
            return False
        for i in range(n):          # compact to the front
            for c in range(SAMPLE_WIDTH):
                rb[i, c] = rb[h + i, c]
        held[cv.HELD_HEAD] = 0.0
        h = 0
    t, kind = row[SAMPLE_T], row[SAMPLE_KIND]
    end = h + n
    if n == 0 or t > held[cv.HELD_TAIL_T]:
        held[cv.HELD_TAIL_T] = t
        i = end
    elif t == held[cv.HELD_TAIL_T] and kind >= rb[end - 1, SAMPLE_KIND]:
        i = end
    else:
        i = end
        while i > h and (rb[i - 1, SAMPLE_T] > t or (rb[i - 1, SAMPLE_T] == t and rb[i - 1, SAMPLE_KIND] > kind)):
            i -= 1
        for k in range(end, i, -1):
            for c in range(SAMPLE_WIDTH):
                rb[k, c] = rb[k - 1, c]
    for c in range(SAMPLE_WIDTH):
        rb[i, c] = row[c]
    held[cv.HELD_COUNT] = n + 1
    if t > held[cv.HELD_NEWEST]:
        held[cv.HELD_NEWEST] = t
    return True


@jit
def releasable(conf, held, rb, flush):
    """True when the buffer's first row is due: the newest sensor time is the reorder window
    past it (or ``flush``)."""
    if held[cv.HELD_COUNT] == 0.0:
        return False
    return flush or rb[int(held[cv.HELD_HEAD]), SAMPLE_T] <= held[cv.HELD_NEWEST] - conf[cv.CONF_WINDOW]


@jit
def release_depth(par, mem, conf, held, t, flags, z, tf, model):
    """A depth reading z (m) at sensor time t, initialised: skipped if flagged invalid or
    clipped; else predicted to (within the tolerance: at the filter time) and fused
    (fuse_depth). Returns (DONE, or STOP_DEPTH_RECOVER: the gate's recovery after
    CONF_DEPTH_RECOVERY_N rejections in a row, which Python does; the filter time)."""
    held[cv.HELD_SEEN_DEPTH] = t
    if not flags & DEPTH_VALID or flags & DEPTH_CLIPPED:
        held[cv.COUNT_SKIPPED_DEPTH] += 1.0
        return DONE, tf
    tf = cv.predict_to(par, mem, held, t, tf, conf[cv.CONF_TOLERANCE], model)
    held[cv.HELD_HAVE_DEPTH] = 1.0
    held[cv.HELD_LAST_DEPTH] = z
    return fuse_depth(par, mem, conf, held, z), tf


@jit
def fuse_depth(par, mem, conf, held, z):
    """The depth update, counting the gate's rejections in a row: DONE, or
    STOP_DEPTH_RECOVER at the CONF_DEPTH_RECOVERY_N-th (not counted: Python widens the depth
    variance to the innovation with its depth model, and fuses again).

    A reading near zero (under CONF_DEPTH_SURFACE) may be the surface's: a gauge reads zero out
    of the water however high it is, so it says "here or above". With the state above it,
    nothing is fused (counted COUNT_SKIPPED_SURFACE): the process model has no free surface, and
    the censored update's pull upwards would add up while a vehicle floats at the surface.
    With the state below it, the reading is fused censored (kernels.gauge_posterior; counted
    COUNT_DEPTH_CENSORED, not gated): a state coming back to the surface with a wide sd moves
    by that sd's own spread, where the ordinary update pinned it to zero with the reading's
    sd and gated the readings after it. Unless the ordinary gate rejects the reading (a zero
    at depth is a fault, not the surface), or it is the first reading since a start: the
    drivers' surface zero makes the start the surface, so that reading is a depth."""
    if z <= conf[cv.CONF_DEPTH_SURFACE] and held[cv.HELD_DEPTH_ANCHORED]:
        xn, P, _, _, _, _, work = lay.unpack(mem)
        mu, s2, r_var = depth_gauge.depth_prediction(par, xn, P, work, z)
        if mu <= z:
            held[cv.COUNT_SKIPPED_SURFACE] += 1.0
            return DONE
        nis = (z - mu) ** 2 / (s2 + r_var)
        thr = par[lay.PAR_GATE]
        if nis <= thr:
            depth_gauge.depth_surface_rows(work, mu, s2, z, r_var)
            upd.update(upd.UPDATE_FUSE, par, mem, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1, False)
            held[cv.COUNT_DEPTH_CENSORED] += 1.0
            held[cv.HELD_DEPTH_REJECTS] = 0.0
            cv.outcome(held, cv.AID_DEPTH, nis, thr, True)
            return DONE
    m, nis, thr, ok = upd.update(upd.UPDATE_DEPTH, par, mem, z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, False)
    if ok:
        held[cv.HELD_DEPTH_REJECTS] = 0.0
        held[cv.HELD_DEPTH_ANCHORED] = 1.0
    else:
        held[cv.HELD_DEPTH_REJECTS] += 1.0
        if held[cv.HELD_DEPTH_REJECTS] >= conf[cv.CONF_DEPTH_RECOVERY_N]:
            cv.outcome(held, cv.AID_DEPTH, nis, thr, False)
            return STOP_DEPTH_RECOVER
    cv.record(held, cv.AID_DEPTH, m, nis, thr, ok)
    return DONE


@jit
def release_tcm2(par, mem, conf, held, row, tf, model, whole):
    """A TCM2 word's row, initialised, as ekf/estimator.py Estimator._tcm2 would take it:
    predicted to (within the tolerance: at the filter time), its field (TCM2_FIELD) kept.
    With ``whole`` (RUN_TCM2: the module docstring) the rest too. Returns (DONE, STOP_TCM2 or
    STOP_TCM2_GATED; the filter time).

    DONE: the field checked against the site field (updates.field_check, HELD_SITE_FIELD) and
    fused, in model mode the inclinometer fused after it; the word listed in HELD_TCM2_DONE.
    STOP_TCM2, nothing fused (Python takes the rest of the word): not ``whole``, a word
    without a valid field, or in model mode without valid tilt or before a model Jacobian,
    or whose field fails the check. STOP_TCM2_GATED: the gate refused the field (counted)."""
    t = row[SAMPLE_T]
    held[cv.HELD_SEEN_TCM2] = t
    tf = cv.predict_to(par, mem, held, t, tf, conf[cv.CONF_TOLERANCE], model)
    flags = int(row[SAMPLE_FLAGS])
    f = SAMPLE_FIELD
    b0, b1, b2 = row[f], row[f + 1], row[f + 2]
    if flags & TCM2_FIELD:
        held[cv.HELD_HAVE_FIELD] = 1.0
        held[cv.HELD_FIELD], held[cv.HELD_FIELD + 1], held[cv.HELD_FIELD + 2] = b0, b1, b2
    xn, _, _, _, _, carry, _ = lay.unpack(mem)
    if not whole or not flags & TCM2_FIELD or (model and (not flags & TCM2_TILT
                                                          or carry[lay.CARRY_JAC_AGE] == math.inf)):
        return STOP_TCM2, tf
    hb = lay.NOM_MAG_BIAS
    k0, k1, k2 = qk.down_axis(xn[lay.NOM_QUATERNION:lay.NOM_QUATERNION + 4])
    s = cv.HELD_SITE_FIELD
    if upd.field_check(b0 - xn[hb], b1 - xn[hb + 1], b2 - xn[hb + 2], k0, k1, k2,
                       held[s], held[s + 1], held[s + 2], held[s + 3]) != upd.FIELD_FITS:
        return STOP_TCM2, tf
    m, nis, thr, ok = upd.update(upd.UPDATE_MAGNETOMETER, par, mem, b0, b1, b2, 0.0, 0.0, 0.0, 0.0, 0, False)
    cv.record(held, cv.AID_MAGNETOMETER, m, nis, thr, ok)
    if not ok:
        return STOP_TCM2_GATED, tf
    if model:
        m, nis, thr, ok = upd.update(upd.UPDATE_INCLINOMETER, par, mem, row[SAMPLE_PITCH], row[SAMPLE_ROLL],
                                     0.0, 0.0, 0.0, 0.0, 0.0, 0, False)
        cv.record(held, cv.AID_INCLINOMETER, m, nis, thr, ok)
    k = int(held[cv.HELD_TCM2_DONE_N])
    held[cv.HELD_TCM2_DONE + 2 * k] = row[SAMPLE_REF]
    held[cv.HELD_TCM2_DONE + 2 * k + 1] = t
    held[cv.HELD_TCM2_DONE_N] = k + 1
    return DONE, tf


@jit
def run(par, mem, conf, held, rb, rows, j, block, n, tf, flags):
    """Push rows[j:] and process what the buffer releases (module docstring); rows go to
    block[n:]. Returns (DONE or a STOP_*, the next row to push, the rows written, the filter
    time). The caller makes room in block for every row pushed and buffered, plus one."""
    initialised = (flags & RUN_INITIALISED) != 0
    model = (flags & RUN_MODEL) != 0
    live = (flags & RUN_LIVE) != 0
    flush = (flags & RUN_FLUSH) != 0
    tcm2 = (flags & RUN_TCM2) != 0
    out = held[cv.HELD_OUT:cv.HELD_OUT + SAMPLE_WIDTH]
    mflag = cv.CONV_MODEL if model else 0
    while True:
        while releasable(conf, held, rb, flush):
            h = int(held[cv.HELD_HEAD])
            t = rb[h, SAMPLE_T]
            kind = int(rb[h, SAMPLE_KIND])
            if initialised and t < tf - 1e-9:
                pop(held, rb, out)
                held[cv.COUNT_LATE] += 1.0
                if kind == KIND_TCM2:     # Python lets go of its object
                    return STOP_TCM2_LATE, j, n, tf
                continue
            if kind == KIND_IMU:
                if not initialised:
                    pop(held, rb, out)
                    return STOP_IMU, j, n, tf
                if cv.thrust_fresh(conf, held, t) != model:
                    out[SAMPLE_T] = t
                    return STOP_MODE, j, n, tf
                pop(held, rb, out)
                held[cv.HELD_SEEN_IMU] = t
                g, f = SAMPLE_GYRO, SAMPLE_SPECIFIC_FORCE
                status, tf = cv.conversion(par, mem, conf, held, block, n, t, tf, int(out[SAMPLE_FLAGS]) | mflag,
                                           out[g], out[g + 1], out[g + 2], out[f], out[f + 1], out[f + 2],
                                           out[SAMPLE_TEMPERATURE])
                if status != cv.EMIT_OK:
                    held[cv.HELD_OUT_STATUS] = status
                    return STOP_STATUS, j, n, tf
                n += 1
                if live:
                    return STOP_ROW, j, n, tf
            elif kind == KIND_THRUST:
                pop(held, rb, out)
                on = (int(out[SAMPLE_FLAGS]) & THRUST_ON) != 0
                held[cv.HELD_HAVE_THRUST] = 1.0
                held[cv.HELD_THRUST_T] = t
                held[cv.HELD_THRUST_ON] = 1.0 if on else 0.0
                for k in range(5):
                    held[cv.HELD_FORCE_CMD + k] = out[SAMPLE_FORCE + k] if on else 0.0
            elif kind == KIND_DEPTH:
                pop(held, rb, out)
                if initialised:
                    code, tf = release_depth(par, mem, conf, held, t, int(out[SAMPLE_FLAGS]), out[SAMPLE_DEPTH], tf, model)
                    if code != DONE:
                        return code, j, n, tf
            elif initialised:
                if tcm2 and held[cv.HELD_TCM2_DONE_N] == cv.TCM2_DONE_MAX:
                    return STOP_TCM2_DONE, j, n, tf
                pop(held, rb, out)
                code, tf = release_tcm2(par, mem, conf, held, out, tf, model, tcm2)
                if code != DONE:
                    return code, j, n, tf
            else:
                pop(held, rb, out)
                return STOP_TCM2, j, n, tf
        if j >= rows.shape[0]:
            return DONE, j, n, tf
        if not math.isfinite(rows[j, SAMPLE_T]):   # it would never be released, nor what is behind it
            held[cv.COUNT_BAD_TIME] += 1.0
        elif not push(held, rb, rows[j]):
            return STOP_FULL, j, n, tf
        j += 1
