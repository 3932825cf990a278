"""The replay's compiled state-CSV writer (tools/replay.py StateCsv, _format_rows) writes the
bytes ``ROW_FORMAT % row`` gives for the row in degrees (the rows are SI; the CSV is the edge
that converts, ekf/kernels/layout.py row_in_degrees), for any floats: ordinary values of every magnitude, exact
binary fractions (rounding ties), -0.0 and what rounds to it, the 2**53 edge, non-finite."""
from __future__ import annotations

import numpy as np

from ekf.kernels.layout import row_in_degrees
from tools import replay


def _reference(rows) -> bytes:
    return (",".join(replay.STATE_COLUMNS) + "\n"
            + "".join(replay.ROW_FORMAT % tuple(row_in_degrees(r).tolist()) + "\n" for r in rows)).encode()


def _rows(values: np.ndarray) -> list[tuple]:
    n = len(replay.STATE_COLUMNS)
    values = values[: len(values) // n * n]
    return [tuple(r) for r in values.reshape(-1, n).tolist()]


def test_random_magnitudes_and_ties_match_percent_formatting(tmp_path):
    rng = np.random.default_rng(3)
    k = 27 * 4000
    wide = rng.normal(size=k) * 10.0 ** rng.uniform(-12, 17, size=k)
    ties = rng.integers(-10**6, 10**6, size=k) / 2.0 ** rng.integers(0, 30, size=k)   # exact binary fractions
    rows = _rows(rng.permutation(np.concatenate([wide, ties])))
    out = tmp_path / "state.csv"
    replay.write_state_csv(rows, out)
    assert out.read_bytes() == _reference(rows)


def test_edge_values_match_percent_formatting(tmp_path):
    edges = [0.0, -0.0, 0.5, -0.5, 0.0625, -0.00625, 1e-9, -1e-9, -4e-7, 0.9999999999, 9.9999995,
             2.0 ** 53, 2.0 ** 53 - 1, -(2.0 ** 53 - 1), 1e300, -1e300, float("nan"), float("inf"),
             float("-inf"), 5e-324, 1.7e9 + 5e-7, 359.99995, 0.000005]
    n = len(replay.STATE_COLUMNS)
    rows = [tuple(np.roll(np.resize(edges, n), s).tolist()) for s in range(n)]
    rows.append(tuple(np.float64(x) for x in rows[0]))     # numpy scalars, as some rows carry
    out = tmp_path / "state.csv"
    replay.write_state_csv(rows, out)
    assert out.read_bytes() == _reference(rows)


def test_streaming_writer_counts_and_flushes_in_blocks(tmp_path):
    rng = np.random.default_rng(4)
    rows = _rows(rng.normal(size=27 * 5000) * 100.0)
    out = tmp_path / "state.csv"
    w = replay.StateCsv(out)
    for i, r in enumerate(rows):
        w.sink.append(r)             # the estimator's rows=w.sink writes the same values in place
        if i % 3001 == 0:            # more than a block's worth in between: the sink grows
            w.flush()
    w.close()
    assert w.rows == len(rows) and len(w.sink) == 0
    assert out.read_bytes() == _reference(rows)
    counting = replay.StateCsv(None)
    for r in rows[:10]:
        counting.sink.append(r)
    counting.close()
    assert counting.rows == 10
