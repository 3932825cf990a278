"""The Zenoh bus: session set-up from the configuration and typed publish/subscribe.

Keys are ``<prefix>/<Kind.KEY>``; payloads are :mod:`gateway.contract.schema` messages with their
encoding declared on every sample (packed for the high-rate kinds, JSON for the rest).
Sessions default to peer mode with explicit endpoints and multicast scouting off; Zenoh
timestamping is on so that every sample also carries the bus's own HLC time next to the
sensor time in the payload.

Subscriber callbacks run on the Zenoh thread that received the sample (``indirect=False``),
not handed to a Python thread of their own per subscriber: one wake-up a sample fewer, its
CPU and its latency (bench/bench_stack.py). A callback must therefore be short and never
wait on another sample: the services' callbacks check, decode and queue.
"""
from __future__ import annotations

import ctypes
import json
import logging
import threading
from typing import Callable, Iterable

import zenoh

from gateway.contract.config import Zenoh as ZenohConfig
from gateway.contract.schema import KINDS, Message, SchemaError

log = logging.getLogger(__name__)


def zenoh_config(zc: ZenohConfig, *, mode: str | None = None, connect: Iterable[str] | None = None,
                 listen: Iterable[str] | None = None, extra: dict | None = None) -> zenoh.Config:
    """A zenoh.Config from the [zenoh] section; keyword arguments override it."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode or zc.mode))
    conf.insert_json5("connect/endpoints", json.dumps(list(zc.connect if connect is None else connect)))
    conf.insert_json5("listen/endpoints", json.dumps(list(zc.listen if listen is None else listen)))
    conf.insert_json5("connect/timeout_ms", json.dumps(zc.connect_timeout_ms))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(zc.multicast_scouting))
    conf.insert_json5("timestamping/enabled", '{"router": true, "peer": true, "client": true}')
    for k, v in (extra or {}).items():
        conf.insert_json5(k, json.dumps(v))
    return conf


def open_session(zc: ZenohConfig, **overrides) -> zenoh.Session:
    return zenoh.open(zenoh_config(zc, **overrides))


class Bus:
    """A Zenoh session with typed publishers and subscribers under one key prefix."""

    def __init__(self, session: zenoh.Session, prefix: str, *, owns_session: bool = False):
        self.session = session
        self.prefix = prefix.rstrip("/")
        self._owns = owns_session
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[zenoh.Subscriber] = []
        self._matching: dict[str, list[bool]] = {}   # key -> [whether a subscriber matches it]
        self._listeners: list = []
        self._lock = threading.Lock()
        self._counted: frozenset[str] = frozenset()   # keys whose puts call self._count
        self._count: Callable[[], None] | None = None

    @classmethod
    def open(cls, zc: ZenohConfig, **overrides) -> "Bus":
        return cls(open_session(zc, **overrides), zc.prefix, owns_session=True)

    def key(self, kind: type[Message], **names: str) -> str:
        return f"{self.prefix}/{kind.KEY.format(**names) if names else kind.KEY}"

    def publish(self, msg: Message, **names: str) -> None:
        key = self.key(type(msg), **names)
        self._publisher(key, type(msg)).put(msg.to_wire())
        if key in self._counted:
            self._count()

    def subscribed(self, kind: type[Message], **names: str) -> bool:
        """Whether a subscriber anywhere (this session or the network) matches ``kind``'s key
        now: a message nobody reads need not be built. Kept by a matching listener (asking
        Zenoh at every message contends with its receiving threads)."""
        key = self.key(kind, **names)
        flag = self._matching.get(key)
        if flag is None:
            pub = self._publisher(key, kind)
            flag = self._matching[key] = [True]

            def changed(status) -> None:
                flag[0] = status.matching
            self._listeners.append(pub.declare_matching_listener(direct(changed)))
            flag[0] = pub.matching_status.matching   # after the listener's start: no change missed
        return flag[0]

    def _publisher(self, key: str, kind: type[Message]) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            with self._lock:
                pub = self._publishers.get(key) or self.session.declare_publisher(
                    key, encoding=zenoh.Encoding(kind.wire_encoding()))
                self._publishers[key] = pub
        return pub

    def count_puts(self, keys: Iterable[str], count: Callable[[], None]) -> None:
        """Call ``count()`` after each put on one of ``keys`` (under the prefix): the
        supervisor's view of this process's output (gateway/services/progress.py)."""
        self._count = count
        self._counted = frozenset(f"{self.prefix}/{k}" for k in keys)

    def subscribe(self, kind: type[Message], callback: Callable[[Message], None], *,
                  on_error: Callable[[str, Exception], None] | None = None, **names: str):
        """Call ``callback(msg)`` for each decoded sample; undecodable ones go to on_error."""
        key = self.key(kind, **names) if names or "{" not in kind.KEY else \
            f"{self.prefix}/{kind.KEY.split('{')[0]}*"

        def handler(sample: zenoh.Sample) -> None:
            try:
                msg = kind.from_bytes(sample.payload.to_bytes(), str(sample.encoding))
            except SchemaError as e:
                (on_error or _log_error)(str(sample.key_expr), e)
                return
            callback(msg)

        sub = self.session.declare_subscriber(key, direct(handler))
        self._subscribers.append(sub)
        return sub

    def subscribe_any(self, key_expr: str, callback: Callable[[str, Message | None, zenoh.Sample], None]):
        """Raw subscription under the prefix: decodes by the declared encoding when known."""
        by_encoding = by_any_encoding()

        def handler(sample: zenoh.Sample) -> None:
            encoding = str(sample.encoding)
            kind = by_encoding.get(encoding)
            msg = None
            if kind is not None:
                try:
                    msg = kind.from_bytes(sample.payload.to_bytes(), encoding)
                except SchemaError:
                    msg = None
            callback(str(sample.key_expr), msg, sample)

        sub = self.session.declare_subscriber(f"{self.prefix}/{key_expr}", direct(handler))
        self._subscribers.append(sub)
        return sub

    def liveliness_token(self, name: str):
        """A liveliness token at <prefix>/alive/<name>: it vanishes when this process does."""
        return self.session.liveliness().declare_token(f"{self.prefix}/alive/{name}")

    def close(self) -> None:
        for sub in self._subscribers:
            try:
                sub.undeclare()
            except Exception:  # already gone with the session
                pass
        self._subscribers.clear()
        for listener in self._listeners:
            try:
                listener.undeclare()
            except Exception:
                pass
        self._listeners.clear()
        for pub in self._publishers.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._publishers.clear()
        if self._owns:
            self.session.close()


def direct(callback: Callable) -> zenoh.handlers.Callback:
    """``callback`` run on the receiving Zenoh thread (see the module's docstring)."""
    def on_zenoh_thread(arg) -> None:
        if not getattr(_thread, "kept", False):
            _keep_thread_state()
        callback(arg)
    return zenoh.handlers.Callback(on_zenoh_thread, indirect=False)


_thread = threading.local()


def _keep_thread_state() -> None:
    """Keep this (Zenoh's) thread's Python thread state between callbacks. The binding takes
    the GIL for each callback with PyGILState_Ensure and gives it back with PyGILState_Release,
    which on a thread Python did not start deletes the thread state when its count returns to
    zero: every sample built and tore down one, a third of a callback's cost. One Ensure that
    is never released keeps the count above zero; later callbacks only take the GIL."""
    ctypes.pythonapi.PyGILState_Ensure()
    _thread.kept = True


def by_any_encoding() -> dict[str, type[Message]]:
    """Every kind by each encoding it may come in (JSON, and packed for the PACKED kinds)."""
    out = {k.encoding(): k for k in KINDS.values()}
    out.update({k.packed_encoding(): k for k in KINDS.values() if k.PACKED})
    return out


def _log_error(key: str, e: Exception) -> None:
    log.warning("undecodable sample on %s: %s", key, e)
