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
``S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C`` (each function takes the ones it uses):

- ``P`` / ``Q``: float / int parameters, set from the configuration and gateway.contract.icd (ICD
  constants included, so that a cached compile never holds a stale one); ``S`` / ``F``:
  int / float scalar state;
- ``T``, ``TF``: the conversions still open, pending (frames in, not yet published) and
  missing (seq skipped, may still come reordered), one unsorted row each;
- ``R``, ``RF``: the last ``RECENT_KEEP`` published conversions, a ring in publication
  order (which is index order);
- ``O``, ``OF``: the samples released, one row each, in release order (kind, index of the
  frame that released it, then the values); ``E``, ``EF``: events (rejects and log notes,
  formatted in Python); ``C``: counter increments by code, in the order they were first
  touched (so that the ``Counter`` keys come in the order the pure-Python decoder made them).

Arithmetic follows the Python decoder operation for operation (no fastmath, no contraction),
so the values are the same floats. A step that needs more table or output room than is left
returns early; the caller grows the arrays and calls again from that frame.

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
K_DATA, K_ERROR, K_REMOTE, K_EXTENDED, K_FD, K_BAD_TS, K_UNDECODABLE = 0, 1, 2, 3, 4, 5, 6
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
# C rows: increments since the last drain, touched since then (0/1), the codes touched in the
# order of their first touch (S_NORD of them), and their increments in that order (written when
# a call returns). Python adds them to its Counter in that order, so a counter's key is made
# when the pure-Python decoder made it. Python sets S_CLEAR once it has read the counters,
# outputs and events; the next call starts them afresh.
C_ROWS = 4

# Events: E row code, frame index, a, b, c, d, e, f, g; EF row x, y. Formatted by can_decoder.
(E_BAD_TS, E_ERROR_FRAME, E_REMOTE, E_EXTENDED, E_FD, E_UNKNOWN_ID, E_BAD_DLC, E_HB_BAD_STATE,
 E_MP_DUPLICATE, E_MP_LATE, E_D_BAD_EXCITATION, E_D_DUPLICATE, E_D_LATE, E_T_OUT_OF_RANGE,
 E_ADC1_BACK, E_ADC1_LOST, E_RESTART, E_GAP_DIRECT, E_GAP, E_ZERO_REFUSED, E_UNDECODABLE) = range(21)
E_WIDTH, EF_WIDTH = 9, 2
RESTART_STATUS_BIT, RESTART_BOOT_UP = 0, 1

# ---------------------------------------------------------------- array layouts

# S: int64 scalar state
(S_HAS_LAST, S_LAST_INDEX, S_LAST_SEQ, S_FRESH, S_BOOTED, S_NT, S_NP, S_RN, S_RHEAD, S_HAS_TEMP,
 S_D_HAS_LAST, S_D_LAST_SEQ, S_D_ZERO_EST, S_D_ZERO_N, S_T_HAS_LAST, S_T_LAST_SEQ,
 S_NODE_LOST, S_NODE_STATE, S_HAS_HB, S_HAS_FIRST, S_NORD, S_NOUT, S_NEV, S_FRAME, S_CLEAR) = range(25)
S_SIZE = 32
# F: float64 scalar state
(F_MP_NOW, F_LAST_T, F_LAST_TEMP, F_D_LAST_T, F_D_ZERO_M, F_D_ZERO_SUM, F_HB_LAST, F_FIRST_T,
 F_NOW) = range(9)
F_SIZE = 16
# P: float64 parameters
(P_PERIOD, P_TIMEOUT, P_LATENCY, P_SAME_CONV_S, P_K_GYRO, P_K_ACCEL, P_K_VOLT, P_T0_C, P_K_TEMP,
 P_VREF_MIN, P_VREF_MAX, P_HB_TIMEOUT,
 P_D_LATENCY, P_ADC_FS_V, P_D_NOMINAL_EXC, P_D_DIVIDER, P_D_FS_PA, P_D_OUT_LO, P_D_OUT_HI, P_D_MIN_V,
 P_D_RHO_G, P_D_BIAS, P_D_ZERO_MAX, P_D_PERIOD, P_D_DUP_S, P_D_LATE_S,
 P_F_FWD, P_F_REV, P_GK, _P_GK1, _P_GK2, P_GB, _P_GB1, _P_GB2, P_AK, _P_AK1, _P_AK2,
 P_AB, _P_AB1, _P_AB2) = range(40)
P_SIZE = 40
# Q: int64 parameters
(Q_WINDOW, Q_N_ZERO, Q_G_IDENT, Q_A_IDENT, Q_G_NEEDS_T, Q_A_NEEDS_T,
 Q_ID_GYRO, Q_ID_ACCEL, Q_ID_AUX, Q_ID_DEPTH, Q_ID_THRUST, Q_ID_HB,
 Q_LEN_GYRO, Q_LEN_ACCEL, Q_LEN_AUX, Q_LEN_DEPTH, Q_LEN_THRUST, Q_LEN_HB,
 Q_ST_CLIPPED, Q_ST_REF_FAULT, Q_ST_FIRST, Q_COUNT_MAX, Q_DEPTH_EVERY, Q_DEPTH_SLOTS,
 Q_T_MIN, Q_T_MAX, Q_FL_ENABLED, Q_FL_ESTOP, Q_NMT_BOOT_UP, Q_NMT_OPERATIONAL, Q_NMT_PRE_OPERATIONAL,
 Q_GDEP) = range(32)
Q_ADEP = Q_GDEP + 9
Q_SIZE = Q_ADEP + 9
# T: open conversions: index, state (pending / missing), seq, mask, restart, then per frame kind
# k (GYRO, ACCEL, AUX) at T_FRAMES + 4k: three counts and the status. TF: the earliest receive
# time of a pending one, the receive time a missing one was found missing at.
T_IDX, T_STATE, T_SEQ, T_MASK, T_RESTART, T_FRAMES = 0, 1, 2, 3, 4, 5
T_WIDTH = T_FRAMES + 12
PENDING, MISSING = 1, 2
# R: published: index, seq, mask, valid, restart. RF: t_first.
R_IDX, R_SEQ, R_MASK, R_VALID, R_RESTART = 0, 1, 2, 3, 4
R_WIDTH = 5
# O: one row per sample: kind, frame, then
#   MotionPak: seq, mask, gyro clip bits, accel clip bits, valid, partial, restart;
#              OF t_s, rate xyz, force xyz (nominal, or reading - k T - b), temperature, vref
#   depth:     seq, valid, clipped; OF t_s, depth_m, pressure_pa, excitation_v
#   thrust:    seq, demand x5, enabled, estop; OF t_s, force x5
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
ST = (I1, F1, F1, I1, I2, F1, I2, F1, I2, F2, I2, F2, I2)   # S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C


def _options() -> dict:
    """Compile options of every function here. No reference-counting runtime (``_nrt``): the
    kernel allocates nothing, and without it a call no longer increfs and decrefs each array
    it passes on (atomic operations: they were most of a frame's time, 430 -> 125 ns). numba
    calls the option private; should a version refuse it, the kernel still works, slower."""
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
def _count(S, C, code, n):
    C[0, code] += n
    if C[1, code] == 0:
        C[1, code] = 1
        C[2, S[S_NORD]] = code
        S[S_NORD] += 1


@_jit(i8, I1, I2, F2, i8, i8, i8, i8, f8, f8)
def _event(S, E, EF, code, a, b, c, x, y):
    n = S[S_NEV]
    E[n, 0] = code
    E[n, 1] = S[S_FRAME]
    E[n, 2] = a
    E[n, 3] = b
    E[n, 4] = c
    EF[n, 0] = x
    EF[n, 1] = y
    S[S_NEV] = n + 1
    return n


@_jit(i8, I1, I2, i8, i8)
def _out(S, O, kind, seq):
    """A new output row of this kind; returns it."""
    n = S[S_NOUT]
    O[n, O_KIND] = kind
    O[n, O_FRAME] = S[S_FRAME]
    O[n, O_SEQ] = seq
    S[S_NOUT] = n + 1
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
    dt = t - last_t
    if period_s > 0 and np.isfinite(dt) and dt > 0:
        r = np.rint((dt / period_s - d) / SEQ_MODULO)  # Python's round(): half to even
        if r > 0:
            if r > 1e15:  # beyond any capture (and int64); Python would carry on with a big int
                r = 1e15
            d += SEQ_MODULO * np.int64(r)
    return d


# ================================================================= MotionPak tables

@_jit(i8, I1, I2, i8)
def _find(S, T, idx):
    """Row of an open (pending or missing) conversion, or -1."""
    for k in range(S[S_NT]):
        if T[k, T_IDX] == idx:
            return k
    return -1


@_jit(i8, I1, I2, i8)
def _find_recent(S, R, idx):
    """Ring slot of a recently published conversion, or -1 (newest first)."""
    head = S[S_RHEAD]
    for j in range(S[S_RN]):
        k = (head - 1 - j) % RECENT_KEEP
        if R[k, R_IDX] == idx:
            return k
    return -1


@_jit(nt.void, I1, I2, F1, i8)
def _drop(S, T, TF, k):
    last = S[S_NT] - 1
    if T[k, T_STATE] == PENDING:
        S[S_NP] -= 1
    if k != last:
        for j in range(T_WIDTH):
            T[k, j] = T[last, j]
        TF[k] = TF[last]
    S[S_NT] = last


@_jit(i8, I1, I2, F1, i8, i8, i8, f8, b1)
def _open(S, T, TF, idx, state, seq, t, restart):
    k = S[S_NT]
    for j in range(T_WIDTH):
        T[k, j] = 0
    T[k, T_IDX] = idx
    T[k, T_STATE] = state
    T[k, T_SEQ] = seq
    T[k, T_RESTART] = 1 if restart else 0
    TF[k] = t
    S[S_NT] = k + 1
    if state == PENDING:
        S[S_NP] += 1
    return k


@_jit(i8, I1, F1, I1, I2, F1, I2, F1, i8, f8)
def _locate(S, P, Q, T, TF, R, RF, seq, t):
    """The index of a known (pending, missing or recently published) conversion, or -1."""
    if S[S_HAS_LAST] == 0:
        return -1
    back = (S[S_LAST_SEQ] - seq) & 255
    if back > Q[Q_WINDOW]:
        return -1
    idx = S[S_LAST_INDEX] - back
    k = _find(S, T, idx)
    if k >= 0:
        t0 = TF[k]
    else:
        k = _find_recent(S, R, idx)
        if k < 0:
            return -1
        t0 = RF[k]
    # The same seq a wrap later is another conversion.
    if abs(t - t0) < P[P_SAME_CONV_S]:
        return idx
    return -1


@_jit(i8, I1, F1, F1, I1, I2, F1, I2, F2, I2, i8, f8)
def _new_index(S, F, P, Q, T, TF, E, EF, C, seq, t):
    if S[S_HAS_LAST] == 0:
        idx = S[S_FRESH] + seq
    else:
        last = S[S_LAST_INDEX]
        adv = _seq_advance(S[S_LAST_SEQ], F[F_LAST_T], seq, t, P[P_PERIOD])
        if adv == 0:  # same seq, no time passed, not known: only after timestamps ran backwards
            adv = SEQ_MODULO
        idx = last + adv
        window = Q[Q_WINDOW]
        # Recent ones may still come (reordering); older ones are gone for good.
        for j in range(max(last + 1, idx - window), idx):
            _open(S, T, TF, j, MISSING, 0, t, False)
        direct = max(0, adv - 1 - window)
        if direct:
            _count(S, C, C_MP_GAPS, direct)
            _event(S, E, EF, E_GAP_DIRECT, direct, seq, 0, 0.0, 0.0)
    S[S_HAS_LAST] = 1
    S[S_LAST_INDEX] = idx
    S[S_LAST_SEQ] = seq
    F[F_LAST_T] = t
    return idx


@_jit(nt.Tuple((i8, b1)), I1, F1, I1, I2, F2, I2, i8, i8, i8, b1, f8)
def _triad(S, P, Q, T, OF, C, k, kind, row, has_temp, temp_c):
    """One instrument (0 gyro, 1 accel) of conversion row k into output row ``row``: the
    nominal reading, or reading - k T - b when the calibration is not the identity (S^-1 is
    applied after, in numpy, as the pure-Python decoder did). Returns (clipped output axes
    as bits, needs a temperature it has not)."""
    base = T_FRAMES + 4 * kind
    n0, n1, n2, status = T[k, base], T[k, base + 1], T[k, base + 2], T[k, base + 3]
    cmax = Q[Q_COUNT_MAX]
    r0, r1, r2 = _rail(n0, cmax), _rail(n1, cmax), _rail(n2, cmax)
    raw = -1
    if r0 or r1 or r2:
        raw = (1 if r0 else 0) | (2 if r1 else 0) | (4 if r2 else 0)
    elif status & Q[Q_ST_CLIPPED]:
        _count(S, C, C_MP_CLIP_INCONSISTENT, 1)
        raw = 7
    scale = P[P_K_GYRO] if kind == 0 else P[P_K_ACCEL]
    col = 1 + 3 * kind
    v0, v1, v2 = n0 * scale, n1 * scale, n2 * scale
    if Q[Q_G_IDENT + kind]:
        OF[row, col], OF[row, col + 1], OF[row, col + 2] = v0, v1, v2
    else:
        kb = P_GK if kind == 0 else P_AK
        bb = P_GB if kind == 0 else P_AB
        tt = temp_c if (has_temp and temp_c != 0.0) else 0.0  # temp_c or 0.0: None and 0.0 give 0.0
        OF[row, col] = (v0 - P[kb] * tt) - P[bb]
        OF[row, col + 1] = (v1 - P[kb + 1] * tt) - P[bb + 1]
        OF[row, col + 2] = (v2 - P[kb + 2] * tt) - P[bb + 2]
    bits = 0
    if raw >= 0:
        # An output axis is clipped when it depends (through S^-1) on a clipped channel.
        dep = Q_GDEP if kind == 0 else Q_ADEP
        for i in range(3):
            for j in range(3):
                if Q[dep + 3 * i + j] and raw & (1 << j):
                    bits |= 1 << i
    return bits, Q[Q_G_NEEDS_T + kind] != 0 and not has_temp


@_jit(b1, I1, I2, i8)
def _ref_fault(Q, T, k):
    """Status bit1 in any frame of conversion row k."""
    ref, mask = Q[Q_ST_REF_FAULT], T[k, T_MASK]
    for kind in range(3):
        if mask & (1 << kind) and T[k, T_FRAMES + 4 * kind + 3] & ref:
            return True
    return False


@_jit(nt.void, I1, F1, F1, I1, I2, F1, I2, F1, I2, F2, I2, i8)
def _sample(S, F, P, Q, T, TF, R, RF, O, OF, C, k):
    """Pending row k -> one MotionPak output row (and the recent ring)."""
    mask = T[k, T_MASK]
    cmax = Q[Q_COUNT_MAX]
    partial = mask != 7
    valid = True
    if _ref_fault(Q, T, k):
        valid = False
        _count(S, C, C_MP_REF_FAULTS, 1)
    row = _out(S, O, O_MP, T[k, T_SEQ])
    temp_c = np.nan
    vref_v = np.nan
    temp_ok = False
    if mask & 4:
        x = T_FRAMES + 8
        tc, vc, status = T[k, x], T[k, x + 1], T[k, x + 3]
        vref_v = vc * P[P_K_VOLT]
        temp_c = P[P_T0_C] + tc * P[P_K_TEMP]
        rail_t = _rail(tc, cmax)
        if status & Q[Q_ST_CLIPPED] and not (rail_t or _rail(vc, cmax)):
            _count(S, C, C_MP_CLIP_INCONSISTENT, 1)
            rail_t = True
        if not (P[P_VREF_MIN] <= vref_v <= P[P_VREF_MAX]):
            valid = False
            _count(S, C, C_MP_VREF_FAULTS, 1)
        if rail_t:
            valid = False  # temperature at a rail: a fault, not a temperature
            _count(S, C, C_MP_TEMP_CLIPPED, 1)
        else:
            temp_ok = True
            S[S_HAS_TEMP] = 1
            F[F_LAST_TEMP] = temp_c
    has_t = temp_ok or S[S_HAS_TEMP] != 0
    t_cal = temp_c if temp_ok else F[F_LAST_TEMP]
    gbits = abits = 0
    bad_g = bad_a = False
    if mask & 1:
        gbits, bad_g = _triad(S, P, Q, T, OF, C, k, 0, row, has_t, t_cal)
    if mask & 2:
        abits, bad_a = _triad(S, P, Q, T, OF, C, k, 1, row, has_t, t_cal)
    if bad_g or bad_a:
        valid = False  # cannot compensate without a temperature
    if gbits:
        _count(S, C, C_MP_GYRO_CLIPPED, 1)
    if abits:
        _count(S, C, C_MP_ACCEL_CLIPPED, 1)
    if partial:
        _count(S, C, C_MP_PARTIAL, 1)
        _count(S, C, C_MP_FRAMES_MISSING, 3 - ((mask & 1) + ((mask >> 1) & 1) + ((mask >> 2) & 1)))
    _count(S, C, C_MP_CONVERSIONS, 1)
    if not valid:
        _count(S, C, C_MP_INVALID, 1)
    # Remember it (the ring drops the oldest, as the decoder's OrderedDict did).
    h = S[S_RHEAD]
    R[h, R_IDX] = T[k, T_IDX]
    R[h, R_SEQ] = T[k, T_SEQ]
    R[h, R_MASK] = mask
    R[h, R_VALID] = 1 if valid else 0
    R[h, R_RESTART] = T[k, T_RESTART]
    RF[h] = TF[k]
    S[S_RHEAD] = (h + 1) % RECENT_KEEP
    if S[S_RN] < RECENT_KEEP:
        S[S_RN] += 1
    OF[row, 0] = TF[k] - P[P_LATENCY]
    OF[row, 7] = temp_c
    OF[row, 8] = vref_v
    O[row, O_MP_MASK] = mask
    O[row, O_MP_GCLIP] = gbits
    O[row, O_MP_ACLIP] = abits
    O[row, O_MP_VALID] = 1 if valid else 0
    O[row, O_MP_PARTIAL] = 1 if partial else 0
    O[row, O_MP_RESTART] = T[k, T_RESTART]


@_jit(b1, I1, F1, I2, F1, f8)
def _head_ready(S, P, T, TF, now):
    """Would :func:`_release` publish (or drop) anything now? (A cheap test before the call,
    which with all the arrays costs far more than the test.)"""
    if S[S_NT] == 0:
        return False
    k = 0
    for j in range(1, S[S_NT]):
        if T[j, T_IDX] < T[k, T_IDX]:
            k = j
    return now - TF[k] > P[P_TIMEOUT] or (T[k, T_STATE] == PENDING and T[k, T_MASK] == 7)


@_jit(nt.void, *ST, f8)
def _release(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, now):
    """Publish in conversion order: a complete (or timed-out) head conversion goes, a missing
    head that timed out is a gap; stop at the first head still waiting."""
    timeout = P[P_TIMEOUT]
    while S[S_NT] > 0:
        k = 0
        for j in range(1, S[S_NT]):
            if T[j, T_IDX] < T[k, T_IDX]:
                k = j
        if T[k, T_STATE] == MISSING:
            if now - TF[k] > timeout:
                head = T[k, T_IDX]
                _drop(S, T, TF, k)
                _count(S, C, C_MP_GAPS, 1)
                _event(S, E, EF, E_GAP, head & 255, 0, 0, 0.0, 0.0)
                continue
            break
        if T[k, T_MASK] == 7 or now - TF[k] > timeout:
            _sample(S, F, P, Q, T, TF, R, RF, O, OF, C, k)
            _drop(S, T, TF, k)
            continue
        break


@_jit(nt.void, *ST, i8)
def _resync(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, reason):
    """ADC1 restarted: publish what is pending, then track seq afresh from the next frame."""
    _release(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, np.inf)
    _count(S, C, C_ADC1_RESTARTS, 1)
    _event(S, E, EF, E_RESTART, reason, 0, 0, 0.0, 0.0)
    if S[S_HAS_LAST]:
        S[S_FRESH] = S[S_LAST_INDEX] + 2 * SEQ_MODULO
    S[S_HAS_LAST] = 0
    S[S_RN] = 0


@_jit(nt.void, *ST, i8, i8, i8, i8, i8, i8, i8, f8)
def _mp_add(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, kind, fid, seq, c0, c1, c2, status, t):
    if t > F[F_MP_NOW]:
        F[F_MP_NOW] = t
    idx = _locate(S, P, Q, T, TF, R, RF, seq, t)
    first = (status & Q[Q_ST_FIRST]) != 0
    k = -1
    if idx >= 0 and first:
        k = _find(S, T, idx)
        if k >= 0:
            restart = T[k, T_STATE] == PENDING and T[k, T_RESTART] != 0
        else:
            kr = _find_recent(S, R, idx)
            restart = R[kr, R_RESTART] != 0
        if not restart:
            idx = -1  # bit2 on what looked like a known conversion: the node started again
    if idx < 0:
        if first and S[S_BOOTED] == 0:
            _resync(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, RESTART_STATUS_BIT)
        idx = _new_index(S, F, P, Q, T, TF, E, EF, C, seq, t)
        restart = first or S[S_BOOTED] != 0
        S[S_BOOTED] = 0
        k = _open(S, T, TF, idx, PENDING, seq, t, restart)
        _count(S, C, C_MP_STARTED, 1)
    else:
        k = _find(S, T, idx)
        if k >= 0 and T[k, T_STATE] == MISSING:
            _drop(S, T, TF, k)
            _count(S, C, C_MP_REORDERED, 1)
            k = _open(S, T, TF, idx, PENDING, seq, t, first)
        elif k < 0:  # published already
            kr = _find_recent(S, R, idx)
            code = E_MP_DUPLICATE if R[kr, R_MASK] & (1 << kind) else E_MP_LATE
            _event(S, E, EF, code, fid, seq, 0, 0.0, 0.0)
            if _head_ready(S, P, T, TF, F[F_MP_NOW]):
                _release(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, F[F_MP_NOW])
            return
    if T[k, T_MASK] & (1 << kind):
        _event(S, E, EF, E_MP_DUPLICATE, fid, seq, 0, 0.0, 0.0)
    else:
        base = T_FRAMES + 4 * kind
        T[k, base] = c0
        T[k, base + 1] = c1
        T[k, base + 2] = c2
        T[k, base + 3] = status
        T[k, T_MASK] |= 1 << kind
        if t < TF[k]:
            TF[k] = t
    if _head_ready(S, P, T, TF, F[F_MP_NOW]):
        _release(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, F[F_MP_NOW])


# ================================================================= depth

@_jit(b1, I1, F1, F1, I1, I2, F2, I2, i8, f8)
def _depth_track(S, F, P, Q, E, EF, C, seq, t):
    """Count lost DEPTH frames; False for a duplicate or out-of-order one."""
    if S[S_D_HAS_LAST] == 0:
        S[S_D_HAS_LAST] = 1
        S[S_D_LAST_SEQ] = seq
        F[F_D_LAST_T] = t
        return True
    last, last_t = S[S_D_LAST_SEQ], F[F_D_LAST_T]
    every = Q[Q_DEPTH_EVERY]
    back = (last - seq) & 255
    if back == 0 and abs(t - last_t) < P[P_D_DUP_S]:
        _event(S, E, EF, E_D_DUPLICATE, seq, 0, 0, 0.0, 0.0)
        return False
    if 0 < back <= every and t - last_t < P[P_D_LATE_S]:
        _event(S, E, EF, E_D_LATE, seq, last, 0, 0.0, 0.0)
        return False
    adv = _seq_advance(last, last_t, seq, t, P[P_D_PERIOD])
    if adv == 0:
        adv = SEQ_MODULO
    skipped = adv - 1
    lost = (skipped // SEQ_MODULO) * Q[Q_DEPTH_SLOTS]
    for j in range(1, skipped % SEQ_MODULO + 1):
        if ((last + j) & 255) % every == 0:
            lost += 1
    if lost:
        _count(S, C, C_D_GAPS, lost)
    if seq % every:
        _count(S, C, C_D_OFF_CADENCE, 1)  # the ICD sends DEPTH only on seq % 5 == 0
    S[S_D_LAST_SEQ] = seq
    F[F_D_LAST_T] = t
    return True


@_jit(nt.void, *ST, i8, i8, i8, i8, f8)
def _depth_add(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, seq, p_counts, e_counts, status, t):
    # The same conversion's MotionPak frames: their validity and sample time, if seen.
    known, conv_valid, conv_t = False, False, 0.0
    idx = _locate(S, P, Q, T, TF, R, RF, seq, t)
    if idx >= 0:
        kr = _find_recent(S, R, idx)
        if kr >= 0:
            known, conv_valid, conv_t = True, R[kr, R_VALID] != 0, RF[kr] - P[P_LATENCY]
        else:
            k = _find(S, T, idx)
            if T[k, T_STATE] == PENDING:
                known, conv_valid, conv_t = True, not _ref_fault(Q, T, k), TF[k] - P[P_LATENCY]
    if status & Q[Q_ST_FIRST]:
        S[S_D_HAS_LAST] = 0  # ADC1 restarted: seq starts again (the zero stays)
    if not _depth_track(S, F, P, Q, E, EF, C, seq, t):
        return
    exc_v = e_counts * P[P_ADC_FS_V] / 32768.0
    p_v = p_counts * P[P_ADC_FS_V] / 32768.0
    if not exc_v > 0.0:
        _event(S, E, EF, E_D_BAD_EXCITATION, seq, 0, 0, exc_v, 0.0)
        return
    cmax = Q[Q_COUNT_MAX]
    clipped = _rail(p_counts, cmax) or _rail(e_counts, cmax) or (status & Q[Q_ST_CLIPPED]) != 0
    # p = 5 bar * (V_p * 5.0 / (2 * V_exc) - 0.5) / 4.0, ratiometric (gateway.contract.icd)
    ratio = p_v * P[P_D_NOMINAL_EXC] / (P[P_D_DIVIDER] * exc_v)
    pressure_pa = P[P_D_FS_PA] * (ratio - 0.5) / 4.0
    out_v = 4.0 * pressure_pa / P[P_D_FS_PA] + P[P_D_MIN_V]
    valid = not (status & Q[Q_ST_REF_FAULT]) and not (known and not conv_valid) and not clipped
    if not (P[P_D_OUT_LO] <= out_v <= P[P_D_OUT_HI]):
        valid = False
        _count(S, C, C_D_OUT_OF_SPAN, 1)
    if clipped:
        _count(S, C, C_D_CLIPPED, 1)
    raw_m = pressure_pa / P[P_D_RHO_G]
    if S[S_D_ZERO_EST] == 0 and valid:
        # The surface zero: the mean of the first n usable readings (a running sum adds in
        # the order Python's sum() over the list of them did).
        F[F_D_ZERO_SUM] += raw_m
        S[S_D_ZERO_N] += 1
        if S[S_D_ZERO_N] >= Q[Q_N_ZERO]:
            mean = F[F_D_ZERO_SUM] / S[S_D_ZERO_N]
            F[F_D_ZERO_SUM] = 0.0
            S[S_D_ZERO_N] = 0
            S[S_D_ZERO_EST] = 1
            if abs(mean) > P[P_D_ZERO_MAX]:
                _count(S, C, C_D_ZERO_REFUSED, 1)
                _event(S, E, EF, E_ZERO_REFUSED, 0, 0, 0, mean, F[F_D_ZERO_M])
            else:
                F[F_D_ZERO_M] = mean
                _count(S, C, C_D_ZERO_TAKEN, 1)
    if S[S_D_ZERO_EST] == 0:
        valid = False
        zero = F[F_D_ZERO_SUM] / S[S_D_ZERO_N] if S[S_D_ZERO_N] else F[F_D_ZERO_M]
    else:
        zero = F[F_D_ZERO_M]
    _count(S, C, C_D_SAMPLES, 1)
    if not valid:
        _count(S, C, C_D_INVALID, 1)
    row = _out(S, O, O_DEPTH, seq)
    OF[row, 0] = conv_t if known else t - P[P_D_LATENCY]
    OF[row, 1] = raw_m - zero - P[P_D_BIAS]
    OF[row, 2] = pressure_pa
    OF[row, 3] = exc_v
    O[row, O_D_VALID] = 1 if valid else 0
    O[row, O_D_CLIPPED] = 1 if clipped else 0


# ================================================================= thrust

@_jit(nt.void, I1, F1, I1, I2, F2, I2, F2, I2, I1, f8)
def _thrust_add(S, P, Q, O, OF, E, EF, C, v, t):
    seq, flags = v[5], v[6]
    for j in range(5):
        if not Q[Q_T_MIN] <= v[j] <= Q[Q_T_MAX]:
            n = _event(S, E, EF, E_T_OUT_OF_RANGE, seq, v[0], v[1], 0.0, 0.0)
            E[n, 5], E[n, 6], E[n, 7] = v[2], v[3], v[4]
            return
    if S[S_T_HAS_LAST]:
        d = (seq - S[S_T_LAST_SEQ]) & 255
        if 1 < d < SEQ_MODULO // 2:
            _count(S, C, C_T_GAPS, d - 1)
    S[S_T_HAS_LAST] = 1
    S[S_T_LAST_SEQ] = seq
    enabled = (flags & Q[Q_FL_ENABLED]) != 0
    estop = (flags & Q[Q_FL_ESTOP]) != 0
    if flags & ~(Q[Q_FL_ENABLED] | Q[Q_FL_ESTOP]):
        _count(S, C, C_T_UNKNOWN_FLAGS, 1)
    row = _out(S, O, O_THRUST, seq)
    for j in range(5):
        f = 0.0
        if enabled and not estop:
            # F = F_fwd c|c| (c >= 0), F_rev c|c| (c < 0), c = demand / 100 in [-1, 1]
            c = min(max(v[j] / 100.0, -1.0), 1.0)
            f = (P[P_F_FWD] if c >= 0 else P[P_F_REV]) * c * abs(c)
        OF[row, 1 + j] = f + 0.0
        O[row, O_T_DEMAND + j] = v[j]
    OF[row, 0] = t
    O[row, O_T_ENABLED] = 1 if enabled else 0
    O[row, O_T_ESTOP] = 1 if estop else 0
    _count(S, C, C_T_SAMPLES, 1)


# ================================================================= decoder

@_jit(nt.void, *ST, i8, f8)
def _heartbeat(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, state, t):
    _count(S, C, C_HEARTBEATS, 1)
    if S[S_HAS_HB] == 0 or t > F[F_HB_LAST]:
        F[F_HB_LAST] = t
    S[S_HAS_HB] = 1
    if S[S_NODE_LOST]:
        S[S_NODE_LOST] = 0
        _count(S, C, C_ADC1_RECOVERED, 1)
        _event(S, E, EF, E_ADC1_BACK, 0, 0, 0, 0.0, 0.0)
    if state == Q[Q_NMT_BOOT_UP]:
        S[S_NODE_STATE] = N_BOOT_UP
        S[S_D_HAS_LAST] = 0
        _resync(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, RESTART_BOOT_UP)
        S[S_BOOTED] = 1  # the next conversion is the first one
    elif state == Q[Q_NMT_OPERATIONAL]:
        S[S_NODE_STATE] = N_OPERATIONAL
    elif state == Q[Q_NMT_PRE_OPERATIONAL]:
        S[S_NODE_STATE] = N_PRE_OPERATIONAL
    else:
        _event(S, E, EF, E_HB_BAD_STATE, state, 0, 0, 0.0, 0.0)


@_jit(nt.void, I1, F1, F1, I2, F2, I2, f8, i8)
def _clock(S, F, P, E, EF, C, t, n_out0):
    """The frame clock to t, node loss (no heartbeat for the timeout, counted from the last
    one or from the first frame), and the samples released since n_out0 counted."""
    if t > F[F_NOW]:
        F[F_NOW] = t
    if S[S_HAS_HB] or S[S_HAS_FIRST]:
        ref = F[F_HB_LAST] if S[S_HAS_HB] else F[F_FIRST_T]
        if S[S_NODE_LOST] == 0 and F[F_NOW] - ref > P[P_HB_TIMEOUT]:
            S[S_NODE_LOST] = 1
            S[S_NODE_STATE] = N_LOST
            _count(S, C, C_ADC1_LOST, 1)
            _event(S, E, EF, E_ADC1_LOST, 0, 0, 0, F[F_NOW] - ref, 0.0)
    if S[S_NOUT] > n_out0:
        _count(S, C, C_PUBLISHED, S[S_NOUT] - n_out0)


@_jit(nt.void, *ST, f8, i8)
def _after(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, t, n_out0):
    """After a frame that is not a MotionPak one (those release as they go), or a tick:
    advance the clock, expire partial conversions, detect node loss, count what left."""
    if t > F[F_NOW]:
        F[F_NOW] = t
    if F[F_NOW] > F[F_MP_NOW]:
        F[F_MP_NOW] = F[F_NOW]
    if _head_ready(S, P, T, TF, F[F_MP_NOW]):
        _release(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, F[F_MP_NOW])
    _clock(S, F, P, E, EF, C, t, n_out0)


@_jit(b1, I1, I1, I2, I2, I2, i8)
def _room(S, Q, T, O, E, n_release):
    """Enough table and output room for one more step releasing up to n_release conversions."""
    nt = S[S_NT]
    window = Q[Q_WINDOW]
    return (T.shape[0] >= nt + window + 2 and O.shape[0] - S[S_NOUT] >= n_release + 2
            and E.shape[0] - S[S_NEV] >= nt + window + EV_MARGIN)


@_jit(nt.void, I1, I2)
def _cleared(S, C):
    """Counters, outputs and events read by Python (S_CLEAR): start them afresh."""
    if S[S_CLEAR]:
        for j in range(S[S_NORD]):
            C[0, C[2, j]] = 0
            C[1, C[2, j]] = 0
        S[S_NORD] = 0
        S[S_NOUT] = 0
        S[S_NEV] = 0
        S[S_CLEAR] = 0


@_jit(nt.void, I1, I2)
def _counted(S, C):
    """The increments of the touched counters, in touch order (C[3]), for Python."""
    for j in range(S[S_NORD]):
        C[3, j] = C[0, C[2, j]]


@_entry(i8, i8, f8, i8, F1, I1, I1, I1, I2, *ST)
def run(op, now, start, FT, FID, FK, FDLC, FV, S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C):
    """OP_FRAMES: frames start.. of the input rows (receive time, id, kind, DLC, raw signals);
    returns the index of the first frame not done (the input length when all are; less when
    the arrays need to grow first). OP_TICK: advance the clock to ``now`` without a frame.
    OP_FLUSH: end of input, publish everything pending. Both return 1 when done, 0 when the
    arrays need room first."""
    _cleared(S, C)
    if op != OP_FRAMES:
        done = 0
        if _room(S, Q, T, O, E, S[S_NP]):
            S[S_FRAME] = -1
            if op == OP_TICK:
                _after(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, now, S[S_NOUT])
            else:
                _release(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, np.inf)
            done = 1
        _counted(S, C)
        return done
    i = start
    while i < FT.shape[0] and _room(S, Q, T, O, E, S[S_NP] + 1):
        S[S_FRAME] = i
        t, fid, kind, dlc, v = FT[i], FID[i], FK[i], FDLC[i], FV[i]
        i += 1
        n0 = S[S_NOUT]
        _count(S, C, C_FRAMES, 1)
        reject, b, c = -1, 0, 0
        if kind == K_DATA:
            key = -1
            for j in range(6):
                if fid == Q[Q_ID_GYRO + j]:
                    key = j
            if key < 0:
                reject = E_UNKNOWN_ID
            elif dlc != Q[Q_LEN_GYRO + key]:
                reject, b, c = E_BAD_DLC, dlc, Q[Q_LEN_GYRO + key]
            else:
                if S[S_HAS_FIRST] == 0:
                    S[S_HAS_FIRST] = 1
                    F[F_FIRST_T] = t
                _count(S, C, C_F181 + key, 1)
                if key <= 2:  # GYRO, ACCEL: x y z seq status; AUX: temperature vref seq status
                    seq, c2, status = (v[3], v[2], v[4]) if key < 2 else (v[2], 0, v[3])
                    _mp_add(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, key, fid, seq, v[0], v[1], c2, status, t)
                    _clock(S, F, P, E, EF, C, t, n0)
                    continue
                if key == 3:  # DEPTH: seq pressure excitation status
                    _depth_add(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, v[0], v[1], v[2], v[3], t)
                elif key == 4:  # THRUST_CMD: t1..t5 seq flags
                    _thrust_add(S, P, Q, O, OF, E, EF, C, v, t)
                else:  # ADC1_HEARTBEAT: nmt_state
                    _heartbeat(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, v[0], t)
        elif kind == K_BAD_TS:
            reject = E_BAD_TS
        elif kind == K_UNDECODABLE:  # id and DLC right, but the Python frame decode failed
            reject = E_UNDECODABLE
        else:  # error, remote, extended-id, FD: E_ERROR_FRAME .. E_FD
            reject = E_ERROR_FRAME + kind - K_ERROR
        if reject >= 0:
            _event(S, E, EF, reject, fid, b, c, t, 0.0)
        if kind != K_BAD_TS:  # (a frame without a usable time does not move the clock)
            _after(S, F, P, Q, T, TF, R, RF, O, OF, E, EF, C, t, n0)
    _counted(S, C)
    return i


@njit(**OPTIONS)  # compiled at the first batch (the live driver never needs it)
def unpack(FID, FK, FDLC, DATA, LID, LLEN, LAY, FV):
    """Raw signals of each data frame whose id and DLC are the DBC's, from its bytes: for
    frame type j (id LID[j], LLEN[j] bytes), signal s at byte LAY[j, s, 0], LAY[j, s, 1] bytes
    little-endian, signed if LAY[j, s, 2] (a width of 0 ends the list)."""
    for i in range(FID.shape[0]):
        if FK[i] != K_DATA:
            continue
        for j in range(LID.shape[0]):
            if FID[i] == LID[j]:
                if FDLC[i] == LLEN[j]:
                    for s in range(LAY.shape[1]):
                        nb = LAY[j, s, 1]
                        if nb == 0:
                            break
                        off = LAY[j, s, 0]
                        x = np.int64(0)
                        for b in range(nb):
                            x |= np.int64(DATA[i, off + b]) << (8 * b)
                        if LAY[j, s, 2] and nb < 8 and x >> (8 * nb - 1):
                            x -= np.int64(1) << (8 * nb)
                        FV[i, s] = x
                break
