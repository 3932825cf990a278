"""`kambara run`: the whole onboard gateway under one supervisor.

    kambara run [--config FILE] [--sim] [--duration S] [--record DIR]
                [--zenoh-listen EP]... [--zenoh-connect EP]... [--mavlink EP]...

Components, each its own process (why: gateway/services/supervisor.py):

=========  ===============================================  =========================
name       entry point                                      in --sim
=========  ===============================================  =========================
can        drivers.runner.run_can                           on the sim CAN wire
tcm2       drivers.runner.run_tcm2                          on the emulator's pty
estimator  gateway.services.estimator_service.run
bridge     gateway.services.mavlink.bridge.run                       udpout 127.0.0.1:14550
recorder   gateway.services.recorder.run_component (--record DIR)
world      (--sim only) the simulator's event stream        ADC1 node + TCM2 device
           through tools.emulators' Adc1Node / Tcm2Device
=========  ===============================================  =========================

The supervisor's Zenoh session is the hub (mode ``zenoh.mode``: peer or router). It
listens on ``zenoh.listen`` (``service.sim_listen``, tcp/127.0.0.1:7447, with --sim)
for the tether or a surface process on this machine, with the [tether] security, and
on a private Unix socket for the components.

Exit codes: 0 stopped by SIGINT/SIGTERM or at --duration, every component stopped on
its own; 1 runtime failure (the hub could not open: endpoint in use, bad TLS file);
2 bad usage or configuration; 3 stopped, but a component ignored SIGTERM for
``service.stop_timeout_s`` and was killed.
"""
from __future__ import annotations

import logging
import os
import secrets
import shutil
import signal
import tempfile
import threading
import time
from pathlib import Path

from gateway.contract.config import finite_float
from gateway.contract.config import ConfigError, from_dict, load_raw, _merge, _resolve, NOMINAL
from gateway.services.supervisor import Component, Supervisor, configure_logging, set_realtime

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILURE, EXIT_CONFIG, EXIT_KILLED = 0, 1, 2, 3
COMPONENTS = ("can", "tcm2", "estimator", "bridge")
# SCHED_FIFO below service.realtime_priority (gateway/services/supervisor.py "Scheduling"): 0 on the
# state's path from the CAN frame to the MAVLink message; 1 the simulated hardware, behind it.
REALTIME = {**dict.fromkeys(COMPONENTS, 0), "world": 1}


def add_arguments(p) -> None:
    p.add_argument("--config", help="vehicle configuration (default: the nominal kambara)")
    p.add_argument("--sim", action="store_true", help="the simulator's hardware emulators as the hardware")
    p.add_argument("--duration", type=finite_float, metavar="S", help="stop after S seconds")
    p.add_argument("--record", metavar="DIR", help="also record everything to MCAP files in DIR")
    p.add_argument("--zenoh-listen", action="append", metavar="EP",
                   help="Zenoh listen endpoint (repeatable; replaces zenoh.listen / service.sim_listen)")
    p.add_argument("--zenoh-connect", action="append", metavar="EP",
                   help="Zenoh connect endpoint (repeatable; replaces zenoh.connect)")
    p.add_argument("--mavlink", action="append", metavar="EP",
                   help="MAVLink endpoint (repeatable; replaces mavlink.endpoints)")
    p.add_argument("--scenario", default=None, help="--sim: simulator scenario (default: the simulator's)")
    p.add_argument("--seed", type=int, default=1, help="--sim: simulator seed")
    p.add_argument("--without", action="append", default=[], choices=COMPONENTS, metavar="NAME",
                   help=f"leave a component out (repeatable): {', '.join(COMPONENTS)}")
    p.add_argument("--log-format", choices=("text", "json"), help="default service.log_format")


def build_tables(args) -> tuple[dict, str]:
    """The configuration tables with the command line's overrides (validated by the caller)."""
    path = _resolve(args.config or NOMINAL)
    tables = load_raw(path)
    over: dict = {}
    if args.zenoh_listen:
        over.setdefault("zenoh", {})["listen"] = list(args.zenoh_listen)
    elif args.sim:
        over.setdefault("zenoh", {})["listen"] = list(tables["service"]["sim_listen"])
    if args.zenoh_connect:
        over.setdefault("zenoh", {})["connect"] = list(args.zenoh_connect)
    if args.mavlink:
        over.setdefault("mavlink", {})["endpoints"] = list(args.mavlink)
    return _merge(tables, over), str(path)


def _auth(cfg, rundir: Path) -> tuple[dict, dict]:
    """Zenoh extras of the hub (the [tether] security) and of the components.

    If the hub requires user-password authentication, the components authenticate with
    a user made up for this run, added to a private copy of the dictionary.
    """
    from gateway.services.router import _path, tether_extra
    hub = tether_extra(cfg)
    child: dict = {}
    if cfg.tether.dictionary_file:
        user, password = f"kambara-{secrets.token_hex(4)}", secrets.token_urlsafe(24)
        merged = rundir / "usrpwd.txt"
        text = Path(_path(cfg, cfg.tether.dictionary_file)).read_text().rstrip("\n")
        fd = os.open(merged, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(f"{text}\n{user}:{password}\n")
        hub["transport/auth/usrpwd/dictionary_file"] = str(merged)
        child = {"transport/auth/usrpwd/user": user, "transport/auth/usrpwd/password": password}
    return hub, child


# Each component's own output on the bus: its heartbeat for the supervisor's hang watch.
# (The simulated world's output is CAN frames and serial bytes, not on the bus: not watched.)
PROGRESS_KEYS = {
    "can": ("sensors/motionpak", "sensors/depth", "sensors/thrust", "health/can"),
    "tcm2": ("sensors/tcm2", "health/tcm2"),
    "estimator": ("state", "estimator/health"),
    "bridge": ("health/mavlink",),
    "recorder": ("health/recorder",),
}


# Links of anything outside this machine's components (which reach the hub on its Unix socket).
TETHER_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws", "serial", "unixpipe", "vsock")
# Only the bridge publishes parameter changes (the keys exposed as MAVLink parameters;
# the estimator checks that too: gateway/services/estimator_service.py).
PARAM_WRITERS = ("bridge",)


def bus_authority(prefix: str, comps: list[Component]) -> dict:
    """The hub's Zenoh access control: puts on <prefix>/params are refused from every session
    but the bridge's, told apart by the Zenoh id the supervisor gives each component (one
    per run, kept across restarts), and from every link that is not the hub's Unix socket
    (the tether, a surface tool), whatever id such a peer claims."""
    for c in comps:
        c.zenoh_extra = {**c.zenoh_extra, "id": _zenoh_id()}
    others = [c.zenoh_extra["id"] for c in comps if c.name not in PARAM_WRITERS]
    subjects = [{"id": "tether", "link_protocols": list(TETHER_PROTOCOLS)}]
    if others:
        subjects.append({"id": "components", "zids": others})
    return {"enabled": True, "default_permission": "allow",
            "rules": [{"id": "params", "permission": "deny", "flows": ["ingress"], "messages": ["put", "delete"],
                       "key_exprs": [f"{prefix}/params", f"{prefix}/params/**"]}],
            "subjects": subjects,
            "policies": [{"rules": ["params"], "subjects": [s["id"] for s in subjects]}]}


def _zenoh_id() -> str:
    """A random Zenoh id (hex; Zenoh refuses a leading zero)."""
    return "%x" % (secrets.randbits(127) | 1 << 127)


def components(args, rundir: Path) -> list[Component]:
    comps: list[Component] = []
    keys = PROGRESS_KEYS
    if args.record:
        comps.append(Component("recorder", "gateway.services.recorder:run_component",
                               {"out_dir": str(Path(args.record).resolve())}, stop_last=True,
                               progress_keys=keys["recorder"]))
    if "estimator" not in args.without:
        # systemd's StateDirectory= keeps it across service restarts; else across this run's
        comps.append(Component("estimator", "gateway.services.estimator_service:run",
                               {"checkpoint": str(Path(os.environ.get("STATE_DIRECTORY") or rundir)
                                                  / "estimator-checkpoint.npz")},
                               progress_keys=keys["estimator"]))
    if "bridge" not in args.without:
        comps.append(Component("bridge", "gateway.services.mavlink.bridge:run", progress_keys=keys["bridge"]))
    if args.sim:
        wire, pty_link = str(rundir / "can-wire"), str(rundir / "tcm2")
        if "can" not in args.without:
            comps.append(Component("can", "gateway.services.service:sim_can", {"wire": wire}, progress_keys=keys["can"]))
        comps.append(Component("world", "gateway.services.service:sim_world",
                               {"wire": wire, "tcm2_link": pty_link, "scenario": args.scenario,
                                "seed": args.seed}, stop_last=True))
        if "tcm2" not in args.without:
            comps.append(Component("tcm2", "drivers.runner:run_tcm2", {"port": pty_link},
                                   wait_for=pty_link, progress_keys=keys["tcm2"]))
    else:
        if "can" not in args.without:
            comps.append(Component("can", "drivers.runner:run_can", progress_keys=keys["can"]))
        if "tcm2" not in args.without:
            comps.append(Component("tcm2", "drivers.runner:run_tcm2", progress_keys=keys["tcm2"]))
    for c in comps:
        c.realtime = REALTIME.get(c.name)
    return comps


def with_kept_compass(tables: dict, cfg):
    """The tables and configuration with the compass calibration an earlier run learned
    (estimator.compass_file, written by the estimator at its stop), when there is one. A file
    that is not such an overlay, or fails validation, is logged and left out: the vehicle
    starts on its configured calibration."""
    from gateway.services import compass_keep as compass
    path = cfg.estimator.compass_file
    if not path or not Path(os.path.expanduser(path)).is_file():
        return tables, cfg
    try:
        kept = compass.apply_kept(tables, path)
        new = from_dict(kept, cfg.source)
    except (OSError, ValueError) as e:   # a TOML syntax error and ConfigError are ValueErrors
        log.warning("compass calibration %s not applied: %s", path, e)
        return tables, cfg
    log.info("compass calibration kept from an earlier run (%s): hard iron %s uT", path,
             [round(float(v), 3) for v in new.calibration.mag_hard_iron_ut])
    return kept, new


def check_mavlink_endpoints(cfg) -> None:
    """Refuse an endpoint the bridge could never open (it would crash-loop while the service
    looked healthy), and warn when one reaches past this machine without signing: any sender
    that claims a ground station's system id may then command the vehicle and set its
    parameters (README, "MAVLink trust")."""
    from gateway.services.mavlink.links import EndpointError, parse_endpoint
    open_to = []
    for ep in cfg.mavlink.endpoints:
        try:
            kind, host, _ = parse_endpoint(ep)
        except EndpointError as e:
            raise ConfigError(f"mavlink.endpoints: {e}") from None
        if kind == "serial" or not _loopback(host):
            open_to.append(ep)
    if open_to and not cfg.mavlink.signing_key_file:
        log.warning("MAVLink signing is off (mavlink.signing_key_file) on %s: anyone who can reach it and "
                    "claims system id %s can command the vehicle and set its parameters", ", ".join(open_to),
                    "/".join(str(i) for i in cfg.mavlink.gcs_system_ids))


def _loopback(host: str) -> bool:
    import ipaddress
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def run(args) -> int:
    tables, source = build_tables(args)
    cfg = from_dict(tables, source)
    configure_logging(args.log_format or cfg.service.log_format, "service")
    tables, cfg = with_kept_compass(tables, cfg)
    if cfg.zenoh.mode == "client":
        raise ConfigError("zenoh.mode = 'client': the onboard hub routes for its components, "
                          "so kambara run needs peer (or router)")
    check_mavlink_endpoints(cfg)
    stop = threading.Event()

    def on_signal(signum, _frame) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        stop.set()

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, on_signal)
    base = os.environ.get("RUNTIME_DIRECTORY")  # systemd's RuntimeDirectory=, else /tmp
    rundir = Path(tempfile.mkdtemp(prefix="kambara-run-", dir=base))
    try:
        return _run(args, cfg, tables, source, rundir, stop)
    finally:
        shutil.rmtree(rundir, ignore_errors=True)


def _run(args, cfg, tables, source, rundir: Path, stop: threading.Event) -> int:
    from gateway.contract.bus import Bus
    hub_extra, child_extra = _auth(cfg, rundir)
    comps = components(args, rundir)
    # The components are Zenoh peers that reach one another directly (supervisor.py
    # _peer_endpoint), so no sample passes through the hub on its way between two of them;
    # each enforces the parameters' authority on what it receives, as the hub does. The hub
    # is a router: a peer would not forward the components' samples to a router on the
    # tether (kambara router), a router does.
    hub_extra["access_control"] = child_extra["access_control"] = bus_authority(cfg.zenoh.prefix, comps)
    hub_ep = f"unixsock-stream/{rundir / 'hub.sock'}"
    # The hub's Zenoh threads (started by the open, and inheriting its thread's policy) carry
    # the state to every subscriber outside the components: SCHED_FIFO like the path. The
    # supervisor's own thread, and so the components it starts, goes back to normal.
    realtime = not set_realtime(cfg.service.realtime_priority) and cfg.service.realtime_priority > 0
    try:
        hub = Bus.open(cfg.zenoh, mode="router", listen=[*cfg.zenoh.listen, hub_ep], extra=hub_extra)
    except Exception as e:  # zenoh.ZError: endpoint in use, unreadable certificate ...
        log.error("cannot open the Zenoh hub on %s: %s", list(cfg.zenoh.listen), e)
        return EXIT_FAILURE
    finally:
        if realtime:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    log.info("gateway %s%s: Zenoh on %s (prefix %s), MAVLink to %s", cfg.vehicle.name,
             " (sim)" if args.sim else "", list(cfg.zenoh.listen), cfg.zenoh.prefix,
             list(cfg.mavlink.endpoints))
    sup = Supervisor(comps, config_tables=tables, config_source=source,
                     hub_endpoint=hub_ep, child_zenoh_extra=child_extra, service_cfg=cfg.service,
                     log_format=args.log_format or cfg.service.log_format, publish=hub.publish,
                     sim=args.sim)
    if cfg.service.fork_server:
        sup.start_fork_server(stop)
    try:
        sup.run(stop, args.duration)
    finally:
        hub.close()
    log.info("stopped%s", "" if sup.clean_stop else " (a component had to be killed)")
    return EXIT_OK if sup.clean_stop else EXIT_KILLED


# ----------------------------------------------------------------------------- --sim parts

def sim_can(cfg, bus, stop, wire: str) -> None:
    """The CAN driver on the simulated wire (gateway/services/simwire.py) instead of can0."""
    from drivers.runner import run_can
    from gateway.services.simwire import WireBus
    can_bus = WireBus(wire)
    try:
        run_can(cfg, bus, stop, can_bus=can_bus)
    finally:
        can_bus.shutdown()


def sim_world(cfg, bus, stop, wire: str, tcm2_link: str, scenario: str | None, seed: int) -> None:
    """The simulated vehicle as hardware: the simulator's live event stream
    (tools.sim.run.stream) drives the ADC1 node (frames on the sim CAN wire) and the TCM2
    device (a pty; ``tcm2_link`` points at it for the driver). Real time, until ``stop``."""
    from gateway.services.simwire import WireBus
    from tools.emulators.adc1_node import Adc1Node
    from tools.emulators.tcm2_device import Tcm2Device
    from tools.sim.run import stream

    events = stream(scenario or DEFAULT_SCENARIO, seed, None, cfg)
    split = _Split(events, stop)
    can_bus = WireBus(wire)
    node = Adc1Node(can_bus, split.iterate("can"), speed=1.0)
    device = Tcm2Device(cfg, split.iterate("tcm2"))
    tmp = f"{tcm2_link}.tmp"
    os.symlink(device.port, tmp)
    os.replace(tmp, tcm2_link)  # atomic: the tcm2 driver waits for this path
    split.start()
    node.start()
    device.start()
    log.info("sim: scenario %s seed %d, CAN on %s, TCM2 on %s", scenario or DEFAULT_SCENARIO, seed,
             wire, os.path.realpath(device.port))
    try:
        while not stop.wait(0.5):
            if node.done.is_set() or not device._thread.is_alive() or not split.alive():
                raise RuntimeError("sim: an emulator or the event stream ended")
    finally:
        node.stop()
        device.stop()
        can_bus.shutdown()
        try:
            os.unlink(tcm2_link)
        except OSError:
            pass


DEFAULT_SCENARIO = "survey"


class _Split:
    """One simulator stream as two iterators, CAN and TCM2, for two emulators that each
    pace their events from their first one. The TCM2 iterator holds its first event back
    until the CAN node's clock reaches it, so both map sim time to the same wall time."""

    def __init__(self, events, stop: threading.Event, maxsize: int = 4000):
        import queue
        self._events, self._stop = events, stop
        self._q = {"can": queue.Queue(maxsize), "tcm2": queue.Queue(maxsize)}
        self._origin = None                     # (sim t, monotonic) of the first CAN event
        self._origin_set = threading.Event()
        self._thread = threading.Thread(target=self._pump, name="sim-split", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def alive(self) -> bool:
        return self._thread.is_alive()

    def _put(self, kind: str, item) -> bool:
        import queue
        while not self._stop.is_set():
            try:
                self._q[kind].put(item, timeout=0.2)
                return True
            except queue.Full:
                continue
        return False

    def _pump(self) -> None:
        try:
            for ev in self._events:
                if ev[0] in self._q and not self._put(ev[0], ev):
                    return
        finally:
            for kind in self._q:
                try:
                    self._q[kind].put_nowait(None)
                except Exception:
                    pass

    def iterate(self, kind: str):
        import queue
        first = True
        while not self._stop.is_set():
            try:
                ev = self._q[kind].get(timeout=0.2)
            except queue.Empty:
                continue
            if ev is None:
                return
            if first:
                first = False
                if kind == "can":
                    self._origin = (ev[1], time.monotonic())
                    self._origin_set.set()
                else:
                    while not self._origin_set.wait(0.2):
                        if self._stop.is_set():
                            return
                    t0, wall0 = self._origin
                    delay = wall0 + (ev[1] - t0) - time.monotonic()
                    if delay > 0 and self._stop.wait(delay):
                        return
            yield ev
