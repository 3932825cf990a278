"""Products with sparse rows and symmetric covariance upkeep, shared by the predicts and the
updates.
"""
from __future__ import annotations

from ekf.kernels.layout import jit


@jit
def mirror_upper(P):
    """P's lower triangle from its upper one."""
    n = P.shape[0]
    for i in range(n):
        for t in range(n - i - 1):
            P[i + 1 + t, i] = P[i, i + 1 + t]


@jit
def sparse_times(M, nz, nnz, P, out):
    """out[r] = M[r] P over M's non-zeros in row r, nz[r, :nnz[r]]: rows of P scaled and
    summed, two per pass (half the loop overhead of one at a time)."""
    n = P.shape[1]
    for r in range(out.shape[0]):
        o = out[r]
        c = nnz[r]
        if c == 0:
            for j in range(n):
                o[j] = 0.0
            continue
        k = nz[r, 0]
        e = M[r, k]
        Pk = P[k]
        for j in range(n):
            o[j] = e * Pk[j]
        t = 1
        while t + 1 < c:
            k1, k2 = nz[r, t], nz[r, t + 1]
            e1, e2 = M[r, k1], M[r, k2]
            P1, P2 = P[k1], P[k2]
            for j in range(n):
                o[j] += e1 * P1[j] + e2 * P2[j]
            t += 2
        if t < c:
            k = nz[r, t]
            e = M[r, k]
            Pk = P[k]
            for j in range(n):
                o[j] += e * Pk[j]
