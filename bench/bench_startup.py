"""Start-up: how soon each thing serves after it starts, this tree beside a baseline checkout.

    .venv/bin/python bench/bench_startup.py --baseline-tree DIR [--dive DIR] [--hour DIR]
        [--skip-restarts] [--repeat 3]

- ``kambara --help``: process start to exit (target < 0.5 s);
- ``kambara replay`` of the first second of a capture: process start to the first row in the
  state CSV (the file grows past its header; target <= 1.5 s), and to exit;
- ``kambara replay`` end to end of ``--dive`` (a 10-minute capture: target <= 2.7 s) and
  ``--hour`` (a one-hour capture: target <= 7.2 s, 500x real time with start-up), process start
  to CSV closed (made with ``kambara sim --duration 600/3600`` when not given);
- restarts: ``kambara run --sim``; each component SIGKILLed in turn, and the time from its
  restart (the supervisor's ``service/event`` "started") to its first output on the bus again
  (its heartbeat keys, gateway/services/service.py PROGRESS_KEYS; target <= 1 s), and from the
  kill.

Baseline: ``--baseline-tree`` (a checkout of the design before, e.g. ``git worktree add
--detach DIR <rev>`` with its kernels warmed: ``python -m tools.warm_kernels`` there), run by
the same interpreter; without it only this tree's figures are printed. Best of ``--repeat``
for the one-shot commands (the machine is shared: the best run is the command's own cost).
"""
from __future__ import annotations

import argparse
import os
import resource
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

TARGETS_S = {"help": 0.5, "replay_first_row": 1.5, "dive": 2.7, "hour": 7.2, "restart": 1.0}
PROGRESS = {"can": ("sensors/motionpak",), "tcm2": ("sensors/tcm2",), "estimator": ("state",),
            "bridge": ("health/mavlink",), "world": ("sensors/motionpak",)}


def _env(tree: Path) -> dict:
    return {**os.environ, "PYTHONPATH": str(tree)}


def kambara(tree: Path, *argv: str) -> list[str]:
    return [sys.executable, "-m", "gateway.cli", *argv]


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed(tree: Path, argv: list[str], watch: Path | None = None,
          header_bytes: int = 0) -> tuple[float, float, float]:
    """(seconds to exit, seconds until ``watch`` grew past ``header_bytes`` (nan if never),
    CPU seconds of the process: on a shared machine the wall clock also holds others' work)."""
    c0 = _children_cpu_s()
    t0 = time.perf_counter()
    p = subprocess.Popen(kambara(tree, *argv), cwd=tree, env=_env(tree), stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    first = float("nan")
    while p.poll() is None:
        if watch is not None and first != first:
            try:
                if watch.stat().st_size > header_bytes:
                    first = time.perf_counter() - t0
            except OSError:
                pass
        time.sleep(0.002)
    total = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} in {tree}: exit {p.returncode}")
    if watch is not None and first != first and watch.stat().st_size > header_bytes:
        first = total
    return total, first, _children_cpu_s() - c0


def first_second(src: Path, out: Path) -> Path:
    """The first second of a capture directory (can.log, tcm2.log) into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    for name in ("can.log", "tcm2.log"):
        lines = (src / name).read_text().splitlines(keepends=True)
        t0 = float(lines[0][1:lines[0].index(")")])
        (out / name).write_text("".join(ln for ln in lines if float(ln[1:ln.index(")")]) < t0 + 1.0))
    return out


def one_shots(tree: Path, args, work: Path) -> dict[str, float]:
    res = {"help": min(timed(tree, ["--help"])[0] for _ in range(args.repeat))}
    short = first_second(args.dive, work / "one-second")
    from ekf.estimator import STATE_COLUMNS
    header = len(",".join(STATE_COLUMNS)) + 1
    out = work / f"short-{tree.name}.csv"
    runs = []
    for _ in range(args.repeat):
        out.unlink(missing_ok=True)
        runs.append(timed(tree, ["replay", "--can", str(short / "can.log"), "--tcm2", str(short / "tcm2.log"),
                                 "--out", str(out), "--no-progress"], watch=out, header_bytes=header))
    res["replay_exit"] = min(r[0] for r in runs)
    res["replay_first_row"] = min(r[1] for r in runs)
    res["replay_cpu"] = min(r[2] for r in runs)
    for key, cap in (("dive", args.dive), ("hour", args.hour)):
        if cap is None:
            continue
        o = work / f"{key}-{tree.name}.csv"
        runs = [timed(tree, ["replay", "--can", str(cap / "can.log"), "--tcm2", str(cap / "tcm2.log"),
                             "--out", str(o), "--no-progress"]) for _ in range(args.repeat)]
        res[key] = min(r[0] for r in runs)
        res[key + "_cpu"] = min(r[2] for r in runs)
    return res


def restarts(tree: Path) -> dict[str, tuple[float, float]]:
    """component -> (kill to first output, restart to first output), s."""
    from bench.bench_stack import connect, free_port, wait_running
    from gateway.contract.config import load_config
    from gateway.contract.service_kinds import ServiceEvent, ServiceHealth
    cfg = load_config()
    zep = f"tcp/127.0.0.1:{free_port()}"
    mport = free_port()
    stack = subprocess.Popen(kambara(tree, "run", "--sim", "--zenoh-listen", zep, "--mavlink",
                                     f"udpout:127.0.0.1:{mport}"), cwd=tree, env=_env(tree),
                             stderr=subprocess.DEVNULL, process_group=0)
    out: dict[str, tuple[float, float]] = {}
    try:
        bus = connect(cfg, zep)
        health: list = []
        started: dict[str, float] = {}
        seen: dict[str, float] = {}
        lock = threading.Lock()
        bus.subscribe(ServiceHealth, health.append)

        def on_event(e) -> None:
            if e.event == "started":
                with lock:
                    started[e.component] = time.time()

        bus.subscribe(ServiceEvent, on_event)
        cut = len(bus.prefix) + 1

        def on_any(s) -> None:
            with lock:
                seen[str(s.key_expr)[cut:]] = time.time()

        sub = bus.session.declare_subscriber(f"{bus.prefix}/**", on_any)
        wait_running(health, 5, str(tree))
        time.sleep(5.0)
        for name in ("can", "tcm2", "estimator", "bridge"):
            pid = health[-1].components[name]["pid"]
            keys = PROGRESS[name]
            t_kill = time.time()
            with lock:
                started.pop(name, None)
            os.kill(pid, signal.SIGKILL)
            deadline = time.monotonic() + 30.0
            first = None
            while time.monotonic() < deadline:
                with lock:
                    t_start = started.get(name)
                    if t_start is not None and all(seen.get(k, 0.0) > t_start for k in keys):
                        first = max(seen[k] for k in keys)
                        break
                time.sleep(0.005)
            out[name] = (first - t_kill, first - t_start) if first is not None else (float("nan"),) * 2
            time.sleep(5.0)   # settled, its restart count back to the first delay
        sub.undeclare()
        bus.close()
    finally:
        stack.send_signal(signal.SIGTERM)
        stack.wait(15)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline-tree", type=Path)
    ap.add_argument("--dive", type=Path, help="a 10-minute capture directory (can.log, tcm2.log)")
    ap.add_argument("--hour", type=Path, help="a one-hour capture directory")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-restarts", action="store_true")
    args = ap.parse_args()
    trees = {"baseline": args.baseline_tree.resolve()} if args.baseline_tree else {}
    trees["new"] = REPO
    with tempfile.TemporaryDirectory() as d:
        work = Path(d)
        for key, minutes in (("dive", 10), ("hour", 60)):
            if getattr(args, key) is None:
                cap = work / key
                subprocess.run(kambara(REPO, "sim", "--scenario", "survey", "--seed", "3", "--duration",
                                       str(60 * minutes), "--out", str(cap)), cwd=REPO, env=_env(REPO),
                               check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                setattr(args, key, cap)
        res = {lb: one_shots(t, args, work) for lb, t in trees.items()}
        rst = {} if args.skip_restarts else {lb: restarts(t) for lb, t in trees.items()}
    labels = list(trees)
    print(f"\n{'seconds':<34}" + "".join(f"{lb:>12}" for lb in labels) + "   target")
    rows = (("kambara --help", "help"), ("replay 1 s: first row", "replay_first_row"),
            ("replay 1 s: exit", "replay_exit"), ("  its CPU seconds", "replay_cpu"),
            ("replay 10-min dive end to end", "dive"), ("  its CPU seconds", "dive_cpu"),
            ("replay one hour end to end", "hour"), ("  its CPU seconds", "hour_cpu"))
    for title, key in rows:
        line = f"{title:<34}" + "".join(f"{res[lb].get(key, float('nan')):>12.2f}" for lb in labels)
        if key in TARGETS_S:
            v = res["new"].get(key, float("nan"))
            line += f"   <= {TARGETS_S[key]:g} (ratio {v / TARGETS_S[key]:.2f})"
        print(line)
    for name in ("can", "tcm2", "estimator", "bridge"):
        if not rst:
            break
        line = f"{'SIGKILL ' + name + ': restart -> output':<34}" + "".join(
            f"{rst[lb][name][1]:>12.2f}" for lb in labels)
        v = rst["new"][name][1]
        print(line + f"   <= {TARGETS_S['restart']:g} (ratio {v / TARGETS_S['restart']:.2f})")
        print(f"{'    (kill -> output)':<34}" + "".join(f"{rst[lb][name][0]:>12.2f}" for lb in labels))
    return 0


if __name__ == "__main__":
    sys.exit(main())
