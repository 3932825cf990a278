"""Compiled (numba) helpers of the capture reader (tools/captures.py): candump ``-l`` text to
frame arrays, and the receive-time merge with the serial capture.

:func:`parse_candump` takes the common line form only, ``(<digits>[.<digits>]) <if> <3 hex
digits>#<0-8 hex bytes>[ R| T][\\r]``, and marks every other line (blank, extended id, error
frame, odd spacing, not ASCII, malformed) for tools.captures to read with its regex, which
also names a bad line. Timestamps: a decimal of at most 15-16 significant digits (N < 2^53)
is N / 10^k, one correctly rounded division of two exact doubles, so exactly Python's
``float(text)``; a longer one is left to Python too.
"""
from __future__ import annotations

import numpy as np
from numba import njit
from numba import types as nt

import gateway.contract.kernel_cache  # noqa: F401  (before any kernel: numba's cache keyed by every kernel source)
from drivers.can_kernel import OPTIONS

_POW10 = np.array([10.0 ** k for k in range(23)])  # exact doubles up to 1e22
_MAX_EXACT = 1 << 53
# Explicit signatures: one compile each, at import or from the cache; the options of
# drivers/can_kernel.py (no reference counting: nothing here allocates).
_BUF = nt.Array(nt.uint8, 1, "C", readonly=True)
I1, F1, U2, i8 = nt.int64[::1], nt.float64[::1], nt.uint8[:, ::1], nt.int64


@njit(i8(i8), **OPTIONS)
def _hex(c):
    c = int(c)  # (run as Python, with NUMBA_DISABLE_JIT, a buffer byte is a numpy uint8 that wraps)
    if 48 <= c <= 57:
        return c - 48
    if 65 <= c <= 70:
        return c - 55
    if 97 <= c <= 102:
        return c - 87
    return -1


@njit(nt.boolean(_BUF, i8, i8, F1, i8, F1, I1, I1, U2), **OPTIONS)
def _line(buf, s, e, pow10, r, FT, FID, FDLC, DATA):
    """Parse buf[s:e] (no LF) into record r; False if it is not in the common form."""
    if e > s and buf[e - 1] == 13:
        e -= 1
    p = s
    if p >= e or buf[p] != 40:  # (
        return False
    p += 1
    n = np.int64(0)
    nd = 0
    while p < e and 48 <= buf[p] <= 57:
        n = n * 10 + (buf[p] - 48)
        nd += 1
        p += 1
        if nd > 18:
            return False
    if nd == 0:
        return False
    nf = 0
    if p < e and buf[p] == 46:  # .
        p += 1
        while p < e and 48 <= buf[p] <= 57:
            n = n * 10 + (buf[p] - 48)
            nd += 1
            nf += 1
            p += 1
            if nd > 18:
                return False
        if nf == 0:
            return False
    if n >= _MAX_EXACT:
        return False
    if p + 1 >= e or buf[p] != 41 or buf[p + 1] != 32:  # ") "
        return False
    p += 2
    q = p
    while p < e and 33 <= buf[p] <= 126:  # the interface name
        p += 1
    if p == q or p >= e or buf[p] != 32:
        return False
    p += 1
    fid = 0
    nh = 0
    while p < e and buf[p] != 35:  # #
        h = _hex(buf[p])
        if h < 0:
            return False
        fid = fid * 16 + h
        nh += 1
        p += 1
    if nh != 3 or p >= e:
        return False
    p += 1
    nb = 0
    while p < e and buf[p] != 32:
        if p + 1 >= e or nb == 8:
            return False
        hi, lo = _hex(buf[p]), _hex(buf[p + 1])
        if hi < 0 or lo < 0:
            return False
        DATA[r, nb] = hi * 16 + lo
        nb += 1
        p += 2
    if p < e:  # " R" / " T"
        if p + 2 != e or (buf[p + 1] != 82 and buf[p + 1] != 84):
            return False
    for k in range(nb, 8):
        DATA[r, k] = 0
    FT[r] = n / pow10[nf]
    FID[r] = fid
    FDLC[r] = nb
    return True


@njit(i8(_BUF, F1, F1, I1, I1, U2, I1, I1, I1), **OPTIONS)
def parse_candump(buf, pow10, FT, FID, FDLC, DATA, SLOW, LS, LE):
    """One record per line of buf (a whole number of lines): SLOW[r] = 0 when parsed here,
    1 when tools.captures must read buf[LS[r]:LE[r]] itself. Returns the number of lines."""
    n = buf.shape[0]
    r = 0
    s = 0
    while s < n:
        e = s
        while e < n and buf[e] != 10:
            e += 1
        LS[r] = s
        LE[r] = e
        SLOW[r] = 0 if _line(buf, s, e, pow10, r, FT, FID, FDLC, DATA) else 1
        r += 1
        s = e + 1
    return r


@njit(i8(F1, F1, i8, I1), **OPTIONS)
def merge_positions(can_t, tcm_t, j0, POS):
    """Where the serial lines j0.. go among the CAN frames: line j before the first frame, from
    where line j-1 went, received after it (tools.replay.merged_records' order: the smaller
    receive time first, CAN first on a tie). POS[j - j0] = that frame's index; returns the
    first line that goes after all of these frames (left for the next frames)."""
    n = can_t.shape[0]
    i = 0
    j = j0
    while j < tcm_t.shape[0]:
        while i < n and not tcm_t[j] < can_t[i]:
            i += 1
        if i == n:
            break
        POS[j - j0] = i
        j += 1
    return j


POW10 = _POW10
