"""Surface tools: `kambara echo KEY` and `kambara status`.

Both are Zenoh clients (of the surface router, or directly of a vehicle or `run --sim`
on this machine) and decode with the documented schemas (gateway/contract/schema.py and the
kinds registered by the supervisor and the MAVLink bridge): a sample is shown by the
kind its Zenoh encoding names, never guessed from the key.

One module serves both subcommands: cli.py hands each its own parser, and
``add_arguments`` tells them apart by the parser's name.
"""
from __future__ import annotations

import collections
import json
import logging
import math
import signal
import sys
import threading
import time
from typing import Any

from gateway.contract import service_kinds  # noqa: F401  (registers the services' kinds)
from gateway.contract.config import finite_float
from gateway.contract.schema import KINDS, DriverHealth, EstimatorHealth, Message, VehicleState, parse_schema_name

log = logging.getLogger(__name__)


def surface_endpoints(cfg, connect=None) -> list[str]:
    """--connect, else zenoh.connect, else where `run --sim` listens on this machine."""
    return list(connect or cfg.zenoh.connect or cfg.service.sim_listen)


def open_surface_bus(cfg, connect=None):
    """A client Bus with this side's [tether] credentials, or None (error printed)."""
    from gateway.contract.bus import Bus
    from gateway.services.router import tether_extra
    endpoints = surface_endpoints(cfg, connect)
    try:
        return Bus.open(cfg.zenoh, mode="client", connect=endpoints, listen=[],
                        extra=tether_extra(cfg, require=False))
    except Exception as e:  # zenoh.ZError: nothing there, or credentials refused
        print(f"kambara: cannot connect to {', '.join(endpoints)} "
              f"(is it running, are the [tether] credentials right?): {e}", file=sys.stderr)
        return None


def run_surface_client(args, body) -> int:
    """Load --config, connect a surface client (--connect), stop on SIGINT/SIGTERM, and run
    ``body(cfg, bus, stop) -> exit code``; the bus is closed however body ends."""
    from gateway.contract.config import load_config
    cfg = load_config(args.config)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    bus = open_surface_bus(cfg, args.connect)
    if bus is None:
        return 1
    try:
        return body(cfg, bus, stop)
    finally:
        bus.close()


def _relative(prefix: str, key: str) -> str:
    return key[len(prefix) + 1:] if key.startswith(prefix + "/") else key


# ----------------------------------------------------------------------------- echo

def _echo_args(p) -> None:
    p.add_argument("key", help="key under the prefix, wildcards allowed: state, sensors/*, health/**")
    p.add_argument("--count", type=int, help="exit after N messages")
    p.add_argument("--raw", action="store_true", help="print the payload as received")


def echo(args, bus, stop: threading.Event) -> int:
    key = _relative(bus.prefix, args.key)
    done = threading.Event()
    n = [0]
    lock = threading.Lock()

    def on_sample(full_key: str, msg: Message | None, sample) -> None:
        with lock:
            if done.is_set():
                return
            if args.raw or msg is None:
                body = sample.payload.to_bytes().decode("utf-8", "replace")
                if msg is None and not args.raw:
                    body = f"<undecoded, encoding {sample.encoding}> {body}"
            else:
                body = json.dumps(msg.to_dict(), separators=(",", ":"))
            print(f"{_relative(bus.prefix, full_key)} {body}", flush=True)
            n[0] += 1
            if args.count is not None and n[0] >= args.count:
                done.set()

    bus.subscribe_any(key, on_sample)
    deadline = None if args.duration is None else time.monotonic() + args.duration
    while not (stop.is_set() or done.is_set()):
        if deadline is not None and time.monotonic() >= deadline:
            break
        stop.wait(0.05)
    done.set()
    return 0 if args.count is None or n[0] >= args.count else 1


# ----------------------------------------------------------------------------- status

class StatusModel:
    """What `kambara status` shows, fed by samples; render() is the text of one screen."""

    RATE_WINDOW_S = 5.0

    def __init__(self, prefix: str, max_state_age_s: float = 1.0, wall_clock=time.time):
        self.prefix = prefix
        # A state is judged by its own sensor time on this clock, not by when it arrived: one
        # that comes on time but is old (an estimator catching up after a hang) is stale.
        self.max_state_age_s, self.wall_clock = max_state_age_s, wall_clock
        self.arrivals: dict[str, collections.deque] = {}
        self.drivers: dict[str, tuple[float, DriverHealth, float | None]] = {}  # + published/s
        self.estimator: tuple[float, EstimatorHealth] | None = None
        self.state: tuple[float, VehicleState] | None = None
        self.service: tuple[float, Any] | None = None
        self.events: collections.deque = collections.deque(maxlen=6)
        self.links: dict[str, tuple[float, Message]] = {}
        self.other: dict[str, tuple[float, Any]] = {}
        self.undecodable: dict[str, tuple[int, str]] = {}   # key -> (count, the schema it claimed)
        self.alive: set[str] = set()
        self.lock = threading.Lock()

    def on_sample(self, key: str, msg: Message | None, sample=None, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        rel = _relative(self.prefix, key)
        with self.lock:
            dq = self.arrivals.setdefault(rel, collections.deque())
            dq.append(now)
            while dq and now - dq[0] > self.RATE_WINDOW_S:
                dq.popleft()
            kind = getattr(msg, "KIND", None)
            if isinstance(msg, DriverHealth):
                prev = self.drivers.get(msg.driver)
                rate = None
                if prev is not None and msg.t_s > prev[1].t_s:   # published samples a second
                    rate = (msg.published - prev[1].published) / (msg.t_s - prev[1].t_s)
                self.drivers[msg.driver] = (now, msg, rate if rate is None or rate >= 0 else None)
            elif isinstance(msg, EstimatorHealth):
                self.estimator = (now, msg)
            elif isinstance(msg, VehicleState):
                self.state = (now, msg)
            elif kind == "service_health":
                self.service = (now, msg)
            elif kind == "service_event":
                self.events.append(msg)
            elif kind == "mavlink_link":                  # a ground station came or went
                self.links[f"{msg.endpoint} {msg.peer} sys {msg.system_id}"] = (now, msg)
            elif msg is not None and not rel.startswith("sensors/"):
                self.other[rel] = (now, msg)
            elif msg is None and sample is not None and str(sample.encoding).startswith(_OURS):
                n, _ = self.undecodable.get(rel, (0, ""))
                self.undecodable[rel] = (n + 1, str(sample.encoding).split(";", 1)[1])

    def on_alive(self, key: str, present: bool) -> None:
        name = key.rsplit("/", 1)[-1]
        with self.lock:
            (self.alive.add if present else self.alive.discard)(name)

    def rate_hz(self, rel: str, now: float) -> float:
        dq = self.arrivals.get(rel)
        if not dq:
            return 0.0
        recent = [t for t in dq if now - t <= self.RATE_WINDOW_S]
        if len(recent) < 2:
            return 0.0
        span = max(now - recent[0], recent[-1] - recent[0])
        return (len(recent) - 1) / span if span > 0 else 0.0

    def render(self, header: str = "", now: float | None = None) -> str:
        now = time.monotonic() if now is None else now
        out: list[str] = []
        w = out.append
        with self.lock:
            w(f"kambara status  {time.strftime('%H:%M:%S')}  {header}")
            w(f"alive: {' '.join(sorted(self.alive)) or '-'}")
            if self.service:
                t, s = self.service
                w(f"\nservice  up {s.uptime_s:.0f} s{'  (sim)' if s.sim else ''}  report {now - t:.1f} s ago")
                w(f"  {'component':<11}{'state':<9}{'pid':>8}{'restarts':>10}{'up s':>9}  last exit")
                for name, c in sorted(s.components.items()):
                    w(f"  {name:<11}{c.get('state', '?'):<9}{str(c.get('pid') or '-'):>8}"
                      f"{c.get('restarts', 0):>10}{c.get('up_s', 0):>9.1f}  {_exit_word(c.get('last_exit'))}")
            w("\ndrivers")
            if not self.drivers:
                w("  (no health/* messages)")
            for name, (t, d, rate) in sorted(self.drivers.items()):
                if name == "mavlink":
                    continue   # shown with the ground-station links
                rejects = ",".join(f"{k}={v}" for k, v in sorted(d.rejects.items()) if v) or "-"
                w(f"  {name:<10}{'up' if d.connected else 'DOWN':<5}"
                  f"{'-' if rate is None else f'{rate:.1f}':>7} samples/s  frames {d.frames_seen:<8} "
                  f"published {d.published:<8} gaps {d.gaps:<5} rejects {rejects}  "
                  f"({now - t:.1f} s ago){'  ' + d.last_error if d.last_error else ''}")
            w("\nrates (Hz, last 5 s)")
            keys = sorted(k for k in self.arrivals if not k.startswith(("health/", "service/")))
            w("  " + "  ".join(f"{k} {self.rate_hz(k, now):.1f}" for k in keys) if keys else "  (nothing)")
            w("\nestimator")
            if self.estimator:
                t, e = self.estimator
                w(f"  mode {e.mode}  resets {e.resets}  late dropped {e.late_dropped}"
                  f"  last reset: {e.last_reset_reason or '-'}  ({now - t:.1f} s ago)")
                if e.input_rejected or e.quarantined or e.invalid_states:
                    refused = ",".join(f"{k}={v}" for k, v in sorted(e.input_rejected.items())) or "-"
                    w(f"  refused {refused}  invalid states {e.invalid_states}"
                      f"  quarantined {' '.join(e.quarantined) or '-'}")
                w("  sensors  " + "  ".join(_sensor_word(k, v) for k, v in sorted(e.sensors_ok.items()))
                  + f"  compass {e.compass}")
                # Update kinds (a TCM2 word feeds magnetometer and inclinometer updates, the
                # kinematic mode adds pseudo-measurements): counters, not sensors that can be lost.
                kinds = sorted(set(e.fused) | set(e.rejected) | set(e.test_ratios))
                if kinds:
                    w(f"  {'update':<16}{'ratio':>7}{'fused':>10}{'rejected':>10}")
                for k in kinds:
                    ratio = e.test_ratios.get(k)
                    w(f"  {k:<16}{'-' if ratio is None else f'{ratio:.2f}':>7}{e.fused.get(k, 0):>10}"
                      f"{e.rejected.get(k, 0):>10}")
            else:
                w("  (no estimator/health)")
            if self.state:
                t, s = self.state
                r, p, y = (math.degrees(a) for a in s.euler_rad)   # a person reads degrees, heading 0..360
                y %= 360.0
                age = self.wall_clock() - s.t_s
                verdict = (f"INVALID ({s.invalid_reason})" if not s.valid else
                           "STALE" if not -1.0 <= age <= self.max_state_age_s else "current")
                w(f"  state  rpy {r:7.2f} {p:7.2f} {y:7.2f} deg  depth {s.position_ned_m[2]:6.2f} m"
                  f"  mode {s.mode}  age {age:.2f} s {verdict}  ({now - t:.1f} s ago)")
            w("\nground-station links")
            bridge = self.drivers.get("mavlink")
            if bridge:
                t, b, _ = bridge
                sysid = b.extra.get("system_id")
                w(f"  bridge{'' if sysid is None else f' (MAVLink system {sysid})'}: "
                  f"{b.extra.get('gcs', 0)} GCS connected, load {b.extra.get('load_pct', 0)} %,"
                  f" rx {b.frames_seen} tx {b.published} ({now - t:.1f} s ago)")
                for ep, l in sorted(b.extra.get("links", {}).items()):
                    w(f"  {ep:<28} peers {l.get('peers', 0)}  rx {l.get('rx_bytes', 0)} B  "
                      f"tx {l.get('tx_bytes', 0)} B  dropped {l.get('tx_dropped', 0)}  errors {l.get('errors', 0)}")
            for k, (t, m) in sorted(self.links.items()):
                w(f"  {k}: {m.event} ({m.gcs_connected} connected)  {now - t:.1f} s ago")
            if not bridge and not self.links:
                w("  (no bridge health)")
            for k, (t, m) in sorted(self.other.items()):
                if k not in ("state", "estimator/health"):
                    w(f"  {k}: {_compact(m.to_dict())}")
            if self.undecodable:
                w("\nrefused (another version of a kind, or a malformed message)")
            for k, (n, schema) in sorted(self.undecodable.items()):
                ours = parse_schema_name(schema)
                kind = next((c for c in KINDS.values() if ours and c.__name__ == ours[0]), None)
                w(f"  {k}: {n} x {schema}" + (f" (this build reads {kind.schema_name()})" if kind else ""))
            if self.events:
                w("\nevents")
                for ev in self.events:
                    w(f"  {time.strftime('%H:%M:%S', time.localtime(ev.t_s))} [{ev.severity}] {ev.text}")
        return "\n".join(out)


_OURS = ("application/json;kambara.", "application/octet-stream;kambara.")   # this project's kinds' encodings


def _sensor_word(name: str, ok: bool) -> str:
    if name == "thrust":   # the estimator's "thrust" is whether THRUST_CMD is fresh: its mode
        return "thrust " + ("known (model)" if ok else "none (kinematic)")
    return f"{name} {'ok' if ok else 'LOST'}"


def _exit_word(code) -> str:
    """A component's last exit as a pilot reads it: never exited, a code, or a signal."""
    if code is None:
        return "-"
    return f"signal {-code}" if isinstance(code, int) and code < 0 else str(code)


def _compact(d: dict, limit: int = 110) -> str:
    s = json.dumps(d, separators=(",", ":"))
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _status_args(p) -> None:
    p.add_argument("--interval", type=finite_float, default=1.0, help="refresh period, s")
    p.add_argument("--count", type=int, help="exit after N screens")
    p.add_argument("--prefix", action="append", metavar="PREFIX",
                   help="a vehicle's zenoh.prefix (repeatable: a fleet on one router; default the config's)")


def status(args, cfg, bus, stop: threading.Event) -> int:
    import zenoh

    from gateway.contract.bus import Bus
    prefixes = list(dict.fromkeys(getattr(args, "prefix", None) or [bus.prefix]))
    models = [StatusModel(p) for p in prefixes]
    alive_subs = []
    for model in models:
        Bus(bus.session, model.prefix).subscribe_any("**", model.on_sample)

        def on_alive(sample, model=model) -> None:
            model.on_alive(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        alive_subs.append(bus.session.liveliness().declare_subscriber(
            f"{model.prefix}/alive/**", on_alive, history=True))
    tty = sys.stdout.isatty()
    deadline = None if args.duration is None else time.monotonic() + args.duration
    screens = 0
    try:
        while not stop.wait(args.interval):
            text = "\n\n".join(m.render(f"prefix {m.prefix}") for m in models)
            sys.stdout.write(("\x1b[H\x1b[2J" if tty else "\n" + "-" * 78 + "\n") + text + "\n")
            sys.stdout.flush()
            screens += 1
            if (args.count is not None and screens >= args.count) or \
                    (deadline is not None and time.monotonic() >= deadline):
                break
    finally:
        for sub in alive_subs:
            sub.undeclare()
    return 0


# ----------------------------------------------------------------------------- command

def add_arguments(p) -> None:
    p.add_argument("--config", help="configuration file (default: the nominal kambara)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint (repeatable; default zenoh.connect, else service.sim_listen)")
    p.add_argument("--duration", type=finite_float, help="exit after S seconds")
    (_echo_args if p.prog.split()[-1] == "echo" else _status_args)(p)


def run(args) -> int:
    if args.command == "echo":
        return run_surface_client(args, lambda cfg, bus, stop: echo(args, bus, stop))
    return run_surface_client(args, lambda cfg, bus, stop: status(args, cfg, bus, stop))
