"""Drivers bench: decoding throughput, and latency from frame receipt to Zenoh delivery in
another process.

1. Throughput (pure decoders, one core): the frames of a simulated survey through
   ``CanDecoder.feed`` (frames/s: grouping, calibration, samples built), against the
   baseline of cantools decoding the same frames and nothing else (``decode_message`` per
   frame); the TCM2 lines through ``Tcm2Parser.feed`` (lines/s) against the baseline of the
   checksum check alone. Ratio = decoder / baseline.
2. Latency: the ADC1 emulator sends the simulated stream in real time on a python-can virtual
   bus, ``run_can`` decodes and publishes, a Zenoh subscriber in another process (connected
   over tcp/127.0.0.1) notes the wall-clock arrival of each sample. Latency = arrival - the
   frame's receive timestamp (MotionPak: the conversion's frames; THRUST_CMD: its one frame).
   p50 / p99 / max, after the first 0.5 s (session warm-up). Baseline: the same message kinds put straight on Zenoh (no driver) to the
   same kind of subscriber process.

    .venv/bin/python bench/bench_drivers.py [--seconds 8]
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

from gateway.contract import icd  # noqa: E402
from drivers.can_decoder import CanDecoder  # noqa: E402
from drivers.runner import run_can  # noqa: E402
from drivers.tcm2 import Tcm2Parser  # noqa: E402
from gateway.contract.bus import Bus  # noqa: E402
from gateway.contract.config import load_config  # noqa: E402
from gateway.contract.schema import MotionPakSample, ThrustSample  # noqa: E402
from tools.emulators.adc1_node import Adc1Node  # noqa: E402
from tools.sim.run import simulate  # noqa: E402

PROBE = REPO / "tests" / "drivers_probe.py"
WARMUP_S = 0.5


def free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def best_of(fn, n=3):
    return min(fn() for _ in range(n))


def throughput(cfg, out) -> dict:
    msgs = out.can_messages()
    lines = out.tcm2_lines()
    db = icd.database()

    def run_decoder():
        dec = CanDecoder(cfg)
        t = time.perf_counter()
        for m in msgs:
            dec.feed(m)
        dec.flush()
        return time.perf_counter() - t

    def run_cantools():
        t = time.perf_counter()
        for m in msgs:
            db.decode_message(m.arbitration_id, m.data)
        return time.perf_counter() - t

    def run_parser():
        p = Tcm2Parser(cfg)
        t = time.perf_counter()
        for ts, text in lines:
            p.feed(ts, text)
        return time.perf_counter() - t

    def run_checksum():
        t = time.perf_counter()
        for _ts, text in lines:
            if text.startswith("$") and "*" in text:
                body, _, cs = text[1:].partition("*")
                _ = icd.tcm2_checksum(body) == cs
        return time.perf_counter() - t

    import logging
    logging.getLogger("drivers").setLevel(logging.ERROR)
    d, b = best_of(run_decoder), best_of(run_cantools)
    p, c = best_of(run_parser), best_of(run_checksum)
    return {"frames": len(msgs), "decoder_frames_s": len(msgs) / d, "cantools_frames_s": len(msgs) / b,
            "lines": len(lines), "parser_lines_s": len(lines) / p, "checksum_lines_s": len(lines) / c}


def _probe(endpoint, prefix, seconds):
    pr = subprocess.Popen([sys.executable, str(PROBE), endpoint, prefix, str(seconds), "--latency"],
                          cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert pr.stdout.readline().strip() == "ready"
    return pr


def _lat(keys, prefix, kind, offset_s):
    k = keys.get(f"{prefix}/{kind.KEY}")
    if not k:
        return None
    rx = np.array(k["rx"])
    t = np.array([s["t_s"] for s in k["samples"]]) + offset_s
    warm = rx > rx[0] + WARMUP_S  # routes and publishers are declared on the first samples
    return (rx - t)[warm] * 1e3


def latency(cfg, out, seconds: float) -> dict:
    prefix = f"bench{uuid.uuid4().hex[:6]}/kambara"
    cfg = cfg.replace(zenoh=dataclasses.replace(cfg.zenoh, prefix=prefix))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus.open(cfg.zenoh, listen=[endpoint])
    pr = _probe(endpoint, prefix, seconds + 1.0)
    ch = f"bench-{uuid.uuid4().hex[:6]}"
    tx, rx = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    stop = threading.Event()
    th = threading.Thread(target=run_can, args=(cfg, bus, stop, rx), daemon=True)
    th.start()
    node = Adc1Node(tx, [e for e in out.events if e[0] == "can"]).start()
    res, _ = pr.communicate(timeout=seconds + 20)
    stop.set()
    node.stop()
    th.join(timeout=5)
    tx.shutdown()
    rx.shutdown()
    bus.close()
    keys = json.loads(res.strip().splitlines()[-1])["keys"]
    # MotionPak t_s = first frame's receive time - latency: add it back.
    mp = _lat(keys, prefix, MotionPakSample, cfg.sensors.motionpak.latency_s)
    thr = _lat(keys, prefix, ThrustSample, 0.0)

    # Baseline: the same payloads put straight on Zenoh, receive time = the put time.
    prefix_b = prefix + "b"
    zc = dataclasses.replace(cfg.zenoh, prefix=prefix_b)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus.open(zc, listen=[endpoint])
    pr = _probe(endpoint, prefix_b, seconds + 0.5)
    dec = CanDecoder(cfg)
    decoded = [s for m in out.can_messages() for s in dec.feed(m)]
    mps = [s for s in decoded if isinstance(s, MotionPakSample)][: int(seconds * 100)]
    t_end = time.monotonic() + seconds
    k = 0
    while time.monotonic() < t_end and k < len(mps):
        s = dataclasses.replace(mps[k], t_s=time.time())
        bus.publish(s)
        k += 1
        time.sleep(0.01)
    res, _ = pr.communicate(timeout=seconds + 20)
    bus.close()
    base = _lat(json.loads(res.strip().splitlines()[-1])["keys"], prefix_b, MotionPakSample, 0.0)
    return {"motionpak_ms": mp, "thrust_ms": thr, "baseline_ms": base}


def pct(a):
    return f"p50 {np.percentile(a, 50):.2f} ms, p99 {np.percentile(a, 99):.2f} ms, max {a.max():.2f} ms (n={len(a)})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0)
    args = ap.parse_args()
    cfg = load_config()
    out = simulate("survey", 1, 60.0)
    r = throughput(cfg, out)
    print(f"CAN decoding: {r['decoder_frames_s']:,.0f} frames/s (CanDecoder, {r['frames']} frames), "
          f"baseline cantools decode_message {r['cantools_frames_s']:,.0f} frames/s, "
          f"ratio {r['decoder_frames_s'] / r['cantools_frames_s']:.2f}; "
          f"the bus carries ~{(100 * 3.2 + 20 + 1):.0f} frames/s: "
          f"{r['decoder_frames_s'] / 341:.0f}x real time")
    print(f"TCM2 parsing: {r['parser_lines_s']:,.0f} lines/s (Tcm2Parser, {r['lines']} lines), "
          f"baseline checksum only {r['checksum_lines_s']:,.0f} lines/s, "
          f"ratio {r['parser_lines_s'] / r['checksum_lines_s']:.2f}; the module sends 10 lines/s")
    live = simulate("survey", 2, args.seconds + 1.0)
    lat = latency(cfg, live, args.seconds)
    print(f"frame receipt -> Zenoh delivery in another process, MotionPak: {pct(lat['motionpak_ms'])}")
    print(f"frame receipt -> Zenoh delivery in another process, THRUST_CMD: {pct(lat['thrust_ms'])}")
    print(f"baseline (put straight on Zenoh -> other process): {pct(lat['baseline_ms'])}; "
          f"ratio p50 {np.percentile(lat['motionpak_ms'], 50) / np.percentile(lat['baseline_ms'], 50):.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
