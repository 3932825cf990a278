"""``kambara bridge``: serve MAVLink 2 from the state and health on Zenoh.

    kambara bridge                                  # udpout to QGroundControl on 127.0.0.1:14550
    kambara bridge --endpoint udpin:0.0.0.0:14550 --endpoint tcpin:0.0.0.0:5760
    kambara bridge --fake-state                     # no estimator: a simulated trajectory
    kambara bridge --tlog gcs.tlog --connect tcp/192.168.2.2:7447
"""
from __future__ import annotations

import dataclasses
import logging
import signal
import threading

log = logging.getLogger("kambara.bridge")


def add_arguments(p) -> None:
    p.add_argument("--config", default=None, help="vehicle configuration file (default: the nominal Kambara)")
    p.add_argument("--endpoint", action="append", default=None,
                   help="MAVLink endpoint (udpout:H:P, udpin:H:P, tcp:H:P, tcpin:H:P, serial:DEV[:BAUD]); "
                        "repeat for several; replaces mavlink.endpoints")
    p.add_argument("--fake-state", action="store_true",
                   help="publish a simulated trajectory (tools/state_source.py) instead of waiting for the estimator")
    p.add_argument("--tlog", default=None, help="record the GCS link to this .tlog")
    p.add_argument("--params-file", default=None, help="parameter overlay (default mavlink.params_file)")
    p.add_argument("--connect", action="append", default=None, help="Zenoh endpoint to connect to")
    p.add_argument("--listen", action="append", default=None, help="Zenoh endpoint to listen on")


def run(args) -> int:
    from gateway.contract.bus import Bus
    from gateway.contract.config import load_config
    from gateway.services.mavlink.bridge import Bridge

    cfg = load_config(args.config)
    if args.endpoint:
        cfg = cfg.replace(mavlink=dataclasses.replace(cfg.mavlink, endpoints=tuple(args.endpoint)))
    bus = Bus.open(cfg.zenoh, connect=args.connect, listen=args.listen)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    source = None
    try:
        bridge = Bridge(cfg, bus, tlog=args.tlog, params_file=args.params_file)
        if args.fake_state:
            from tools.state_source import StateSource
            source = StateSource(bridge.cfg, bus).start()
            log.info("publishing a simulated state (--fake-state)")
        try:
            bridge.serve(stop)
        except KeyboardInterrupt:
            pass
    except OSError as e:
        log.error("%s", e)
        return 1
    finally:
        stop.set()
        if source is not None:
            source.stop()
        bus.close()
    return 0
