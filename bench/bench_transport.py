"""The floor under bench_stack's CPU figure: the stack's Zenoh traffic at the nominal rates with
no work at all, CPU per process (% of one core).

    .venv/bin/python bench/bench_transport.py [--seconds 10]

Five processes pass what the onboard components pass, as empty payloads of the real sizes, over
Unix sockets in one directory: "can" puts 100 MotionPak, 20 depth and 20 thrust samples a second;
"tcm2" 10 words; "est" takes those and puts a state at each MotionPak sample; "bridge" takes the
states and every sample; "hub" (a router, like the supervisor's) carries the states to one
subscriber on the tether, which is not counted. Callbacks only read the payload.

Baseline: the same with zenoh-python's default callbacks (each subscriber's own Python thread,
a thread state built and torn down per sample); this tree: gateway.contract.bus's callbacks on
the receiving Zenoh thread, which keeps its thread state. The stack's target is 10 % of a core
in total: what the traffic alone takes of it here is what no code on top can save.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gateway.contract.bus import direct  # noqa: E402

TARGET_CPU_PCT = 10.0
ROLES = ("hub", "est", "bridge", "tcm2", "can", "tether")
SAMPLES = {"k/motionpak": 84, "k/depth": 44, "k/thrust": 100, "k/tcm2": 269}   # packed/JSON bytes
STATE_BYTES = 301
CLK_TCK = os.sysconf("SC_CLK_TCK")


def config(mode: str, listen: list[str], connect: list[str]) -> zenoh.Config:
    c = zenoh.Config()
    for key, value in (("mode", mode), ("listen/endpoints", listen), ("connect/endpoints", connect),
                       ("scouting/multicast/enabled", False)):
        c.insert_json5(key, json.dumps(value))
    c.insert_json5("timestamping/enabled", '{"router": true, "peer": true, "client": true}')
    return c


def role(name: str, d: str, seconds: float, ours: bool) -> None:
    hub, tether = f"unixsock-stream/{d}/hub.sock", f"unixsock-stream/{d}/tether.sock"
    if name == "hub":
        s = zenoh.open(config("router", [hub, tether], []))
        time.sleep(seconds)
        return
    s = zenoh.open(config("client", [], [tether]) if name == "tether" else
                   config("peer", [f"unixsock-stream/{d}/{name}.sock"], [hub]))

    def sub(key: str, callback) -> None:
        s.declare_subscriber(key, direct(callback) if ours else callback)

    def read(sample) -> None:
        sample.payload.to_bytes()
    if name in ("tether", "bridge", "est"):
        if name == "est":
            state = s.declare_publisher("k/state")
            sub("k/motionpak", lambda x: (x.payload.to_bytes(), state.put(b"s" * STATE_BYTES)))
        for key in (("k/state",) if name == "tether" else ()) + \
                   tuple(k for k in SAMPLES if name == "bridge" or k != "k/motionpak") + \
                   (("k/state",) if name == "bridge" else ()):
            sub(key, read)
        time.sleep(seconds)
        return
    time.sleep(2.0)   # the others subscribed
    keys = ("k/tcm2",) if name == "tcm2" else ("k/motionpak", "k/depth", "k/thrust")
    pubs = {k: s.declare_publisher(k) for k in keys}
    hz = 10.0 if name == "tcm2" else 100.0
    t0, i = time.monotonic(), 0
    while time.monotonic() - t0 < seconds - 3.0:
        for k, p in pubs.items():
            if k == "k/motionpak" or name == "tcm2" or i % 5 == 0:
                p.put(b"x" * SAMPLES[k])
        i += 1
        time.sleep(max(0.0, t0 + i / hz - time.monotonic()))


def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / CLK_TCK


def measure(seconds: float, ours: bool) -> dict[str, float]:
    d = tempfile.mkdtemp(prefix="bench-transport-")
    run_s = seconds + 8.0
    procs = {}
    for name in ROLES:
        procs[name] = subprocess.Popen([sys.executable, __file__, "--role", name, "--dir", d, "--seconds",
                                        str(run_s)] + (["--ours"] if ours else []))
        time.sleep(0.3)
    time.sleep(4.0)
    c0 = {n: cpu_s(p.pid) for n, p in procs.items()}
    time.sleep(seconds)
    c1 = {n: cpu_s(p.pid) for n, p in procs.items()}
    for p in procs.values():
        p.wait()
    return {n: 100.0 * (c1[n] - c0[n]) / seconds for n in procs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--role", help=argparse.SUPPRESS)
    ap.add_argument("--dir", help=argparse.SUPPRESS)
    ap.add_argument("--ours", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.role:
        role(args.role, args.dir, args.seconds, args.ours)
        return
    runs = {"baseline": measure(args.seconds, False), "this tree": measure(args.seconds, True)}
    print(f"{'process':<10}" + "".join(f"{label + ' CPU %':>18}" for label in runs))
    for name in ROLES:
        print(f"{name:<10}" + "".join(f"{r[name]:>18.1f}" for r in runs.values()))
    for label, r in runs.items():
        total = sum(v for n, v in r.items() if n != "tether")
        print(f"  {label:<9} the stack's traffic alone (tether excluded): {total:.1f} % of one core "
              f"(the stack's target <= {TARGET_CPU_PCT:.0f}: ratio {total / TARGET_CPU_PCT:.2f})")


if __name__ == "__main__":
    main()
