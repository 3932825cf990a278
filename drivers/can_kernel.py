"""The CAN decoder's state machine, compiled (numba): decoded frame signals in, sample values
out. The one implementation behind :class:`drivers.can_decoder.CanDecoder`: the live driver
runs it one frame at a time, the replay a whole capture per call.

What it decides is documented where it was decided: conversion grouping, gaps, late and
duplicate frames, restarts, validity, clipping and calibration in drivers/motionpak.py;
the depth formula, surface zero and DEPTH gaps in drivers/depth.py; the thrust model in
drivers/thrust.py; the heartbeat and the frame checks in drivers/can_decoder.py. Those
modules turn the configuration into the parameter arrays here and the output rows into
gateway.contract.schema samples.

Everything is in flat arrays (numba caches plain functions, not classes), passed as
``state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events,
events_f, counts`` (each function takes the ones it uses; ``_f`` / ``_t`` the float64
companion of an int64 array):

- ``params`` / ``params_i``: float / int parameters (PARAM_* / IPARAM_*), set from the
  configuration and gateway.contract.icd (ICD constants included, so that a cached compile never
  holds a stale one); ``state`` / ``state_f``: int / float scalar state (S_* / F_*);
- ``conv``, ``conv_t``: the conversions still open (CONV_*), pending (frames in, not yet
  published) and missing (seq skipped, may still come reordered), one unsorted row each;
- ``recent``, ``recent_t``: the last ``RECENT_KEEP`` published conversions (RECENT_*), a
  ring in publication order (which is index order);
- ``out``, ``out_f``: the samples released (O_*), one row each, in release order (kind,
  index of the frame that released it, then the values); ``events``, ``events_f``: rejects
  and log notes (E_*, formatted in Python); ``counts``: counter increments (C_*).

No fastmath and no contraction: the live and the batch path, on any machine, give the same
floats. A step that needs more table or output room than is left returns early; the caller
grows the arrays and calls again from that frame.

Compile time (a fresh clone compiles once, ~6-9 s; later imports load the cache, ~0.5 s):
each function is compiled once for its explicit signature and costs with the arrays it
takes; no slicing (numba's slice code is slow to compile); ``error_model="numpy"`` (no
zero-division checks: every divisor is a positive configured period, scale or count).
Calls pass the arrays on without reference counting (:func:`_options`); even so the hot
path tests cheaply first (:func:`_head_ready`) and the MotionPak frames end with the small
:func:`_clock` step rather than the call with every array.
"""
from __future__ import annotations

import numpy as np
from numba import njit
from numba import types as nt

import gateway.contract.kernel_cache  # noqa: F401  (before any kernel: numba's cache keyed by every kernel source)

# ---------------------------------------------------------------- codes shared with Python

OP_FRAMES, OP_TICK, OP_FLUSH = 0, 1, 2
KIND_DATA, KIND_ERROR, KIND_REMOTE, KIND_EXTENDED, KIND_FD, KIND_BAD_TS, KIND_UNDECODABLE = 0, 1, 2, 3, 4, 5, 6
O_MP, O_DEPTH, O_THRUST = 0, 1, 2
NODE_STATES = ("unknown", "boot_up", "operational", "pre_operational", "lost")
N_UNKNOWN, N_BOOT_UP, N_OPERATIONAL, N_PRE_OPERATIONAL, N_LOST = range(5)
RECENT_KEEP = 64      # published conversions remembered (late/duplicate detection, depth cross-check)
SEQ_MODULO = 256      # seq & 255 is seq % 256 for any int (also negative ones)

COUNTERS = (
    "frames", "frames_0x181", "frames_0x281", "frames_0x381", "frames_0x481", "frames_0x210", "frames_0x701",
    "published", "heartbeats", "adc1_recovered", "adc1_lost", "adc1_restarts",
    "mp_conversions_started", "mp_conversions_reordered", "mp_gaps", "mp_ref_faults",
    "mp_status_clip_inconsistent", "mp_vref_faults", "mp_temperature_clipped", "mp_gyro_clipped_conversions",
    "mp_accel_clipped_conversions", "mp_partial_conversions", "mp_frames_missing", "mp_conversions",
    "mp_invalid_conversions",
    "depth_out_of_span", "depth_clipped", "depth_zero_refused", "depth_zero_taken", "depth_samples",
    "depth_invalid", "depth_gaps", "depth_off_cadence",
    "thrust_gaps", "thrust_unknown_flag_bits", "thrust_samples")
(C_FRAMES, C_F181, C_F281, C_F381, C_F481, C_F210, C_F701,
 C_PUBLISHED, C_HEARTBEATS, C_ADC1_RECOVERED, C_ADC1_LOST, C_ADC1_RESTARTS,
 C_MP_STARTED, C_MP_REORDERED, C_MP_GAPS, C_MP_REF_FAULTS,
 C_MP_CLIP_INCONSISTENT, C_MP_VREF_FAULTS, C_MP_TEMP_CLIPPED, C_MP_GYRO_CLIPPED,
 C_MP_ACCEL_CLIPPED, C_MP_PARTIAL, C_MP_FRAMES_MISSING, C_MP_CONVERSIONS,
 C_MP_INVALID,
 C_D_OUT_OF_SPAN, C_D_CLIPPED, C_D_ZERO_REFUSED, C_D_ZERO_TAKEN, C_D_SAMPLES,
 C_D_INVALID, C_D_GAPS, C_D_OFF_CADENCE,
 C_T_GAPS, C_T_UNKNOWN_FLAGS, C_T_SAMPLES) = range(len(COUNTERS))
# counts rows: increments since the last drain, touched since then (0/1), the codes touched
# (S_NORD of them, in the order of their first touch), and their increments in that order
# (written when a call returns), so that Python reads only those. Python sets S_CLEAR once it
# has read the counters, outputs and events; the next call starts them afresh.
C_ROWS = 4

# events row: code, frame index, a, b, c, d, e, f, g; events_f row: x, y. Formatted by
# drivers.can_decoder.
(E_BAD_TS, E_ERROR_FRAME, E_REMOTE, E_EXTENDED, E_FD, E_UNKNOWN_ID, E_BAD_DLC, E_HB_BAD_STATE,
 E_MP_DUPLICATE, E_MP_LATE, E_D_BAD_EXCITATION, E_D_DUPLICATE, E_D_LATE, E_T_OUT_OF_RANGE,
 E_ADC1_BACK, E_ADC1_LOST, E_RESTART, E_GAP_DIRECT, E_GAP, E_ZERO_REFUSED, E_UNDECODABLE) = range(21)
E_WIDTH, EF_WIDTH = 9, 2
NA, NA_F = 0, 0.0     # an event field the event does not use
RESTART_STATUS_BIT, RESTART_BOOT_UP = 0, 1

# ---------------------------------------------------------------- array layouts

# state: int64 scalar state
(S_HAS_LAST, S_LAST_INDEX, S_LAST_SEQ, S_FRESH, S_BOOTED, S_NT, S_NP, S_RN, S_RHEAD, S_HAS_TEMP,
 S_D_HAS_LAST, S_D_LAST_SEQ, S_D_ZERO_EST, S_D_ZERO_N, S_T_HAS_LAST, S_T_LAST_SEQ,
 S_NODE_LOST, S_NODE_STATE, S_HAS_HB, S_HAS_FIRST, S_NORD, S_NOUT, S_NEV, S_FRAME, S_CLEAR) = range(25)
S_SIZE = 32
# state_f: float64 scalar state
(F_MP_NOW, F_LAST_T, F_LAST_TEMP, F_D_LAST_T, F_D_ZERO_M, F_D_ZERO_SUM, F_HB_LAST, F_FIRST_T,
 F_NOW) = range(9)
F_SIZE = 16
# params: float64 parameters
(PARAM_PERIOD, PARAM_TIMEOUT, PARAM_LATENCY, PARAM_SAME_CONV_S, PARAM_K_GYRO, PARAM_K_ACCEL, PARAM_K_VOLT,
 PARAM_T0_C, PARAM_K_TEMP, PARAM_VREF_MIN, PARAM_VREF_MAX, PARAM_HB_TIMEOUT,
 PARAM_D_LATENCY, PARAM_ADC_FS_V, PARAM_D_NOMINAL_EXC, PARAM_D_DIVIDER, PARAM_D_FS_PA, PARAM_D_OUT_LO,
 PARAM_D_OUT_HI, PARAM_D_MIN_V, PARAM_D_RHO_G, PARAM_D_BIAS, PARAM_D_ZERO_MAX, PARAM_D_PERIOD, PARAM_D_DUP_S,
 PARAM_D_LATE_S, PARAM_F_FWD, PARAM_F_REV,
 PARAM_GK, _PARAM_GK1, _PARAM_GK2, PARAM_GB, _PARAM_GB1, _PARAM_GB2,
 PARAM_AK, _PARAM_AK1, _PARAM_AK2, PARAM_AB, _PARAM_AB1, _PARAM_AB2) = range(40)
PARAM_GSINV = 40                     # S^-1 of the gyro, row-major (9)
PARAM_ASINV = PARAM_GSINV + 9        # S^-1 of the accelerometer (9)
PARAM_SIZE = PARAM_ASINV + 9
# params_i: int64 parameters
(IPARAM_WINDOW, IPARAM_N_ZERO, IPARAM_G_IDENT, IPARAM_A_IDENT, IPARAM_G_NEEDS_T, IPARAM_A_NEEDS_T,
 IPARAM_ID_GYRO, IPARAM_ID_ACCEL, IPARAM_ID_AUX, IPARAM_ID_DEPTH, IPARAM_ID_THRUST, IPARAM_ID_HB,
 IPARAM_LEN_GYRO, IPARAM_LEN_ACCEL, IPARAM_LEN_AUX, IPARAM_LEN_DEPTH, IPARAM_LEN_THRUST, IPARAM_LEN_HB,
 IPARAM_ST_CLIPPED, IPARAM_ST_REF_FAULT, IPARAM_ST_FIRST, IPARAM_COUNT_MAX, IPARAM_DEPTH_EVERY, IPARAM_DEPTH_SLOTS,
 IPARAM_T_MIN, IPARAM_T_MAX, IPARAM_FL_ENABLED, IPARAM_FL_ESTOP,
 IPARAM_NMT_BOOT_UP, IPARAM_NMT_OPERATIONAL, IPARAM_NMT_PRE_OPERATIONAL, IPARAM_GDEP) = range(32)
IPARAM_ADEP = IPARAM_GDEP + 9
IPARAM_SIZE = IPARAM_ADEP + 9
# conv: open conversions: index, state (pending / missing), seq, mask, restart, then per frame
# kind k (GYRO, ACCEL, AUX) at CONV_FRAMES + 4k: three counts and the status. conv_t: the
# earliest receive time of a pending one, the receive time a missing one was found missing at.
CONV_IDX, CONV_STATE, CONV_SEQ, CONV_MASK, CONV_RESTART, CONV_FRAMES = 0, 1, 2, 3, 4, 5
CONV_WIDTH = CONV_FRAMES + 12
PENDING, MISSING = 1, 2
# recent: published: index, seq, mask, valid, restart. recent_t: the earliest receive time.
RECENT_IDX, RECENT_SEQ, RECENT_MASK, RECENT_VALID, RECENT_RESTART = 0, 1, 2, 3, 4
RECENT_WIDTH = 5
# out: one row per sample: kind, frame, then (out_f: the floats)
#   MotionPak: seq, mask, gyro clip bits, accel clip bits, valid, partial, restart;
#              out_f t_s, rate xyz, force xyz (calibrated), temperature, vref
#   depth:     seq, valid, clipped; out_f t_s, depth_m, pressure_pa, excitation_v
#   thrust:    seq, demand x5, enabled, estop; out_f t_s, force x5
O_KIND, O_FRAME, O_SEQ = 0, 1, 2
O_MP_MASK, O_MP_GCLIP, O_MP_ACLIP, O_MP_VALID, O_MP_PARTIAL, O_MP_RESTART = 3, 4, 5, 6, 7, 8
O_D_VALID, O_D_CLIPPED = 3, 4
O_T_DEMAND, O_T_ENABLED, O_T_ESTOP = 3, 8, 9
O_WIDTH, OF_WIDTH = 10, 9
# The most events one step can add besides one per open conversion.
EV_MARGIN = 16

# Explicit signatures: one compile per function (numba would otherwise specialise a helper
# for every literal argument it is called with), done at import or loaded from the cache.
I1, I2 = nt.int64[::1], nt.int64[:, ::1]
F1, F2 = nt.float64[::1], nt.float64[:, ::1]
i8, f8, b1 = nt.int64, nt.float64, nt.boolean
# state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events, events_f, counts
ST = (I1, F1, F1, I1, I2, F1, I2, F1, I2, F2, I2, F2, I2)


def _options() -> dict:
    """Compile options of every function here. No reference-counting runtime (``_nrt``): the
    kernel allocates nothing, and without it a call does not incref and decref each array it
    passes on (atomic operations, most of a frame's time otherwise). numba calls the option
    private; should a version refuse it, the kernel still works, slower."""
    opts = {"cache": True, "error_model": "numpy", "_nrt": False}
    try:
        njit(nt.void(), **opts)(_probe)  # compiled (or loaded from the cache) now
    except Exception:  # pragma: no cover (a numba without the option)
        del opts["_nrt"]
    return opts


def _probe():
    pass


OPTIONS = _options()


def _jit(restype, *argtypes):
    """An internal function: compiled for its signature, no Python entry point (the
    wrapper that unboxes the arrays from Python costs as much to compile as the code)."""
    return njit(restype(*argtypes), no_cpython_wrapper=True, no_cfunc_wrapper=True, **OPTIONS)


def _entry(restype, *argtypes):
    """A function Python calls."""
    return njit(restype(*argtypes), no_cfunc_wrapper=True, **OPTIONS)


# ================================================================= small helpers

@_jit(nt.void, I1, I2, i8, i8)
def _count(state, counts, code, n):
    counts[0, code] += n
    if counts[1, code] == 0:
        counts[1, code] = 1
        counts[2, state[S_NORD]] = code
        state[S_NORD] += 1


@_jit(i8, I1, I2, F2, i8, i8, i8, i8, f8, f8)
def _event(state, events, events_f, code, a, b, c, x, y):
    n = state[S_NEV]
    events[n, 0] = code
    events[n, 1] = state[S_FRAME]
    events[n, 2] = a
    events[n, 3] = b
    events[n, 4] = c
    events_f[n, 0] = x
    events_f[n, 1] = y
    state[S_NEV] = n + 1
    return n


@_jit(i8, I1, I2, i8, i8)
def _out(state, out, kind, seq):
    """A new output row of this kind; returns it."""
    n = state[S_NOUT]
    out[n, O_KIND] = kind
    out[n, O_FRAME] = state[S_FRAME]
    out[n, O_SEQ] = seq
    state[S_NOUT] = n + 1
    return n


@_jit(b1, i8, i8)
def _rail(count, cmax):
    """At full scale: +/-32767 or -32768 (gateway.contract.icd.at_full_scale)."""
    return count >= cmax or count <= -cmax


@_jit(i8, i8, f8, i8, f8, f8)
def _seq_advance(last_seq, last_t, seq, t, period_s):
    """Conversions from last_seq forward to seq (1 = the next one), 8-bit wrap resolved:
    (seq - last_seq) mod 256 plus as many whole wraps as the elapsed receive time says."""
    d = (seq - last_seq) & 255
    dt = t - last_t     # (receive times are finite: a frame without one is rejected before)
    if dt > 0:
        r = np.rint((dt / period_s - d) / SEQ_MODULO)  # the nearest whole number of wraps
        if r > 0:
            if r > 1e15:  # beyond any capture: keeps the int64 below defined
                r = 1e15
            d += SEQ_MODULO * np.int64(r)
    return d


# ================================================================= MotionPak tables

@_jit(i8, I1, I2, i8)
def _find(state, conv, idx):
    """Row of an open (pending or missing) conversion, or -1."""
    for k in range(state[S_NT]):
        if conv[k, CONV_IDX] == idx:
            return k
    return -1


@_jit(i8, I1, I2, i8)
def _find_recent(state, recent, idx):
    """Ring slot of a recently published conversion, or -1 (newest first)."""
    head = state[S_RHEAD]
    for j in range(state[S_RN]):
        k = (head - 1 - j) % RECENT_KEEP
        if recent[k, RECENT_IDX] == idx:
            return k
    return -1


@_jit(nt.void, I1, I2, F1, i8)
def _drop(state, conv, conv_t, k):
    last = state[S_NT] - 1
    if conv[k, CONV_STATE] == PENDING:
        state[S_NP] -= 1
    if k != last:
        for j in range(CONV_WIDTH):
            conv[k, j] = conv[last, j]
        conv_t[k] = conv_t[last]
    state[S_NT] = last


@_jit(i8, I1, I2, F1, i8, i8, i8, f8, b1)
def _open(state, conv, conv_t, idx, open_as, seq, t, restart):
    k = state[S_NT]
    for j in range(CONV_WIDTH):
        conv[k, j] = 0
    conv[k, CONV_IDX] = idx
    conv[k, CONV_STATE] = open_as
    conv[k, CONV_SEQ] = seq
    conv[k, CONV_RESTART] = 1 if restart else 0
    conv_t[k] = t
    state[S_NT] = k + 1
    if open_as == PENDING:
        state[S_NP] += 1
    return k


@_jit(i8, I1, F1, I1, I2, F1, I2, F1, i8, f8)
def _locate(state, params, params_i, conv, conv_t, recent, recent_t, seq, t):
    """The index of a known (pending, missing or recently published) conversion, or -1."""
    if state[S_HAS_LAST] == 0:
        return -1
    back = (state[S_LAST_SEQ] - seq) & 255
    if back > params_i[IPARAM_WINDOW]:
        return -1
    idx = state[S_LAST_INDEX] - back
    k = _find(state, conv, idx)
    if k >= 0:
        t0 = conv_t[k]
    else:
        k = _find_recent(state, recent, idx)
        if k < 0:
            return -1
        t0 = recent_t[k]
    # The same seq a wrap later is another conversion.
    if abs(t - t0) < params[PARAM_SAME_CONV_S]:
        return idx
    return -1


@_jit(i8, I1, F1, F1, I1, I2, F1, I2, F2, I2, i8, f8)
def _new_index(state, state_f, params, params_i, conv, conv_t, events, events_f, counts, seq, t):
    if state[S_HAS_LAST] == 0:
        idx = state[S_FRESH] + seq
    else:
        last = state[S_LAST_INDEX]
        adv = _seq_advance(state[S_LAST_SEQ], state_f[F_LAST_T], seq, t, params[PARAM_PERIOD])
        if adv == 0:  # same seq, no time passed, not known: only after timestamps ran backwards
            adv = SEQ_MODULO
        idx = last + adv
        window = params_i[IPARAM_WINDOW]
        # Recent ones may still come (reordering); older ones are gone for good.
        for j in range(max(last + 1, idx - window), idx):
            _open(state, conv, conv_t, j, MISSING, 0, t, False)
        direct = max(0, adv - 1 - window)
        if direct:
            _count(state, counts, C_MP_GAPS, direct)
            _event(state, events, events_f, E_GAP_DIRECT, direct, seq, NA, NA_F, NA_F)
    state[S_HAS_LAST] = 1
    state[S_LAST_INDEX] = idx
    state[S_LAST_SEQ] = seq
    state_f[F_LAST_T] = t
    return idx


@_jit(nt.Tuple((i8, b1)), I1, F1, I1, I2, F2, I2, i8, i8, i8, b1, f8)
def _triad(state, params, params_i, conv, out_f, counts, k, kind, row, has_temp, temp_c):
    """One instrument (0 gyro, 1 accel) of conversion row k into output row ``row``: the
    nominal reading, or true = S^-1 (reading - k T - b) when the calibration is not the
    identity (drivers.motionpak). Returns (clipped output axes as bits, needs a temperature
    it has not)."""
    base = CONV_FRAMES + 4 * kind
    n0, n1, n2, status = conv[k, base], conv[k, base + 1], conv[k, base + 2], conv[k, base + 3]
    cmax = params_i[IPARAM_COUNT_MAX]
    r0, r1, r2 = _rail(n0, cmax), _rail(n1, cmax), _rail(n2, cmax)
    raw = -1
    if r0 or r1 or r2:
        raw = (1 if r0 else 0) | (2 if r1 else 0) | (4 if r2 else 0)
    elif status & params_i[IPARAM_ST_CLIPPED]:
        _count(state, counts, C_MP_CLIP_INCONSISTENT, 1)
        raw = 7
    scale = params[PARAM_K_GYRO] if kind == 0 else params[PARAM_K_ACCEL]
    col = 1 + 3 * kind
    v0, v1, v2 = n0 * scale, n1 * scale, n2 * scale
    if params_i[IPARAM_G_IDENT + kind]:
        out_f[row, col], out_f[row, col + 1], out_f[row, col + 2] = v0, v1, v2
    else:
        kb = PARAM_GK if kind == 0 else PARAM_AK
        bb = PARAM_GB if kind == 0 else PARAM_AB
        sb = PARAM_GSINV if kind == 0 else PARAM_ASINV
        # (without a temperature temp_c is 0: the sample is then marked invalid if k is not 0)
        u0 = v0 - params[kb] * temp_c - params[bb]
        u1 = v1 - params[kb + 1] * temp_c - params[bb + 1]
        u2 = v2 - params[kb + 2] * temp_c - params[bb + 2]
        for i in range(3):
            s = sb + 3 * i
            out_f[row, col + i] = params[s] * u0 + params[s + 1] * u1 + params[s + 2] * u2
    bits = 0
    if raw >= 0:
        # An output axis is clipped when it depends (through S^-1) on a clipped channel.
        dep = IPARAM_GDEP if kind == 0 else IPARAM_ADEP
        for i in range(3):
            for j in range(3):
                if params_i[dep + 3 * i + j] and raw & (1 << j):
                    bits |= 1 << i
    return bits, params_i[IPARAM_G_NEEDS_T + kind] != 0 and not has_temp


@_jit(b1, I1, I2, i8)
def _ref_fault(params_i, conv, k):
    """Status bit1 in any frame of conversion row k."""
    ref, mask = params_i[IPARAM_ST_REF_FAULT], conv[k, CONV_MASK]
    for kind in range(3):
        if mask & (1 << kind) and conv[k, CONV_FRAMES + 4 * kind + 3] & ref:
            return True
    return False


@_jit(nt.void, I1, F1, F1, I1, I2, F1, I2, F1, I2, F2, I2, i8)
def _sample(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, counts, k):
    """Pending row k -> one MotionPak output row (and the recent ring)."""
    mask = conv[k, CONV_MASK]
    cmax = params_i[IPARAM_COUNT_MAX]
    partial = mask != 7
    valid = True
    if _ref_fault(params_i, conv, k):
        valid = False
        _count(state, counts, C_MP_REF_FAULTS, 1)
    row = _out(state, out, O_MP, conv[k, CONV_SEQ])
    temp_c = np.nan
    vref_v = np.nan
    temp_ok = False
    if mask & 4:
        x = CONV_FRAMES + 8
        tc, vc, status = conv[k, x], conv[k, x + 1], conv[k, x + 3]
        vref_v = vc * params[PARAM_K_VOLT]
        temp_c = params[PARAM_T0_C] + tc * params[PARAM_K_TEMP]
        rail_t = _rail(tc, cmax)
        if status & params_i[IPARAM_ST_CLIPPED] and not (rail_t or _rail(vc, cmax)):
            _count(state, counts, C_MP_CLIP_INCONSISTENT, 1)
            rail_t = True
        if not (params[PARAM_VREF_MIN] <= vref_v <= params[PARAM_VREF_MAX]):
            valid = False
            _count(state, counts, C_MP_VREF_FAULTS, 1)
        if rail_t:
            valid = False  # temperature at a rail: a fault, not a temperature
            _count(state, counts, C_MP_TEMP_CLIPPED, 1)
        else:
            temp_ok = True
            state[S_HAS_TEMP] = 1
            state_f[F_LAST_TEMP] = temp_c
    has_t = temp_ok or state[S_HAS_TEMP] != 0
    t_cal = temp_c if temp_ok else state_f[F_LAST_TEMP]
    gbits = abits = 0
    bad_g = bad_a = False
    if mask & 1:
        gbits, bad_g = _triad(state, params, params_i, conv, out_f, counts, k, 0, row, has_t, t_cal)
    if mask & 2:
        abits, bad_a = _triad(state, params, params_i, conv, out_f, counts, k, 1, row, has_t, t_cal)
    if bad_g or bad_a:
        valid = False  # cannot compensate without a temperature
    if gbits:
        _count(state, counts, C_MP_GYRO_CLIPPED, 1)
    if abits:
        _count(state, counts, C_MP_ACCEL_CLIPPED, 1)
    if partial:
        _count(state, counts, C_MP_PARTIAL, 1)
        _count(state, counts, C_MP_FRAMES_MISSING, 3 - ((mask & 1) + ((mask >> 1) & 1) + ((mask >> 2) & 1)))
    _count(state, counts, C_MP_CONVERSIONS, 1)
    if not valid:
        _count(state, counts, C_MP_INVALID, 1)
    # Remember it (the ring drops the oldest).
    h = state[S_RHEAD]
    recent[h, RECENT_IDX] = conv[k, CONV_IDX]
    recent[h, RECENT_SEQ] = conv[k, CONV_SEQ]
    recent[h, RECENT_MASK] = mask
    recent[h, RECENT_VALID] = 1 if valid else 0
    recent[h, RECENT_RESTART] = conv[k, CONV_RESTART]
    recent_t[h] = conv_t[k]
    state[S_RHEAD] = (h + 1) % RECENT_KEEP
    if state[S_RN] < RECENT_KEEP:
        state[S_RN] += 1
    out_f[row, 0] = conv_t[k] - params[PARAM_LATENCY]
    out_f[row, 7] = temp_c
    out_f[row, 8] = vref_v
    out[row, O_MP_MASK] = mask
    out[row, O_MP_GCLIP] = gbits
    out[row, O_MP_ACLIP] = abits
    out[row, O_MP_VALID] = 1 if valid else 0
    out[row, O_MP_PARTIAL] = 1 if partial else 0
    out[row, O_MP_RESTART] = conv[k, CONV_RESTART]


@_jit(b1, I1, F1, I2, F1, f8)
def _head_ready(state, params, conv, conv_t, now):
    """Would :func:`_release` publish (or drop) anything now? (A cheap test before the call,
    which with all the arrays costs far more than the test.)"""
    if state[S_NT] == 0:
        return False
    k = 0
    for j in range(1, state[S_NT]):
        if conv[j, CONV_IDX] < conv[k, CONV_IDX]:
            k = j
    return now - conv_t[k] > params[PARAM_TIMEOUT] or (conv[k, CONV_STATE] == PENDING and conv[k, CONV_MASK] == 7)


@_jit(nt.void, *ST, f8)
def _release(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events, events_f,
             counts, now):
    """Publish in conversion order: a complete (or timed-out) head conversion goes, a missing
    head that timed out is a gap; stop at the first head still waiting."""
    timeout = params[PARAM_TIMEOUT]
    while state[S_NT] > 0:
        k = 0
        for j in range(1, state[S_NT]):
            if conv[j, CONV_IDX] < conv[k, CONV_IDX]:
                k = j
        if conv[k, CONV_STATE] == MISSING:
            if now - conv_t[k] > timeout:
                head = conv[k, CONV_IDX]
                _drop(state, conv, conv_t, k)
                _count(state, counts, C_MP_GAPS, 1)
                _event(state, events, events_f, E_GAP, head & 255, NA, NA, NA_F, NA_F)
                continue
            break
        if conv[k, CONV_MASK] == 7 or now - conv_t[k] > timeout:
            _sample(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, counts, k)
            _drop(state, conv, conv_t, k)
            continue
        break


@_jit(nt.void, *ST, i8)
def _resync(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events, events_f,
            counts, reason):
    """ADC1 restarted: publish what is pending, then track seq afresh from the next frame."""
    _release(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events, events_f,
             counts, np.inf)
    _count(state, counts, C_ADC1_RESTARTS, 1)
    _event(state, events, events_f, E_RESTART, reason, NA, NA, NA_F, NA_F)
    if state[S_HAS_LAST]:
        state[S_FRESH] = state[S_LAST_INDEX] + 2 * SEQ_MODULO
    state[S_HAS_LAST] = 0
    state[S_RN] = 0


@_jit(nt.void, *ST, i8, i8, i8, i8, i8, i8, i8, f8)
def _mp_add(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events, events_f,
            counts, kind, fid, seq, c0, c1, c2, status, t):
    if t > state_f[F_MP_NOW]:
        state_f[F_MP_NOW] = t
    idx = _locate(state, params, params_i, conv, conv_t, recent, recent_t, seq, t)
    first = (status & params_i[IPARAM_ST_FIRST]) != 0
    k = -1
    if idx >= 0 and first:
        k = _find(state, conv, idx)
        if k >= 0:
            restart = conv[k, CONV_STATE] == PENDING and conv[k, CONV_RESTART] != 0
        else:
            kr = _find_recent(state, recent, idx)
            restart = recent[kr, RECENT_RESTART] != 0
        if not restart:
            idx = -1  # bit2 on what looked like a known conversion: the node started again
    if idx < 0:
        if first and state[S_BOOTED] == 0:
            _resync(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events,
                    events_f, counts, RESTART_STATUS_BIT)
        idx = _new_index(state, state_f, params, params_i, conv, conv_t, events, events_f, counts, seq, t)
        restart = first or state[S_BOOTED] != 0
        state[S_BOOTED] = 0
        k = _open(state, conv, conv_t, idx, PENDING, seq, t, restart)
        _count(state, counts, C_MP_STARTED, 1)
    else:
        k = _find(state, conv, idx)
        if k >= 0 and conv[k, CONV_STATE] == MISSING:
            _drop(state, conv, conv_t, k)
            _count(state, counts, C_MP_REORDERED, 1)
            k = _open(state, conv, conv_t, idx, PENDING, seq, t, first)
        elif k < 0:  # published already
            kr = _find_recent(state, recent, idx)
            code = E_MP_DUPLICATE if recent[kr, RECENT_MASK] & (1 << kind) else E_MP_LATE
            _event(state, events, events_f, code, fid, seq, NA, NA_F, NA_F)
            if _head_ready(state, params, conv, conv_t, state_f[F_MP_NOW]):
                _release(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events,
                         events_f, counts, state_f[F_MP_NOW])
            return
    if conv[k, CONV_MASK] & (1 << kind):
        _event(state, events, events_f, E_MP_DUPLICATE, fid, seq, NA, NA_F, NA_F)
    else:
        base = CONV_FRAMES + 4 * kind
        conv[k, base] = c0
        conv[k, base + 1] = c1
        conv[k, base + 2] = c2
        conv[k, base + 3] = status
        conv[k, CONV_MASK] |= 1 << kind
        if t < conv_t[k]:
            conv_t[k] = t
    if _head_ready(state, params, conv, conv_t, state_f[F_MP_NOW]):
        _release(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events, events_f,
                 counts, state_f[F_MP_NOW])


# ================================================================= depth

@_jit(b1, I1, F1, F1, I1, I2, F2, I2, i8, f8)
def _depth_track(state, state_f, params, params_i, events, events_f, counts, seq, t):
    """Count lost DEPTH frames; False for a duplicate or out-of-order one."""
    if state[S_D_HAS_LAST] == 0:
        state[S_D_HAS_LAST] = 1
        state[S_D_LAST_SEQ] = seq
        state_f[F_D_LAST_T] = t
        return True
    last, last_t = state[S_D_LAST_SEQ], state_f[F_D_LAST_T]
    every = params_i[IPARAM_DEPTH_EVERY]
    back = (last - seq) & 255
    if back == 0 and abs(t - last_t) < params[PARAM_D_DUP_S]:
        _event(state, events, events_f, E_D_DUPLICATE, seq, NA, NA, NA_F, NA_F)
        return False
    if 0 < back <= every and t - last_t < params[PARAM_D_LATE_S]:
        _event(state, events, events_f, E_D_LATE, seq, last, NA, NA_F, NA_F)
        return False
    adv = _seq_advance(last, last_t, seq, t, params[PARAM_D_PERIOD])
    if adv == 0:
        adv = SEQ_MODULO
    skipped = adv - 1
    lost = (skipped // SEQ_MODULO) * params_i[IPARAM_DEPTH_SLOTS]
    for j in range(1, skipped % SEQ_MODULO + 1):
        if ((last + j) & 255) % every == 0:
            lost += 1
    if lost:
        _count(state, counts, C_D_GAPS, lost)
    if seq % every:
        _count(state, counts, C_D_OFF_CADENCE, 1)  # the ICD sends DEPTH only on seq % 5 == 0
    state[S_D_LAST_SEQ] = seq
    state_f[F_D_LAST_T] = t
    return True


@_jit(nt.void, *ST, i8, i8, i8, i8, f8)
def _depth_add(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events, events_f,
               counts, seq, p_counts, e_counts, status, t):
    # The same conversion's MotionPak frames: their validity and sample time, if seen.
    known, conv_valid, conv_time = False, False, 0.0
    idx = _locate(state, params, params_i, conv, conv_t, recent, recent_t, seq, t)
    if idx >= 0:
        kr = _find_recent(state, recent, idx)
        if kr >= 0:
            known, conv_valid, conv_time = True, recent[kr, RECENT_VALID] != 0, recent_t[kr] - params[PARAM_LATENCY]
        else:
            k = _find(state, conv, idx)
            if conv[k, CONV_STATE] == PENDING:
                known, conv_valid = True, not _ref_fault(params_i, conv, k)
                conv_time = conv_t[k] - params[PARAM_LATENCY]
    if status & params_i[IPARAM_ST_FIRST]:
        state[S_D_HAS_LAST] = 0  # ADC1 restarted: seq starts again (the zero stays)
    if not _depth_track(state, state_f, params, params_i, events, events_f, counts, seq, t):
        return
    exc_v = e_counts * params[PARAM_ADC_FS_V] / 32768.0
    p_v = p_counts * params[PARAM_ADC_FS_V] / 32768.0
    if not exc_v > 0.0:
        _event(state, events, events_f, E_D_BAD_EXCITATION, seq, NA, NA, exc_v, NA_F)
        return
    cmax = params_i[IPARAM_COUNT_MAX]
    clipped = _rail(p_counts, cmax) or _rail(e_counts, cmax) or (status & params_i[IPARAM_ST_CLIPPED]) != 0
    # p = 5 bar * (V_p * 5.0 / (2 * V_exc) - 0.5) / 4.0, ratiometric (gateway.contract.icd)
    ratio = p_v * params[PARAM_D_NOMINAL_EXC] / (params[PARAM_D_DIVIDER] * exc_v)
    pressure_pa = params[PARAM_D_FS_PA] * (ratio - 0.5) / 4.0
    out_v = 4.0 * pressure_pa / params[PARAM_D_FS_PA] + params[PARAM_D_MIN_V]
    valid = not (status & params_i[IPARAM_ST_REF_FAULT]) and not (known and not conv_valid) and not clipped
    if not (params[PARAM_D_OUT_LO] <= out_v <= params[PARAM_D_OUT_HI]):
        valid = False
        _count(state, counts, C_D_OUT_OF_SPAN, 1)
    if clipped:
        _count(state, counts, C_D_CLIPPED, 1)
    raw_m = pressure_pa / params[PARAM_D_RHO_G]
    if state[S_D_ZERO_EST] == 0 and valid:
        # The surface zero: the mean of the first n usable readings (a running sum).
        state_f[F_D_ZERO_SUM] += raw_m
        state[S_D_ZERO_N] += 1
        if state[S_D_ZERO_N] >= params_i[IPARAM_N_ZERO]:
            mean = state_f[F_D_ZERO_SUM] / state[S_D_ZERO_N]
            state_f[F_D_ZERO_SUM] = 0.0
            state[S_D_ZERO_N] = 0
            state[S_D_ZERO_EST] = 1
            if abs(mean) > params[PARAM_D_ZERO_MAX]:
                _count(state, counts, C_D_ZERO_REFUSED, 1)
                _event(state, events, events_f, E_ZERO_REFUSED, NA, NA, NA, mean, state_f[F_D_ZERO_M])
            else:
                state_f[F_D_ZERO_M] = mean
                _count(state, counts, C_D_ZERO_TAKEN, 1)
    if state[S_D_ZERO_EST] == 0:
        valid = False
        zero = state_f[F_D_ZERO_SUM] / state[S_D_ZERO_N] if state[S_D_ZERO_N] else state_f[F_D_ZERO_M]
    else:
        zero = state_f[F_D_ZERO_M]
    _count(state, counts, C_D_SAMPLES, 1)
    if not valid:
        _count(state, counts, C_D_INVALID, 1)
    row = _out(state, out, O_DEPTH, seq)
    out_f[row, 0] = conv_time if known else t - params[PARAM_D_LATENCY]
    out_f[row, 1] = raw_m - zero - params[PARAM_D_BIAS]
    out_f[row, 2] = pressure_pa
    out_f[row, 3] = exc_v
    out[row, O_D_VALID] = 1 if valid else 0
    out[row, O_D_CLIPPED] = 1 if clipped else 0


# ================================================================= thrust

@_jit(nt.void, I1, F1, I1, I2, F2, I2, F2, I2, I1, f8)
def _thrust_add(state, params, params_i, out, out_f, events, events_f, counts, v, t):
    seq, flags = v[5], v[6]
    for j in range(5):
        if not params_i[IPARAM_T_MIN] <= v[j] <= params_i[IPARAM_T_MAX]:
            n = _event(state, events, events_f, E_T_OUT_OF_RANGE, seq, v[0], v[1], NA_F, NA_F)
            events[n, 5], events[n, 6], events[n, 7] = v[2], v[3], v[4]
            return
    if state[S_T_HAS_LAST]:
        d = (seq - state[S_T_LAST_SEQ]) & 255
        if 1 < d < SEQ_MODULO // 2:
            _count(state, counts, C_T_GAPS, d - 1)
    state[S_T_HAS_LAST] = 1
    state[S_T_LAST_SEQ] = seq
    enabled = (flags & params_i[IPARAM_FL_ENABLED]) != 0
    estop = (flags & params_i[IPARAM_FL_ESTOP]) != 0
    if flags & ~(params_i[IPARAM_FL_ENABLED] | params_i[IPARAM_FL_ESTOP]):
        _count(state, counts, C_T_UNKNOWN_FLAGS, 1)
    row = _out(state, out, O_THRUST, seq)
    for j in range(5):
        f = 0.0
        if enabled and not estop:
            # F = F_fwd c|c| (c >= 0), F_rev c|c| (c < 0), c = demand / 100 in [-1, 1]
            c = min(max(v[j] / 100.0, -1.0), 1.0)
            f = (params[PARAM_F_FWD] if c >= 0 else params[PARAM_F_REV]) * c * abs(c)
        out_f[row, 1 + j] = f
        out[row, O_T_DEMAND + j] = v[j]
    out_f[row, 0] = t
    out[row, O_T_ENABLED] = 1 if enabled else 0
    out[row, O_T_ESTOP] = 1 if estop else 0
    _count(state, counts, C_T_SAMPLES, 1)


# ================================================================= decoder

@_jit(nt.void, *ST, i8, f8)
def _heartbeat(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events, events_f,
               counts, nmt_state, t):
    _count(state, counts, C_HEARTBEATS, 1)
    if state[S_HAS_HB] == 0 or t > state_f[F_HB_LAST]:
        state_f[F_HB_LAST] = t
    state[S_HAS_HB] = 1
    if state[S_NODE_LOST]:
        state[S_NODE_LOST] = 0
        _count(state, counts, C_ADC1_RECOVERED, 1)
        _event(state, events, events_f, E_ADC1_BACK, NA, NA, NA, NA_F, NA_F)
    if nmt_state == params_i[IPARAM_NMT_BOOT_UP]:
        state[S_NODE_STATE] = N_BOOT_UP
        state[S_D_HAS_LAST] = 0
        _resync(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events, events_f,
                counts, RESTART_BOOT_UP)
        state[S_BOOTED] = 1  # the next conversion is the first one
    elif nmt_state == params_i[IPARAM_NMT_OPERATIONAL]:
        state[S_NODE_STATE] = N_OPERATIONAL
    elif nmt_state == params_i[IPARAM_NMT_PRE_OPERATIONAL]:
        state[S_NODE_STATE] = N_PRE_OPERATIONAL
    else:
        _event(state, events, events_f, E_HB_BAD_STATE, nmt_state, NA, NA, NA_F, NA_F)


@_jit(nt.void, I1, F1, F1, I2, F2, I2, f8, i8)
def _clock(state, state_f, params, events, events_f, counts, t, n_out0):
    """The frame clock to t, node loss (no heartbeat for the timeout, counted from the last
    one or from the first frame), and the samples released since n_out0 counted."""
    if t > state_f[F_NOW]:
        state_f[F_NOW] = t
    if state[S_HAS_HB] or state[S_HAS_FIRST]:
        ref = state_f[F_HB_LAST] if state[S_HAS_HB] else state_f[F_FIRST_T]
        if state[S_NODE_LOST] == 0 and state_f[F_NOW] - ref > params[PARAM_HB_TIMEOUT]:
            state[S_NODE_LOST] = 1
            state[S_NODE_STATE] = N_LOST
            _count(state, counts, C_ADC1_LOST, 1)
            _event(state, events, events_f, E_ADC1_LOST, NA, NA, NA, state_f[F_NOW] - ref, NA_F)
    if state[S_NOUT] > n_out0:
        _count(state, counts, C_PUBLISHED, state[S_NOUT] - n_out0)


@_jit(nt.void, *ST, f8, i8)
def _after(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events, events_f, counts,
           t, n_out0):
    """After a frame that is not a MotionPak one (those release as they go), or a tick:
    advance the clock, expire partial conversions, detect node loss, count what left."""
    if t > state_f[F_NOW]:
        state_f[F_NOW] = t
    if state_f[F_NOW] > state_f[F_MP_NOW]:
        state_f[F_MP_NOW] = state_f[F_NOW]
    if _head_ready(state, params, conv, conv_t, state_f[F_MP_NOW]):
        _release(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events, events_f,
                 counts, state_f[F_MP_NOW])
    _clock(state, state_f, params, events, events_f, counts, t, n_out0)


@_jit(b1, I1, I1, I2, I2, I2, i8)
def _room(state, params_i, conv, out, events, n_release):
    """Enough table and output room for one more step releasing up to n_release conversions."""
    n_open = state[S_NT]
    window = params_i[IPARAM_WINDOW]
    return (conv.shape[0] >= n_open + window + 2 and out.shape[0] - state[S_NOUT] >= n_release + 2
            and events.shape[0] - state[S_NEV] >= n_open + window + EV_MARGIN)


@_jit(nt.void, I1, I2)
def _cleared(state, counts):
    """Counters, outputs and events read by Python (S_CLEAR): start them afresh."""
    if state[S_CLEAR]:
        for j in range(state[S_NORD]):
            counts[0, counts[2, j]] = 0
            counts[1, counts[2, j]] = 0
        state[S_NORD] = 0
        state[S_NOUT] = 0
        state[S_NEV] = 0
        state[S_CLEAR] = 0


@_jit(nt.void, I1, I2)
def _counted(state, counts):
    """The increments of the touched counters, in touch order (counts[3]), for Python."""
    for j in range(state[S_NORD]):
        counts[3, j] = counts[0, counts[2, j]]


@_entry(i8, i8, f8, i8, F1, I1, I1, I1, I2, *ST)
def run(op, now, start, frame_t, frame_id, frame_kind, frame_dlc, frame_signals, state, state_f, params, params_i,
        conv, conv_t, recent, recent_t, out, out_f, events, events_f, counts):
    """OP_FRAMES: frames start.. of the input rows (receive time, id, kind, DLC, raw signals);
    returns the index of the first frame not done (the input length when all are; less when
    the arrays need to grow first). OP_TICK: advance the clock to ``now`` without a frame.
    OP_FLUSH: end of input, publish everything pending. Both return 1 when done, 0 when the
    arrays need room first."""
    _cleared(state, counts)
    if op != OP_FRAMES:
        done = 0
        if _room(state, params_i, conv, out, events, state[S_NP]):
            if op == OP_TICK:
                _after(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events,
                       events_f, counts, now, state[S_NOUT])
            else:
                _release(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events,
                         events_f, counts, np.inf)
            done = 1
        _counted(state, counts)
        return done
    i = start
    while i < frame_t.shape[0] and _room(state, params_i, conv, out, events, state[S_NP] + 1):
        state[S_FRAME] = i
        t, fid, kind, dlc, v = frame_t[i], frame_id[i], frame_kind[i], frame_dlc[i], frame_signals[i]
        i += 1
        n0 = state[S_NOUT]
        _count(state, counts, C_FRAMES, 1)
        reject, b, c = -1, 0, 0
        if kind == KIND_DATA:
            key = -1
            for j in range(6):
                if fid == params_i[IPARAM_ID_GYRO + j]:
                    key = j
            if key < 0:
                reject = E_UNKNOWN_ID
            elif dlc != params_i[IPARAM_LEN_GYRO + key]:
                reject, b, c = E_BAD_DLC, dlc, params_i[IPARAM_LEN_GYRO + key]
            else:
                if state[S_HAS_FIRST] == 0:
                    state[S_HAS_FIRST] = 1
                    state_f[F_FIRST_T] = t
                _count(state, counts, C_F181 + key, 1)
                if key <= 2:  # GYRO, ACCEL: x y z seq status; AUX: temperature vref seq status
                    seq, c2, status = (v[3], v[2], v[4]) if key < 2 else (v[2], 0, v[3])
                    _mp_add(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events,
                            events_f, counts, key, fid, seq, v[0], v[1], c2, status, t)
                    _clock(state, state_f, params, events, events_f, counts, t, n0)
                    continue
                if key == 3:  # DEPTH: seq pressure excitation status
                    _depth_add(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f,
                               events, events_f, counts, v[0], v[1], v[2], v[3], t)
                elif key == 4:  # THRUST_CMD: t1..t5 seq flags
                    _thrust_add(state, params, params_i, out, out_f, events, events_f, counts, v, t)
                else:  # ADC1_HEARTBEAT: nmt_state
                    _heartbeat(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f,
                               events, events_f, counts, v[0], t)
        elif kind == KIND_BAD_TS:
            reject = E_BAD_TS
        elif kind == KIND_UNDECODABLE:  # id and DLC right, but the Python frame decode failed
            reject = E_UNDECODABLE
        else:  # error, remote, extended-id, FD: E_ERROR_FRAME .. E_FD
            reject = E_ERROR_FRAME + kind - KIND_ERROR
        if reject >= 0:
            _event(state, events, events_f, reject, fid, b, c, t, NA_F)
        if kind != KIND_BAD_TS:  # (a frame without a usable time does not move the clock)
            _after(state, state_f, params, params_i, conv, conv_t, recent, recent_t, out, out_f, events, events_f,
                   counts, t, n0)
    _counted(state, counts)
    return i


@njit(**OPTIONS)  # compiled at the first batch (the live driver never needs it)
def unpack(frame_id, frame_kind, frame_dlc, frame_bytes, layout_id, layout_len, layout, frame_signals):
    """Raw signals of each data frame whose id and DLC are the DBC's, from its bytes: for
    frame type j (id LID[j], LLEN[j] bytes), signal s at byte LAY[j, s, 0], LAY[j, s, 1] bytes
    little-endian, signed if LAY[j, s, 2] (a width of 0 ends the list)."""
    for i in range(frame_id.shape[0]):
        if frame_kind[i] != KIND_DATA:
            continue
        for j in range(layout_id.shape[0]):
            if frame_id[i] == layout_id[j]:
                if frame_dlc[i] == layout_len[j]:
                    for s in range(layout.shape[1]):
                        nb = layout[j, s, 1]
                        if nb == 0:
                            break
                        off = layout[j, s, 0]
                        x = np.int64(0)
                        for b in range(nb):
                            x |= np.int64(frame_bytes[i, off + b]) << (8 * b)
                        if layout[j, s, 2] and nb < 8 and x >> (8 * nb - 1):
                            x -= np.int64(1) << (8 * nb)
                        frame_signals[i, s] = x
                break
