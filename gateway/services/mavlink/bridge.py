"""The bridge loop: Zenoh in, MAVLink 2 out to every configured endpoint, requests answered.

One thread owns all MAVLink I/O. Zenoh callbacks (their own threads) only queue the decoded
message with its receipt time and wake the loop through a pipe; the loop then updates the
World and sends every state-driven message that is due, so a state goes out within one pass
of the loop (bench/bench_mavlink.py measures it). The loop also waits on every link's
sockets, answers requests (commands.Protocol), sends the timer-driven messages, tracks ground
stations by their heartbeats (``<prefix>/mavlink/links``), turns World events into STATUSTEXT
and publishes its own health on ``health/mavlink`` once a second.

``run(cfg, bus, stop)`` is the service entry point.
"""
from __future__ import annotations

import logging
import os
import select
import struct
import sys
import threading
import time
from collections import Counter, deque
from pathlib import Path

from gateway.contract.config import Config
from gateway.contract.schema import (DepthSample, DriverHealth, EstimatorHealth, MotionPakSample, Tcm2Sample,
                            ThrustSample, VehicleState)

from . import mavlink as mav
from .commands import Protocol
from .links import Link, make_links
from gateway.contract.service_kinds import GcsLink, ParamChange, ServiceEvent
from .params import ParamDef, Params
from .signing import Security
from .telemetry import GROUPS, Scheduler, Telemetry
from .world import World

log = logging.getLogger(__name__)

# The supervisor's operator events (gateway/services/supervisor.py), forwarded as STATUSTEXT.
EXTRA_KINDS: tuple = (ServiceEvent,)

STATUSTEXT_PER_S = 5          # at most this many STATUSTEXT events a second; the rest are counted
REPLY_TEXT_PER_S = 20         # ... and this many refusal explanations (a GCS fuzzing us gets no more)
HEALTH_PERIOD_S = 1.0         # health/mavlink, like every driver's DriverHealth
CHECK_PERIOD_S = 0.1          # World silence checks (sensor lost), well below sensor_lost_s
MAX_WAIT_S = 0.05             # longest select() wait: link upkeep and stop checks
INBOX_MAX = 10_000            # Zenoh messages queued for the loop (about 30 s of every input)


class Tlog:
    """A .tlog: each packet in either direction, prefixed by its big-endian uint64 wall time in
    microseconds (the format MAVProxy writes and pymavlink's mavlogfile reads)."""

    def __init__(self, path: str | Path):
        p = Path(os.path.expanduser(str(path)))
        p.parent.mkdir(parents=True, exist_ok=True)
        self.path = p
        self.f = open(p, "ab")
        self.packets = 0

    def write(self, buf: bytes) -> None:
        self.f.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))
        self.packets += 1

    def flush(self) -> None:
        self.f.flush()

    def close(self) -> None:
        self.f.close()


class _Fanout:
    """The encoder's file: writes each packed message to the chosen links (and the tlog)."""

    def __init__(self, bridge: "Bridge"):
        self.bridge = bridge
        self.dest: tuple[Link, str | None] | None = None   # None: every link, every peer

    def write(self, buf: bytes) -> None:
        b = self.bridge
        if self.dest is None:
            for link in b.links:
                link.write(buf)
        else:
            link, peer = self.dest
            link.write(buf, peer)
        if b.tlog is not None:
            b.tlog.write(buf)


class Bridge:
    def __init__(self, cfg: Config, bus=None, *, tlog: str | Path | None = None,
                 params_file: str | Path | None = None, clock=time.monotonic):
        self.clock = clock
        self.bus = bus
        self.security = Security(cfg.mavlink)
        self.params = Params(cfg, overlay=params_file, publish=self._publish_param,
                             on_change=self._param_changed)
        self.cfg = cfg = self.params.cfg      # the vehicle file with the persisted parameters
        self.world = World(cfg)
        self.tel = Telemetry(cfg, self.world, clock())
        self.sched = Scheduler(cfg)
        self.fanout = _Fanout(self)
        self.encoder = mav.MAVLink(self.fanout, srcSystem=cfg.mavlink.system_id,
                                   srcComponent=cfg.mavlink.component_id)
        self.security.setup_encoder(self.encoder)
        self.proto = Protocol(cfg, self.tel, self.sched, self.params, self.security, self.send,
                              notify=lambda sev, text, reply: self.statustext(sev, text, self.clock(), reply))
        self.links = make_links(cfg.mavlink.endpoints, peer_timeout_s=cfg.mavlink.link_timeout_s)
        path = tlog if tlog is not None else cfg.mavlink.tlog_file
        self.tlog = Tlog(path) if path else None
        self.parsers: dict[tuple[int, str], mav.MAVLink] = {}
        self.gcs: dict[tuple[int, str, int, int], float] = {}   # (link, peer, sys, comp) -> last heartbeat
        self.counts: Counter[str] = Counter()
        self.inbox: deque = deque()
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_r, False)
        os.set_blocking(self._wake_w, False)
        self._fd_link: dict[int, tuple[Link, object]] = {}
        self._statustext_times: dict[bool, deque[float]] = {False: deque(), True: deque()}
        self._next_check = self._next_health = 0.0
        self._busy_s = 0.0
        self._load_t0 = clock()
        self._subs = []
        self._token = None
        self._open = False

    # ------------------------------------------------------------------ set-up

    def open(self) -> "Bridge":
        for link in self.links:
            try:
                link.open()
            except OSError as e:
                # A busy port is a configuration error worth stopping for.
                raise OSError(e.errno, f"mavlink endpoint {link.endpoint}: {e.strerror}") from None
        if self.bus is not None:
            self._subscribe()
            try:
                # the supervisor's name for the component, so that it is announced once
                self._token = self.bus.liveliness_token("bridge")
            except Exception as e:  # noqa: BLE001 - liveliness is a nicety
                log.debug("no liveliness token: %s", e)
            self.params.announce_all()
        self._open = True
        log.info("MAVLink bridge: system %d component %d, endpoints %s, signing %s, %d parameters",
                 self.cfg.mavlink.system_id, self.cfg.mavlink.component_id,
                 ", ".join(link.endpoint for link in self.links), "on" if self.security.signing else "off",
                 self.params.count)
        return self

    def _subscribe(self) -> None:
        def queue(msg) -> None:
            if len(self.inbox) >= INBOX_MAX:   # the loop is stalled: drop, count, keep memory flat
                self.counts["inbox_dropped"] += 1
                return
            self.inbox.append((self.clock(), msg))
            try:
                os.write(self._wake_w, b"x")
            except (BlockingIOError, OSError):
                pass  # the loop is already awake (pipe full) or closing

        def bad(key: str, e: Exception) -> None:
            self.counts["zenoh_undecodable"] += 1
            if self.counts["zenoh_undecodable"] <= 10:
                log.warning("undecodable sample on %s: %s", key, e)

        for kind in (VehicleState, EstimatorHealth, DriverHealth, MotionPakSample, DepthSample,
                     Tcm2Sample, ThrustSample, *EXTRA_KINDS):
            self._subs.append(self.bus.subscribe(kind, queue, on_error=bad))

    def close(self) -> None:
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001 - session already closed
                pass
        self._subs.clear()
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:  # noqa: BLE001
                pass
        for link in self.links:
            link.close()
        if self.tlog is not None:
            self.tlog.close()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._open = False

    # ------------------------------------------------------------------ sending

    def send(self, msg, link: Link | None = None, peer: str | None = None) -> None:
        """Pack (and sign) once, write to one link/peer or to all of them."""
        self.fanout.dest = None if link is None else (link, peer)
        try:
            self.encoder.send(msg)
            self.counts["tx"] += 1
        except Exception as e:  # noqa: BLE001 - a builder bug must not stop the loop
            self.counts["tx_error"] += 1
            if self.counts["tx_error"] <= 10:
                log.exception("cannot send %s: %s", msg.get_type() if hasattr(msg, "get_type") else msg, e)
        finally:
            self.fanout.dest = None

    def statustext(self, severity: int, text: str, now: float, reply=None) -> None:
        """A STATUSTEXT to every link, or through ``reply`` to one requester (rate-limited)."""
        times = self._statustext_times[reply is not None]
        while times and now - times[0] > 1.0:
            times.popleft()
        if len(times) >= (STATUSTEXT_PER_S if reply is None else REPLY_TEXT_PER_S):
            self.counts["statustext_suppressed"] += 1
            return
        times.append(now)
        log.info("STATUSTEXT %d: %s", severity, text)
        out = mav.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0)
        if reply is None:
            self.send(out)
        else:
            reply(out)

    # ------------------------------------------------------------------ the loop

    def serve(self, stop: threading.Event) -> None:
        if not self._open:
            self.open()
        try:
            while not stop.is_set():
                self.step()
        finally:
            self.close()

    def step(self, max_wait: float = MAX_WAIT_S) -> None:
        now = self.clock()
        timeout = max(0.0, min(max_wait, self.sched.next_deadline("timer") - now, self._next_check - now))
        fds = [self._wake_r]
        self._fd_link = {}
        for link in self.links:
            for f in link.fds():
                fds.append(f)
                self._fd_link[f.fileno()] = (link, f)
        try:
            ready, _, _ = select.select(fds, [], [], timeout)
        except (OSError, ValueError) as e:  # a link closed under us; it reopens in maintain()
            log.debug("select: %s", e)
            ready = []
        t0 = self.clock()
        for f in ready:
            if f == self._wake_r:
                try:
                    os.read(self._wake_r, 65536)
                except BlockingIOError:
                    pass
                continue
            link, obj = self._fd_link.get(f.fileno(), (None, None))
            if link is not None:
                self._read(link, obj)
        self._drain_inbox()
        now = self.clock()
        self._timers(now)
        for link in self.links:
            try:
                link.maintain(now)
            except Exception as e:  # noqa: BLE001 - keep serving the other links
                self.counts["link_error"] += 1
                log.warning("%s: %s", link.endpoint, e)
        self._busy_s += self.clock() - t0

    def _read(self, link: Link, obj) -> None:
        li = self.links.index(link)
        try:
            chunks = link.read(obj)
        except Exception as e:  # noqa: BLE001
            self.counts["link_error"] += 1
            log.warning("%s: read failed: %s", link.endpoint, e)
            return
        for peer, data in chunks:
            parser = self.parsers.get((li, peer))
            if parser is None:
                parser = self.parsers[(li, peer)] = self.security.parser()
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception as e:  # noqa: BLE001 - pymavlink raises on some garbage even when robust
                self.counts["bad_data"] += 1
                self.tel.comm_errors += 1
                parser.buf, parser.buf_index = bytearray(), 0
                log.debug("%s %s: parse error %s", link.endpoint, peer, e)
                continue
            for msg in msgs:
                self._incoming(msg, link, peer)

    def _incoming(self, msg, link: Link, peer: str) -> None:
        self.tel.comm_total += 1
        if msg.get_type() == "BAD_DATA":
            self.counts["bad_data"] += 1
            self.tel.comm_errors += 1
            return
        hdr = msg.get_header()
        if hdr.srcSystem == self.cfg.mavlink.system_id and hdr.srcComponent == self.cfg.mavlink.component_id:
            self.counts["own_echo"] += 1  # our own packets looped back by a router
            return
        self.counts["rx"] += 1
        if self.tlog is not None:
            self.tlog.write(msg.get_msgbuf())
        if msg.get_type() == "HEARTBEAT":
            self._heartbeat(msg, link, peer)
            return
        source = f"{hdr.srcSystem}/{hdr.srcComponent} {link.endpoint} {peer}"

        def reply(out) -> None:
            self.send(out, link, peer)
        try:
            self.proto.handle(msg, reply, source)
        except Exception as e:  # noqa: BLE001 - a malformed request must not stop the bridge
            self.counts["handler_error"] += 1
            if self.counts["handler_error"] <= 10:
                log.exception("handling %s from %s: %s", msg.get_type(), source, e)

    # ------------------------------------------------------------------ Zenoh inputs

    def _drain_inbox(self) -> None:
        """Everything queued by Zenoh goes into the World; the messages it drives are sent once
        per batch, from the newest input (under overload older states are only counted, so
        the bridge degrades to "latest state at the rates asked" instead of falling behind)."""
        triggers: set[str] = set()
        while self.inbox:
            rx, msg = self.inbox.popleft()
            try:
                self._take(msg, rx, triggers)
            except Exception as e:  # noqa: BLE001 - fields of the wrong type: skip, count
                self.counts["input_error"] += 1
                if self.counts["input_error"] <= 10 or self.counts["input_error"] % 1000 == 0:
                    log.warning("cannot use a %s (%d so far): %r", type(msg).__name__,
                                self.counts["input_error"], e)
        for trigger in triggers:
            self._send_due(trigger, self.clock())

    def _take(self, msg, rx: float, triggers: set[str]) -> None:
        """One Zenoh input into the World; adds the triggers it drives."""
        w = self.world
        if isinstance(msg, VehicleState):
            w.on_state(msg, rx)
            triggers.add("state")
        elif isinstance(msg, EstimatorHealth):
            w.on_estimator(msg, rx)
        elif isinstance(msg, DriverHealth):
            if msg.driver != "mavlink":
                w.on_driver(msg, rx)
        elif isinstance(msg, ServiceEvent):
            # The supervisor's events (component started, crashed, restarted) are written
            # for STATUSTEXT: MAV_SEVERITY and at most 50 characters.
            w.events.append((max(0, min(7, int(msg.severity))), msg.text))
        else:
            w.on_sample(msg, rx)
            if isinstance(msg, MotionPakSample):
                triggers.add("motionpak")
            elif isinstance(msg, DepthSample):
                triggers.add("depth")

    def _send_due(self, trigger: str, now: float) -> None:
        for msgid in self.sched.messages(trigger):
            if self.sched.due(msgid, now):
                try:
                    out = self.tel.build(msgid, now)
                except Exception as e:  # noqa: BLE001 - a malformed bus message must not stop the loop
                    # The schema checks fields are present, not their types or lengths.
                    self.counts["build_error"] += 1
                    if self.counts["build_error"] <= 10 or self.counts["build_error"] % 1000 == 0:
                        log.warning("cannot build message %d (%d so far): %r", msgid,
                                    self.counts["build_error"], e)
                    continue
                if out is not None:
                    self.send(out)

    # ------------------------------------------------------------------ timers

    def _timers(self, now: float) -> None:
        self._send_due("timer", now)
        if now >= self._next_check:
            self._next_check = now + CHECK_PERIOD_S
            self.world.check(now)
            while self.world.events:
                sev, text = self.world.events.popleft()
                self.statustext(sev, text, now)
            self._gcs_timeouts(now)
            if self.tlog is not None:
                self.tlog.flush()
        if now >= self._next_health:
            self._next_health = now + HEALTH_PERIOD_S
            self._load()
            self._publish_health()

    def _load(self) -> None:
        now = self.clock()
        span = now - self._load_t0
        if span > 0:
            self.tel.load_pct = 100.0 * self._busy_s / span
        self._busy_s, self._load_t0 = 0.0, now

    # ------------------------------------------------------------------ ground stations

    def _heartbeat(self, msg, link: Link, peer: str) -> None:
        hdr = msg.get_header()
        if msg.type != mav.MAV_TYPE_GCS and hdr.srcSystem not in self.security.gcs_ids:
            return  # another vehicle or a companion component
        key = (self.links.index(link), peer, hdr.srcSystem, hdr.srcComponent)
        first = key not in self.gcs
        self.gcs[key] = self.clock()
        if first:
            log.info("GCS %d/%d connected on %s %s", hdr.srcSystem, hdr.srcComponent, link.endpoint, peer)
            self._publish_link(key, True)

    def _gcs_timeouts(self, now: float) -> None:
        for key, seen in list(self.gcs.items()):
            if now - seen > self.cfg.mavlink.link_timeout_s:
                del self.gcs[key]
                log.info("GCS %d/%d lost on %s %s", key[2], key[3], self.links[key[0]].endpoint, key[1])
                self._publish_link(key, False)

    def _publish_link(self, key, connected: bool) -> None:
        self.counts["gcs_connected" if connected else "gcs_lost"] += 1
        if self.bus is None:
            return
        li, peer, sysid, compid = key
        try:
            self.bus.publish(GcsLink(time.time(), self.links[li].endpoint, peer, sysid, compid, connected,
                                     "connected" if connected else "lost", len(self.gcs)))
        except Exception as e:  # noqa: BLE001
            log.warning("publishing a link event failed: %s", e)

    # ------------------------------------------------------------------ parameters

    def _publish_param(self, change: ParamChange) -> None:
        if self.bus is not None:
            self.bus.publish(change)

    def _param_changed(self, cfg: Config, d: ParamDef) -> None:
        # Apply what the bridge itself uses; the rest is the estimator's and drivers' (Zenoh).
        if not hasattr(self, "world"):
            return  # restoring the overlay during __init__: everything is built from params.cfg
        self.cfg = cfg
        self.world.cfg = self.tel.cfg = self.proto.cfg = cfg
        if d.key.startswith("mavlink.") and d.key.endswith("_rate_hz"):
            for group, key in GROUPS.items():
                if f"mavlink.{key}" == d.key:
                    self.sched.set_group_rate(group, getattr(cfg.mavlink, key))
        if d.key == "mavlink.link_timeout_s":
            for link in self.links:
                if hasattr(link, "peer_timeout_s"):
                    link.peer_timeout_s = cfg.mavlink.link_timeout_s

    # ------------------------------------------------------------------ health

    def health(self) -> DriverHealth:
        rejects = dict(self.security.refused)
        rejects.update({f"param_{k}": v for k, v in self.params.rejects.items()})
        for k in ("bad_data", "handler_error", "tx_error", "build_error", "input_error",
                  "zenoh_undecodable", "statustext_suppressed", "inbox_dropped"):
            if self.counts[k]:
                rejects[k] = self.counts[k]
        links = {link.endpoint: {"peers": len(link.peers()), "rx_bytes": link.stats.rx_bytes,
                                 "tx_bytes": link.stats.tx_bytes, "tx_dropped": link.stats.tx_dropped,
                                 "errors": link.stats.errors} for link in self.links}
        return DriverHealth(time.time(), "mavlink", bool(self.gcs), self.counts["rx"], self.counts["tx"],
                            0, rejects, "", {"gcs": len(self.gcs), "links": links,
                                             "system_id": self.cfg.mavlink.system_id,
                                             "load_pct": round(self.tel.load_pct, 1),
                                             "param_sets": self.params.sets, "inbox_depth": len(self.inbox)})

    def _publish_health(self) -> None:
        if self.bus is None:
            return
        try:
            self.bus.publish(self.health(), name="mavlink")
        except Exception as e:  # noqa: BLE001
            log.debug("health publish failed: %s", e)


def run(cfg: Config, bus, stop: threading.Event, **kw) -> None:
    """Serve MAVLink until ``stop`` is set (the service entry point). Threads switch every
    0.5 ms, not 5: a state that Zenoh's thread queued is sent without waiting for the GIL."""
    sys.setswitchinterval(0.0005)
    Bridge(cfg, bus, **kw).serve(stop)
