"""Run inside a mount namespace with a small tmpfs at argv[1] (tests/test_recorder_full_disk.py):
a recorder fills it, the operator frees space, the recorder goes on. Prints a JSON report."""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

from gateway.contract.config import load_config
from gateway.services.recorder import McapRecorder, read_mcap


def main(out: Path) -> dict:
    rc = dataclasses.replace(load_config().recorder, min_free_mb=0.1, flush_s=0.05, compression="none")
    events = []
    rec = McapRecorder(out, rc, on_event=lambda sev, text: events.append((sev, text, rec.stats.written))).start()
    payload = json.dumps({"noise": os.urandom(600).hex()}).encode()
    offered = 0

    def offer(n: int) -> None:
        nonlocal offered
        for _ in range(n):
            rec.offer("kambara/test/noise", "application/json", payload)
            offered += 1
            time.sleep(0.0005)
    deadline = time.monotonic() + 20
    while not rec.no_space and time.monotonic() < deadline:
        offer(50)
    full_at = rec.stats.written
    offer(400)                                    # the disk stays full: one event, not one per message
    files_full = sorted(p.name for p in out.iterdir())
    for p in sorted(out.iterdir())[:1]:           # the operator frees space
        p.unlink()
    deadline = time.monotonic() + 10
    while rec.no_space and time.monotonic() < deadline:
        offer(5)
    offer(50)
    time.sleep(0.3)
    alive = rec.alive
    rec.close()
    files = {p.name: (p.stat().st_size, sum(1 for r in read_mcap(p))) for p in sorted(out.iterdir())}
    return {"events": events, "full_at": full_at, "offered": offered, "alive": alive,
            "files_when_full": files_full, "files": files, "stats": dataclasses.asdict(rec.stats)}


if __name__ == "__main__":
    print(json.dumps(main(Path(sys.argv[1]))))
