"""`kambara router`: the surface Zenoh router at the top end of the tether.

Topology: the vehicle's gateway (`kambara run`) is a Zenoh *peer* that listens on the
tether (gateway/vehicles/kambara-vehicle.toml) and routes for its own processes. On the
surface, this router connects to the vehicle (``tether.router_connect``) and listens
(``tether.router_listen``) for surface computers, which connect to it as *clients*
(`kambara echo/status/record`, Foxglove bridges, scripts). Only the router crosses the
tether, so the tether carries each sample once whatever the number of surface users.
The same can be done with a stock ``zenohd`` (see README, "Surface router"): the keys
below are plain Zenoh configuration.

Security, from the [tether] section (each side has its own file; empty string = off):

* user-password (Zenoh ``transport/auth/usrpwd``): ``credentials_file`` holds the one
  ``user:password`` line this side presents when it connects; ``dictionary_file`` holds
  the ``user:password`` lines it accepts from whoever connects to it. A side with a
  dictionary refuses a session that does not present one of them: the client gets no
  session at all, so no data.
* TLS (``tls/host:port`` endpoints): ``tls_certificate`` + ``tls_private_key`` are this
  side's (used when listening, and when connecting with ``tls_mtls``),
  ``tls_root_ca_certificate`` verifies the other side; ``tls_mtls`` requires certificates
  both ways.

Relative paths are relative to the configuration file. The password stays out of the
vehicle TOML (which is in git): it lives in the credentials file, mode 0600.
"""
from __future__ import annotations

import logging
import signal
import threading
import time
from pathlib import Path

from gateway.contract.config import finite_float
from gateway.contract.config import Config, ConfigError

log = logging.getLogger(__name__)


def _path(cfg: Config, p: str) -> str:
    """A [tether] path: absolute, or relative to the configuration file's directory."""
    path = Path(p)
    if not path.is_absolute() and cfg.source:
        path = Path(cfg.source).parent / path
    if not path.exists():
        raise ConfigError(f"tether: file not found: {path}")
    return str(path)


def read_credentials(path: str) -> tuple[str, str]:
    """The first ``user:password`` line of a credentials file (# comments allowed)."""
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            user, sep, password = line.partition(":")
            if not sep or not user or not password:
                break
            return user, password
    raise ConfigError(f"tether.credentials_file {path}: expected one line 'user:password'")


def tether_extra(cfg: Config, *, present: bool = True, require: bool = True) -> dict[str, object]:
    """Zenoh configuration entries (for ``Bus.open(..., extra=)``) from [tether].

    ``present``: offer this side's credentials; ``require``: demand the dictionary's.
    """
    t = cfg.tether
    extra: dict[str, object] = {}
    if present and t.credentials_file:
        user, password = read_credentials(_path(cfg, t.credentials_file))
        extra["transport/auth/usrpwd/user"] = user
        extra["transport/auth/usrpwd/password"] = password
    if require and t.dictionary_file:
        extra["transport/auth/usrpwd/dictionary_file"] = _path(cfg, t.dictionary_file)
    if t.tls_root_ca_certificate:
        extra["transport/link/tls/root_ca_certificate"] = _path(cfg, t.tls_root_ca_certificate)
    if bool(t.tls_certificate) != bool(t.tls_private_key):
        raise ConfigError("tether.tls_certificate and tether.tls_private_key go together")
    if t.tls_certificate:
        cert, key = _path(cfg, t.tls_certificate), _path(cfg, t.tls_private_key)
        extra["transport/link/tls/listen_certificate"] = cert
        extra["transport/link/tls/listen_private_key"] = key
        if t.tls_mtls:
            extra["transport/link/tls/connect_certificate"] = cert
            extra["transport/link/tls/connect_private_key"] = key
    if t.tls_mtls:
        if not (t.tls_certificate and t.tls_root_ca_certificate):
            raise ConfigError("tether.tls_mtls needs tls_certificate, tls_private_key and tls_root_ca_certificate")
        extra["transport/link/tls/enable_mtls"] = True
    return extra


# ----------------------------------------------------------------------------- command

def add_arguments(p) -> None:
    p.add_argument("--config", help="configuration file (default: the nominal kambara)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="listen here (repeatable; default tether.router_listen)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="connect to the vehicle here (repeatable; default tether.router_connect)")
    p.add_argument("--duration", type=finite_float, help="stop after S seconds (default: until a signal)")


def open_router(cfg: Config, listen=None, connect=None):
    """The router session (zenoh.Session) on the given or configured endpoints."""
    from gateway.contract.bus import open_session
    return open_session(cfg.zenoh, mode="router",
                        listen=list(listen or cfg.tether.router_listen),
                        connect=list(connect or cfg.tether.router_connect),
                        extra=tether_extra(cfg))


def run(args) -> int:
    from gateway.contract.config import load_config
    cfg = load_config(args.config)
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    try:
        session = open_router(cfg, args.listen, args.connect)
    except Exception as e:  # zenoh raises ZError: endpoint in use, bad TLS files ...
        log.error("router: cannot open the session: %s", e)
        return 1
    log.info("router %s listening on %s, connecting to %s", session.info.zid(),
             list(args.listen or cfg.tether.router_listen), list(args.connect or cfg.tether.router_connect))
    deadline = None if args.duration is None else time.monotonic() + args.duration
    seen: tuple = ()
    try:
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            now = (tuple(sorted(str(z) for z in session.info.peers_zid())),
                   tuple(sorted(str(z) for z in session.info.routers_zid())))
            if now != seen:
                log.info("router: peers %s, routers %s", list(now[0]), list(now[1]))
                seen = now
            stop.wait(1.0)
    finally:
        session.close()
    return 0
