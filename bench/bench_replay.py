"""Replay speed, stage by stage (target: the full replay >= 500x real time on one
core, i.e. < 20 us per 100 Hz MotionPak conversion all-in).

Stages, each in us per conversion (best of ``--repeat``):

- read: both captures parsed and merged on receive time (tools.captures.read_capture: frame
  arrays with the serial lines placed among them; in older trees tools.replay.merged_records
  or merged_captures);
- decode: the merged captures through CanDecoder / Tcm2Parser (drivers.can_decoder
  decode_capture_arrays: the compiled decoder over whole chunks, the CAN samples as rows,
  tools/replay.py rows_from_decoder; in older trees sample objects, decode_capture, or a
  frame at a time);
- estimator loop: what of the estimator is not in the filter: the Python around the
  compiled loop (its stops: TCM2 words, starts, mode changes) and, in older trees, the Python
  per sample;
- filter: the compiled sample loop (ekf/sample_loop.py run: reorder buffer, predicts,
  updates, rows) plus KambaraEKF's methods called from Python, each timed by wrapping them;
- write: the rows to a CSV the way ``kambara replay`` writes them;
- full: ``replay_files`` end to end (what ``kambara replay`` does), and its x real time.

Baselines on the same captures: python-can's CanutilsLogReader (the old reader) and
cantools ``decode_simple`` of the DBC (the old per-frame decode), each with the same
downstream code, so their ratio to the fast paths is shown.

    .venv/bin/python bench/bench_replay.py                  # BROAD 05 + a 120 s sim survey
    .venv/bin/python bench/bench_replay.py --tree DIR       # the same stages on another checkout
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

TARGET_X = 500.0
RATE_HZ = 100.0


def _tree() -> Path:
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("--tree", default=str(Path(__file__).resolve().parents[1]))
    return Path(ap.parse_known_args()[0].tree).resolve()


TREE = _tree()
sys.path.insert(0, str(TREE))

from drivers.can_decoder import CanDecoder  # noqa: E402
from drivers.tcm2 import Tcm2Parser  # noqa: E402
from ekf import filter as ekf_filter  # noqa: E402
from ekf.estimator import Estimator  # noqa: E402
from gateway.contract.config import load_config  # noqa: E402
from tools import replay as replay_mod  # noqa: E402
from tools.replay import merged_captures, replay_files  # noqa: E402

# The replay's own record stream where the tree has it (else the can.Message events).
merged_records = getattr(replay_mod, "merged_records", None)
# The batch path where the tree has it: captures as arrays (tools.captures.read_capture), the
# compiled decoder over a whole chunk (drivers.can_decoder.decode_capture).
from tools import captures as captures_mod  # noqa: E402
from drivers import can_decoder as can_decoder_mod  # noqa: E402
read_capture = getattr(captures_mod, "read_capture", None)
decode_capture = getattr(can_decoder_mod, "decode_capture", None)
decode_capture_arrays = getattr(can_decoder_mod, "decode_capture_arrays", None)
try:   # the compiled sample loop, where the tree has it
    from ekf import sample_loop  # noqa: E402
except ImportError:
    sample_loop = None
# The decoder's rows as the loop's samples: tools/replay.py's (in older trees the sample loop's).
rows_from_decoder = getattr(replay_mod, "rows_from_decoder", None) or getattr(sample_loop, "rows_from_decoder", None)

BROAD = Path(__file__).resolve().parents[2] / "shared" / "data" / "broad" / "05_undisturbed_slow_rotation_with_breaks_B"


def best(fn, n):
    """(least CPU seconds of this process over n runs, result): CPU time, not wall time, so
    other sessions on this shared machine do not count against the figure."""
    out = None
    for _ in range(n):
        t = time.process_time()
        r = fn()
        dt = time.process_time() - t
        if out is None or dt < out[0]:
            out = (dt, r)
    return out


def decode_events(cfg, events, **kw):
    """Samples of ("can", t, msg) / ("tcm2", t, None, text) events."""
    can, tcm = CanDecoder(cfg, **kw), Tcm2Parser(cfg)
    out = []
    add = out.extend
    app = out.append
    for ev in events:
        if ev[0] == "can":
            add(can.feed(ev[2]))
        else:
            s = tcm.feed(ev[1], ev[3])
            if s is not None:
                app(s)
    return out + can.flush()


def decode_records(cfg, records, **kw):
    """Samples of tools.replay.merged_records records (what the replay feeds)."""
    can, tcm = CanDecoder(cfg, **kw), Tcm2Parser(cfg)
    out = []
    add = out.extend
    app = out.append
    ff = can.feed_frame
    for t, fid, data, msg in records:
        if fid is not None:
            add(ff(t, fid, data))
        elif msg is not None:
            add(can.feed(msg))
        else:
            s = tcm.feed(t, data)
            if s is not None:
                app(s)
    return out + can.flush()


def decode_chunks(cfg, chunks):
    """Samples of tools.captures.read_capture chunks through decode_capture (the batch path);
    where the tree has it, as the replay pushes them: per chunk (CAN rows, TCM2 samples, their
    places), and the flush's samples."""
    can, tcm = CanDecoder(cfg), Tcm2Parser(cfg)
    out = []
    for ch in chunks:
        if decode_capture_arrays is not None:
            (O, OF), words, before = decode_capture_arrays(can, tcm, ch)
            out.append((rows_from_decoder(O, OF), words, before))
        else:
            out += decode_capture(can, tcm, ch)
    return out + can.flush()


class FilterTimer:
    """Wraps KambaraEKF's methods with a time accumulator (outermost calls only: a method
    that calls another is counted once)."""

    def __init__(self):
        self.total = 0.0
        self.calls = 0
        self.depth = 0
        self._saved = {}

    def _wrap(self, fn):
        pc = time.perf_counter

        def w(*a, **k):
            if self.depth:
                return fn(*a, **k)
            self.depth = 1
            t = pc()
            try:
                return fn(*a, **k)
            finally:
                self.total += pc() - t
                self.calls += 1
                self.depth = 0
        return w

    def __enter__(self):
        K = ekf_filter.KambaraEKF
        for name, v in list(vars(K).items()):
            if callable(v) and not name.startswith("__") and name not in ("q", "state14"):
                self._saved[(K, name)] = v
                setattr(K, name, self._wrap(v))
        if sample_loop is not None:
            self._saved[(sample_loop, "run")] = sample_loop.run
            sample_loop.run = self._wrap(sample_loop.run)
        return self

    def __exit__(self, *exc):
        for (owner, name), v in self._saved.items():
            setattr(owner, name, v)

    @staticmethod
    def overhead_s() -> float:
        """The wrapper's own cost per call (subtracted)."""
        t = FilterTimer()
        f = t._wrap(lambda: None)
        n = 200_000
        t0 = time.perf_counter()
        for _ in range(n):
            f()
        return (time.perf_counter() - t0) / n


def run_estimator(cfg, samples):
    rows = []
    if hasattr(replay_mod, "StateRows"):   # the replay's sink: rows as a float64 block
        rows = replay_mod.StateRows()
        est = Estimator(cfg, rows=rows)
    else:
        est = Estimator(cfg, on_state=rows.append)
    if hasattr(est, "push_decoded"):       # as the replay pushes its decoded chunks
        tail = []
        for item in samples:
            if isinstance(item, tuple):
                est.push_decoded(*item)
            else:
                tail.append(item)
        est.push_many(tail)
    elif hasattr(est, "push_many"):
        est.push_many(samples)
    else:
        push = est.push
        for s in samples:
            push(s)
    est.flush()
    return rows


def write_rows(rows, path):
    if hasattr(replay_mod, "write_state_csv"):   # the replay's own (block) writer
        return replay_mod.write_state_csv(rows, path)
    fmt = replay_mod.ROW_FORMAT + "\n"
    with open(path, "w", buffering=1 << 20) as f:
        f.write(",".join(replay_mod.STATE_COLUMNS) + "\n")
        for r in rows:
            f.write(fmt % r)


def old_reader(can_path, tcm2_path):
    """Baseline: python-can's candump reader (what read_can_log used before)."""
    import heapq
    from can.io.canutils import CanutilsLogReader
    from tools.captures import read_serial_log
    with open(can_path) as f:
        can_ev = [("can", m.timestamp, m) for m in CanutilsLogReader(f)]
    tcm = [("tcm2", t, None, x) for t, x in read_serial_log(tcm2_path)]
    return list(heapq.merge(can_ev, tcm, key=lambda e: e[1]))


def stages(name, cfg, can_path, tcm2_path, repeat):
    logging.disable(logging.WARNING)
    if read_capture is not None and decode_capture is not None:
        t_read, chunks = best(lambda: list(read_capture(can_path, tcm2_path)), repeat)
        t_dec, samples = best(lambda: decode_chunks(cfg, chunks), repeat)
        n_frames = sum(len(c.frames.t) for c in chunks)
    elif merged_records is not None:
        t_read, events = best(lambda: list(merged_records(can_path, tcm2_path)), repeat)
        t_dec, samples = best(lambda: decode_records(cfg, events), repeat)
        n_frames = sum(1 for e in events if e[1] is not None or e[3] is not None)
    else:
        t_read, events = best(lambda: list(merged_captures(can_path, tcm2_path)), repeat)
        t_dec, samples = best(lambda: decode_events(cfg, events), repeat)
        n_frames = sum(1 for e in events if e[0] == "can")
    t_est, rows = best(lambda: run_estimator(cfg, samples), repeat)
    # The filter's share of the estimator's time (both on the wall clock, same run), applied
    # to the estimator's CPU time.
    over = FilterTimer.overhead_s()
    share = []
    for _ in range(repeat):
        with FilterTimer() as ft:
            t = time.perf_counter()
            run_estimator(cfg, samples)
            wall = time.perf_counter() - t - ft.calls * over
        share.append(min(1.0, max(0.0, ft.total - 0.5 * ft.calls * over) / wall))
    t_filter = t_est * min(share)
    tmp = tempfile.mkdtemp(prefix="bench_replay_")
    csv = os.path.join(tmp, "state.csv")
    t_write, _ = best(lambda: write_rows(rows, csv), repeat)
    t_full, summ = best(lambda: replay_files(cfg, can_path, tcm2_path, csv, progress=False), repeat)
    span = summ["capture_span_s"]
    n = max(1, len(rows))
    res = {"name": name, "span_s": span, "conversions": n, "frames": n_frames,
           "read": t_read, "decode": t_dec, "estimator_loop": max(0.0, t_est - t_filter), "filter": t_filter,
           "write": t_write, "full": t_full}
    # Baselines: python-can's reader; the cantools per-frame decode (when the tree keeps it).
    t_old_read, _ = best(lambda: old_reader(can_path, tcm2_path), repeat)
    res["read_baseline"] = t_old_read
    try:
        CanDecoder(cfg, frame_decoder="cantools")
        msgs = list(merged_captures(can_path, tcm2_path))
        t_old_dec, old_samples = best(lambda: decode_events(cfg, msgs, frame_decoder="cantools"), repeat)
        res["decode_baseline"] = t_old_dec
        if read_capture is not None and decode_capture is not None:   # the same decoder, as objects
            can, tcm = CanDecoder(cfg), Tcm2Parser(cfg)
            objects = [s for ch in chunks for s in decode_capture(can, tcm, ch)] + can.flush()
        else:
            objects = samples
        res["decode_same"] = [s.to_dict() for s in old_samples] == [s.to_dict() for s in objects]
    except TypeError:
        pass
    logging.disable(logging.NOTSET)
    return res


def report(r):
    n, span = r["conversions"], r["span_s"]
    us = {k: r[k] / n * 1e6 for k in ("read", "decode", "estimator_loop", "filter", "write", "full")}
    print(f"\n== {r['name']}: {span:.1f} s, {n} conversions, {r['frames']} CAN frames ==")
    label = {"estimator_loop": "estimator (Py)", "filter": "loop + filter"}
    for k in ("read", "decode", "estimator_loop", "filter", "write"):
        print(f"  {label.get(k, k):15s} {us[k]:8.1f} us/conversion  {span / r[k] if r[k] else float('inf'):8.0f}x real time")
    mine = us["read"] + us["decode"] + us["estimator_loop"] + us["write"]
    print(f"  {'sum excl loop':15s} {mine:8.1f} us/conversion  {1e6 / RATE_HZ / mine:8.0f}x real time")
    x = span / r["full"]
    print(f"  {'full replay':15s} {us['full']:8.1f} us/conversion  {x:8.0f}x real time "
          f"(target {TARGET_X:.0f}x: ratio {x / TARGET_X:.2f})")
    if "read_baseline" in r:
        print(f"  baseline python-can reader: {r['read_baseline'] / n * 1e6:.1f} us/conversion "
              f"(fast reader {r['read_baseline'] / r['read']:.1f}x faster)")
    if "decode_baseline" in r:
        print(f"  baseline can.Message + cantools frame decode: {r['decode_baseline'] / n * 1e6:.1f} us/conversion "
              f"(the decode stage {r['decode_baseline'] / r['decode']:.1f}x faster; "
              f"same samples: {r['decode_same']})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tree", default=str(TREE), help="checkout to time (default: this one)")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--survey-dir", default=None, help="an existing `kambara sim --scenario survey` capture dir")
    ap.add_argument("--duration", type=float, default=120.0)
    args = ap.parse_args()
    if BROAD.is_dir():
        report(stages("BROAD 05", load_config(TREE / "fixtures" / "broad-rig.toml"), BROAD / "can.log",
                      BROAD / "tcm2.log", args.repeat))
    else:
        print(f"(no BROAD data at {BROAD}: skipped)")
    d = args.survey_dir
    if d is None:
        from tools.captures import write_can_log, write_serial_log
        from tools.sim.run import simulate
        d = tempfile.mkdtemp(prefix="bench_replay_sim_")
        out = simulate("survey", seed=1, duration_s=args.duration)
        write_can_log(os.path.join(d, "can.log"), out.can_messages())
        write_serial_log(os.path.join(d, "tcm2.log"), out.tcm2_lines())
    report(stages(f"sim survey seed 1 ({args.duration:.0f} s)", load_config(), Path(d) / "can.log",
                  Path(d) / "tcm2.log", args.repeat))
    return 0


if __name__ == "__main__":
    sys.exit(main())
