"""A Zenoh subscriber in its own process (for the drivers' end-to-end test and bench): connects
to an endpoint, records every sample under the prefix for a while, prints one JSON summary.

    python tests/drivers_probe.py <endpoint> <prefix> <seconds> [--latency]

Prints "ready" once subscribed; at the end one JSON line: per key the encodings seen and the
decoded samples (sensor kinds: t_s and the values; health: the last report), the liveliness
tokens present, and with --latency the receive wall-clock time of every sample.
"""
from __future__ import annotations

import json
import sys
import threading
import time

import zenoh

from gateway.contract.bus import by_any_encoding, zenoh_config
from gateway.contract.config import load_config


def main() -> int:
    endpoint, prefix, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    latency = "--latency" in sys.argv
    cfg = load_config()
    session = zenoh.open(zenoh_config(cfg.zenoh, connect=[endpoint], listen=[]))
    by_encoding = by_any_encoding()
    lock = threading.Lock()
    keys: dict[str, dict] = {}

    def on_sample(sample: zenoh.Sample) -> None:
        t_rx = time.time()
        enc = str(sample.encoding)
        kind = by_encoding.get(enc)
        with lock:
            k = keys.setdefault(str(sample.key_expr), {"encodings": [], "samples": [], "rx": [], "bad": 0,
                                                        "zenoh_ts": 0})
            if enc not in k["encodings"]:
                k["encodings"].append(enc)
            if sample.timestamp is not None:
                k["zenoh_ts"] += 1
            if kind is None:
                k["bad"] += 1
                return
            try:
                k["samples"].append(kind.from_bytes(sample.payload.to_bytes(), enc).to_dict())
            except Exception:
                k["bad"] += 1
                return
            if latency:
                k["rx"].append(t_rx)

    sub = session.declare_subscriber(f"{prefix}/**", on_sample)
    time.sleep(0.3)
    print("ready", flush=True)
    time.sleep(seconds)
    alive = []
    try:
        for reply in session.liveliness().get(f"{prefix}/alive/**", timeout=1.0):
            if reply.ok is not None:
                alive.append(str(reply.ok.key_expr))
    except Exception as e:  # report, do not hide
        alive.append(f"error: {e}")
    sub.undeclare()
    with lock:
        out = {"keys": keys, "alive": sorted(alive)}
        print(json.dumps(out), flush=True)
    session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
