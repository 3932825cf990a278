"""Supervision of the onboard components: one OS process each, restarted when they die.

Why processes, not threads: a driver that dies must not take the others with it, and
"dies" includes what a thread cannot survive: a segfault or abort in a C extension
(python-can, pyserial, zenoh, numpy), a wedged ``read`` that never returns, memory
growth. A process can be killed and started again from nothing; a thread cannot. Each
process also has its own GIL, so the estimator's numpy work and the drivers' decoding
use both cores of the vehicle computer instead of queueing on one interpreter.
The cost is memory (one interpreter each, ~40-60 MB) and one Zenoh hop between
processes (tens of microseconds over a Unix socket; bench/bench_stack.py measures it).

Data between the processes goes over Zenoh only. The supervisor's own session is the
hub: it listens on a private Unix socket and on the configured endpoints for the tether.
Each child is a Zenoh peer that connects to the hub and listens on a Unix socket of its
own in the hub's directory (``spec["listen"]``), so the children reach one another
directly: a sample between two components is one hop, and the hub carries only what the
tether subscribes to (a hub on the path of every sample cost it some 6 % of a core in
wake-ups at the nominal rates). The onboard data path does not depend on the tether. python-can's ``virtual``
bus is in-process only, so in --sim the CAN "wire" between the simulated ADC1 and the
CAN driver is :mod:`gateway.services.simwire`.

A child runs ``python -m gateway.services.supervisor`` with its spec as JSON on stdin: the
validated configuration tables, the hub endpoint and ``target`` = "module:function",
called as ``function(cfg, bus, stop, **kwargs)`` and expected to block until ``stop``.
Child exit codes: 0 stopped when asked, 1 raised, 3 returned without being asked, 2 bad
spec; negative numbers are the signal that killed it. Children live in their own process
group (a terminal's Ctrl-C reaches only the supervisor, which stops them in order) and
get SIGTERM if the supervisor dies (PR_SET_PDEATHSIG). With :meth:`Supervisor.start_fork_server`
(``service.fork_server``) the same spec runs in a child forked from
gateway/services/forkserver.py, which has the components' modules and kernels loaded (a
restart serves within a second); it falls back to a fresh interpreter while the server is
not there. The server is not restarted if it dies: its children go with it and come back as
fresh interpreters.

Each exit is reported as a :class:`ServiceEvent` (severity as MAVLink's MAV_SEVERITY,
text short enough for one STATUSTEXT) and every component's state, pid and restart count
as :class:`ServiceHealth` at ``service.health_rate_hz``. A crashed component restarts
after ``restart_backoff_s``, doubling per consecutive crash up to
``restart_backoff_max_s``; one that stayed up ``restart_stable_s`` starts over at the
first delay. It is never given up on: on the vehicle a driver must keep trying.

Liveness. A process can be alive and still do nothing: stopped (SIGSTOP, a debugger), or
wedged in a read or a lock. Each component's own output is its heartbeat (its samples,
states or its 1 Hz health report; :attr:`Component.progress_keys`): that shows it handled
something, not only that it exists. Each component counts its puts on those keys on a shared
page (gateway/services/progress.py) that :meth:`Supervisor.step` reads, so no data message
goes to the supervisor (:meth:`Supervisor.observe` takes one seen on a subscription instead,
for a component run another way). One
whose output was flowing (5 Hz or more) and stops for ``service.hang_fast_s``, or that is
silent for ``service.hang_s`` (longer than a 1 Hz health report ever takes), is hung: it is
killed (SIGKILL: a stopped process cannot take SIGTERM), reported as a ServiceEvent (the
bridge forwards it as a STATUSTEXT) and started again at once.

Scheduling. The components on the state's path (:attr:`Component.realtime` 0: the drivers,
the estimator, the bridge) run under SCHED_FIFO at ``service.realtime_priority``
(:func:`set_realtime`), so that on a busy computer a conversion's hops are not queued behind
other processes' time slices: bench/bench_stack.py shows the state's and the MAVLink
messages' p99 age with and without it. Work that must keep up but is not on the path (the
estimator's fusion worker, the simulated world standing in for hardware that does not wait
for the computer) runs one priority below, so the path preempts it. The hub's Zenoh threads,
which carry the state to every subscriber outside the components (the tether, a controller),
run at the path's priority too (gateway/services/service.py); the supervisor's own thread,
the recorder and the fork server at normal scheduling. Where the priority is not allowed
(no root, no RLIMIT_RTPRIO) it is logged once and the process runs on at normal scheduling.
"""
from __future__ import annotations

import ctypes
import importlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

from gateway.contract.schema import Message
from gateway.contract.service_kinds import ServiceEvent, ServiceHealth
from gateway.services.progress import ProgressBoard

log = logging.getLogger(__name__)

# MAVLink MAV_SEVERITY values, so the bridge can forward events as STATUSTEXT unchanged.
SEVERITY = {"emergency": 0, "alert": 1, "critical": 2, "error": 3, "warning": 4, "notice": 5,
            "info": 6, "debug": 7}
STATUSTEXT_MAX = 50

EXIT_STOPPED, EXIT_RAISED, EXIT_BAD_SPEC, EXIT_RETURNED = 0, 1, 2, 3
EXIT_SPAWN_FAILED = 127   # (the supervisor's own record: the process never started)
# Output "flowing": FAST_COUNT messages within FAST_COUNT / FAST_HZ seconds.
FAST_COUNT, FAST_HZ = 10, 5.0


def realtime_priority(priority: int, below: int | None) -> int:
    """The SCHED_FIFO priority ``below`` the configured ``priority`` (at least 1); 0 (normal
    scheduling) when either says so."""
    return 0 if below is None or priority <= 0 else max(1, priority - below)


def set_realtime(priority: int) -> str:
    """SCHED_FIFO at ``priority`` for the calling thread and the threads it starts from now on
    (0: leave the scheduling alone). "" when set, else why not (logged)."""
    if priority <= 0:
        return ""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as e:   # EPERM without root or RLIMIT_RTPRIO; not Linux
        why = f"SCHED_FIFO {priority} not allowed ({e}): normal scheduling"
        log.warning("%s", why)
        return why
    return ""


# ----------------------------------------------------------------------------- logging

class JsonFormatter(logging.Formatter):
    """One JSON object a line: t (unix s), level, logger, component, msg, exc."""

    def __init__(self, component: str = "service"):
        super().__init__()
        self.component = component

    def format(self, record: logging.LogRecord) -> str:
        d = {"t": round(record.created, 6), "level": record.levelname, "logger": record.name,
             "component": self.component, "pid": record.process, "msg": record.getMessage()}
        if record.exc_info:
            d["exc"] = self.formatException(record.exc_info)
        return json.dumps(d, separators=(",", ":"))


def configure_logging(fmt: str, component: str = "service", level: int | None = None) -> None:
    """Set the root handler's format: "text" (the component in every line) or "json"."""
    root = logging.getLogger()
    if not root.handlers:
        root.addHandler(logging.StreamHandler())
    if level is not None:
        root.setLevel(level)
    formatter = JsonFormatter(component) if fmt == "json" else logging.Formatter(
        f"%(asctime)s %(levelname)s {component} %(name)s: %(message)s")
    for h in root.handlers:
        h.setFormatter(formatter)


# ----------------------------------------------------------------------------- components

@dataclass
class Component:
    name: str
    target: str                         # "module:function(cfg, bus, stop, **kwargs)"
    kwargs: dict[str, Any] = field(default_factory=dict)
    wait_for: str | None = None         # a path that must exist first (the sim's TCM2 pty)
    wait_for_s: float = 10.0
    stop_last: bool = False             # SIGTERM in the second wave (see Supervisor.shutdown)
    progress_keys: tuple[str, ...] = ()   # keys (under the prefix) of its output: its heartbeat
    zenoh_extra: dict[str, Any] = field(default_factory=dict)   # its own session settings (its Zenoh id)
    # SCHED_FIFO at service.realtime_priority less this (0: the state's path; 1: behind it, ahead
    # of everything else); None: normal scheduling
    realtime: int | None = None


@dataclass
class _Child:
    spec: Component
    proc: subprocess.Popen | None = None
    started_mono: float = 0.0
    restarts: int = 0
    consecutive: int = 0                # crashes without a stable run between them
    next_start: float = 0.0             # monotonic time of the next (re)start
    wait_deadline: float = 0.0          # waiting for spec.wait_for until then
    last_exit: int | None = None
    state: str = "pending"              # pending | waiting | running | backoff | stopped
    last_progress: float | None = None  # monotonic time of its last output since it started
    recent: deque = field(default_factory=lambda: deque(maxlen=FAST_COUNT))   # its last outputs' times
    hangs: int = 0
    counted: int = 0                    # its output count on the progress board, last read


class Supervisor:
    """Start the components, restart the ones that exit, stop them all on request."""

    def __init__(self, components: list[Component], *, config_tables: dict, config_source: str,
                 hub_endpoint: str, child_zenoh_extra: dict, service_cfg, log_format: str,
                 publish: Callable[[Message], None] | None = None, sim: bool = False,
                 env: dict[str, str] | None = None):
        self.children = {c.name: _Child(c) for c in components}
        self._by_key = {k: self.children[c.name] for c in components for k in c.progress_keys}
        self._tables = config_tables
        self._source = config_source
        self._hub = hub_endpoint
        self._child_extra = child_zenoh_extra
        self._svc = service_cfg
        self._log_format = log_format
        self._publish = publish or (lambda m: None)
        self._sim = sim
        self._env = env
        self._t0 = time.monotonic()
        self.events: list[ServiceEvent] = []
        self.clean_stop = True
        self._fork = None   # gateway/services/forkserver.py, with service.fork_server
        self.board = ProgressBoard(self.children)

    # -- reporting
    def _event(self, child: _Child, event: str, severity: str, text: str, code: int | None = None):
        ev = ServiceEvent(t_s=time.time(), severity=SEVERITY[severity], component=child.spec.name,
                          event=event, text=text[:STATUSTEXT_MAX], exit_code=code, restarts=child.restarts)
        self.events.append(ev)
        getattr(log, "error" if severity in ("error", "critical") else
                "warning" if severity == "warning" else "info")("%s", text)
        self._send(ev)

    def _send(self, msg: Message) -> None:
        try:
            self._publish(msg)
        except Exception as e:  # reporting must never stop supervision
            log.warning("could not publish %s: %s", type(msg).__name__, e)

    def health(self) -> ServiceHealth:
        now = time.monotonic()
        comps = {}
        for name, c in self.children.items():
            running = c.proc is not None and c.proc.poll() is None
            comps[name] = {"state": c.state, "pid": c.proc.pid if running else None,
                           "restarts": c.restarts, "hangs": c.hangs,
                           "progress_age_s": None if c.last_progress is None or not running
                           else round(now - c.last_progress, 3),
                           "up_s": round(now - c.started_mono, 3) if running else 0.0,
                           "last_exit": c.last_exit}
        return ServiceHealth(t_s=time.time(), uptime_s=round(now - self._t0, 3), sim=self._sim,
                             components=comps)

    # -- processes
    def _spawn(self, child: _Child) -> None:
        spec = {"name": child.spec.name, "target": child.spec.target, "kwargs": child.spec.kwargs,
                "config": self._tables, "source": self._source, "hub": self._hub,
                "listen": self._peer_endpoint(child.spec.name),
                "zenoh_extra": {**self._child_extra, **child.spec.zenoh_extra}, "log_format": self._log_format,
                "log_level": logging.getLogger().getEffectiveLevel(), "parent": os.getpid(),
                "realtime_priority": realtime_priority(self._svc.realtime_priority, child.spec.realtime),
                "progress": {"path": self.board.path, "slot": self.board.slots[child.spec.name],
                             "keys": list(child.spec.progress_keys)}}
        self.board.zero(child.spec.name)
        child.counted = 0
        proc = None
        if self._fork is not None and self._fork.ready():
            try:
                proc = self._fork.spawn(spec)
            except OSError as e:   # the server went: a fresh interpreter, as without it
                log.warning("%s: fork server: %s; starting a new interpreter", child.spec.name, e)
        if proc is None:
            try:
                proc = subprocess.Popen([sys.executable, "-m", "gateway.services.supervisor", child.spec.name],
                                        stdin=subprocess.PIPE, env=self._env, process_group=0)
            except OSError as e:  # out of processes or memory: try again after the back-off
                log.error("%s: cannot start a process: %s", child.spec.name, e)
                child.started_mono = time.monotonic()
                self._on_exit(child, EXIT_SPAWN_FAILED)
                return
            try:
                proc.stdin.write(json.dumps(spec).encode())
                proc.stdin.close()
            except BrokenPipeError:
                pass  # it died at once; poll() reports it
        child.proc, child.started_mono, child.state = proc, time.monotonic(), "running"
        child.last_progress = None
        child.recent.clear()
        if child.restarts:
            self._event(child, "started", "notice", f"{child.spec.name} restarted (#{child.restarts})")
        else:
            self._event(child, "started", "info", f"{child.spec.name} started pid {proc.pid}")

    def _peer_endpoint(self, name: str) -> str | None:
        """The Unix socket a component listens on, beside the hub's, so that the components
        reach one another directly (Zenoh peers) rather than through the hub."""
        scheme, sep, path = self._hub.partition("/")
        if scheme != "unixsock-stream" or not sep:
            return None
        return f"{scheme}/{os.path.join(os.path.dirname(path), name + '.sock')}"

    def _on_exit(self, child: _Child, code: int) -> None:
        now = time.monotonic()
        child.last_exit, child.proc = code, None
        if now - child.started_mono >= self._svc.restart_stable_s:
            child.consecutive = 0
        child.consecutive += 1
        delay = min(self._svc.restart_backoff_max_s,
                    self._svc.restart_backoff_s * 2 ** (child.consecutive - 1))
        child.restarts += 1
        child.next_start, child.state = now + delay, "backoff"
        how = f"signal {-code}" if code < 0 else f"code {code}"
        self._event(child, "exited", "error", f"{child.spec.name} died ({how}), retry {delay:.1f}s", code)

    def _start_due(self, child: _Child, now: float) -> None:
        if child.spec.wait_for and not os.path.exists(child.spec.wait_for):
            if child.state != "waiting":
                child.state, child.wait_deadline = "waiting", now + child.spec.wait_for_s
            if now < child.wait_deadline:
                return
            log.warning("%s: %s did not appear within %.0f s; starting anyway", child.spec.name,
                        child.spec.wait_for, child.spec.wait_for_s)
        self._spawn(child)

    def observe(self, key: str) -> None:
        """A message on ``key`` (under the prefix) arrived at the hub: its component's progress.
        Called on a Zenoh thread; it only stores a time."""
        child = self._by_key.get(key)
        if child is not None and child.proc is not None:
            self._progressed(child, time.monotonic(), 1)

    def _progressed(self, child: _Child, now: float, n: int) -> None:
        child.last_progress = now
        child.recent.extend([now] * min(n, FAST_COUNT))

    def _read_board(self, child: _Child, now: float) -> None:
        """The child's output since the last look (its count on the progress board)."""
        n = self.board.count(child.spec.name)
        if n > child.counted:
            self._progressed(child, now, n - child.counted)
        child.counted = n

    def _hung(self, child: _Child, now: float) -> float | None:
        """How long a running child has made no progress, when that is a hang; else None."""
        last = child.last_progress
        if not child.spec.progress_keys or last is None:   # none yet: still starting
            return None
        r = child.recent
        flowing = len(r) == r.maxlen and r[-1] - r[0] <= FAST_COUNT / FAST_HZ
        silent = now - last
        return silent if silent > (self._svc.hang_fast_s if flowing else self._svc.hang_s) else None

    def _kill_hung(self, child: _Child, silent: float) -> None:
        proc = child.proc
        try:
            proc.kill()   # SIGKILL: a stopped process cannot take SIGTERM
        except ProcessLookupError:
            pass
        proc.wait()
        child.hangs += 1
        child.restarts += 1
        child.last_exit, child.proc = proc.returncode, None
        child.next_start, child.state = time.monotonic(), "backoff"   # at once: it did not crash
        self._event(child, "hung", "error", f"{child.spec.name} hung {silent:.1f}s: killed, restarting",
                    proc.returncode)

    def step(self) -> None:
        """One pass: reap exits, kill the hung, start what is due."""
        now = time.monotonic()
        for child in self.children.values():
            if child.proc is not None:
                code = child.proc.poll()
                if code is not None:
                    self._on_exit(child, code)
                    continue
                self._read_board(child, now)
                if (silent := self._hung(child, now)) is not None:
                    self._kill_hung(child, silent)
            elif now >= child.next_start:
                self._start_due(child, now)

    def start_fork_server(self, stop: threading.Event, timeout_s: float = 120.0) -> None:
        """Start the fork server and wait until it has loaded (what every first start would
        have spent importing anyway); without it by then, components start as new interpreters."""
        from gateway.services.forkserver import ForkServer
        first = {"config": self._tables, "source": self._source, "parent": os.getpid(),
                 "log_format": self._log_format, "log_level": logging.getLogger().getEffectiveLevel()}
        self._fork = ForkServer(first, self._env).start()
        deadline = time.monotonic() + timeout_s
        while not stop.is_set() and time.monotonic() < deadline and self._fork.alive():
            if self._fork.ready(0.1):
                return
        log.warning("fork server not ready: components start as new interpreters")

    def run(self, stop: threading.Event, duration_s: float | None = None, poll_s: float = 0.05) -> None:
        deadline = None if duration_s is None else time.monotonic() + duration_s
        period = 1.0 / self._svc.health_rate_hz
        next_health = time.monotonic()
        try:
            while not stop.is_set():
                self.step()
                now = time.monotonic()
                if now >= next_health:
                    self._send(self.health())
                    next_health = now + period
                if deadline is not None and now >= deadline:
                    log.info("duration %.1f s reached", duration_s)
                    break
                stop.wait(poll_s)
        finally:
            self.shutdown()

    def shutdown(self) -> bool:
        """SIGTERM to every child, SIGKILL to those still up after stop_timeout_s.

        Two waves within that bound: first the consumers of the hardware and the bus,
        then the ``stop_last`` ones (the simulated hardware, so drivers do not log a lost
        device on the way out; the recorder, so it keeps the last messages).
        Returns True when all stopped on their own."""
        deadline = time.monotonic() + self._svc.stop_timeout_s
        first_wave_end = time.monotonic() + 0.5 * self._svc.stop_timeout_s
        clean = True
        for wave, wave_end in ((False, first_wave_end), (True, deadline)):
            running = [c for c in self.children.values() if c.spec.stop_last == wave
                       and c.proc is not None and c.proc.poll() is None]
            for c in running:
                try:
                    c.proc.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
            for c in running:
                try:
                    c.proc.wait(max(0.0, (deadline if wave else wave_end) - time.monotonic()))
                except subprocess.TimeoutExpired:
                    if not wave:
                        continue  # still has until the deadline, after the second wave's SIGTERM
        for c in self.children.values():
            if c.proc is not None and c.proc.poll() is None:
                try:
                    c.proc.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    clean = False
                    c.proc.kill()
                    c.proc.wait()
                    self._event(c, "killed", "warning", f"{c.spec.name} did not stop: killed")
        for c in self.children.values():
            if c.proc is not None:
                c.last_exit = c.proc.returncode
            c.proc, c.state = None, "stopped"
        self._send(self.health())
        if self._fork is not None:
            self._fork.close()
        self.board.close()
        self.clean_stop = clean
        return clean


# ----------------------------------------------------------------------------- child side

def _die_with_parent(parent: int) -> None:
    """PR_SET_PDEATHSIG: SIGTERM when the supervisor goes, however it goes."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    except OSError:
        pass
    if os.getppid() != parent:  # it is already gone
        os._exit(EXIT_STOPPED)


def _unlink(path: str) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass


def resolve(target: str) -> Callable:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def child_main(name: str) -> int:
    try:
        spec = json.loads(sys.stdin.read())
    except json.JSONDecodeError as e:
        print(f"gateway.services.supervisor {name}: bad spec on stdin: {e}", file=sys.stderr)
        return EXIT_BAD_SPEC
    return run_spec(spec)


def run_spec(spec: dict) -> int:
    """A component's process from its spec (a fresh interpreter's, or a fork server's child)."""
    name = spec["name"]
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the supervisor decides; it sends SIGTERM
    _die_with_parent(spec["parent"])
    configure_logging(spec["log_format"], name, spec.get("log_level", logging.INFO))
    set_realtime(spec.get("realtime_priority", 0))   # before Bus.open: Zenoh's threads inherit it
    from gateway.contract.bus import Bus
    from gateway.contract.config import from_dict
    cfg = from_dict(spec["config"], spec["source"])
    try:
        fn = resolve(spec["target"])
        listen = spec.get("listen")
        if listen:   # a killed predecessor's socket file: ours to take over
            _unlink(listen.partition("/")[2])
        bus = Bus.open(cfg.zenoh, mode="peer" if listen else "client", connect=[spec["hub"]],
                       listen=[listen] if listen else [], extra=spec["zenoh_extra"])
    except Exception:
        log.error("%s cannot start:\n%s", spec["target"], traceback.format_exc())
        return EXIT_RAISED
    progress = spec.get("progress")
    if progress and progress["keys"]:
        from gateway.services.progress import ProgressCounter
        bus.count_puts(progress["keys"], ProgressCounter(progress["path"], progress["slot"]).tick)
    token = bus.liveliness_token(name)
    code = EXIT_STOPPED
    try:
        fn(cfg, bus, stop, **spec["kwargs"])
        if not stop.is_set():
            log.error("%s returned without being asked to stop", spec["target"])
            code = EXIT_RETURNED
    except Exception:
        log.error("%s raised:\n%s", spec["target"], traceback.format_exc())
        code = EXIT_RAISED
    finally:
        try:
            token.undeclare()
            bus.close()
        except Exception:
            pass
    logging.shutdown()
    return code


if __name__ == "__main__":
    # os._exit: a component's leftover non-daemon threads must not keep the process up.
    _code = child_main(sys.argv[1] if len(sys.argv) > 1 else "component")
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(_code)
