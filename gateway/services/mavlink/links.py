"""MAVLink transports: UDP out/in, TCP client/server, serial; several at once.

Endpoint strings follow pymavlink's mavutil spelling:

- ``udpout:HOST:PORT``  send to a fixed GCS address (QGroundControl's default 14550);
  replies come back to the same socket.
- ``udpin:HOST:PORT``   listen; every address that sends to us is served until it has been
  silent for ``peer_timeout_s``.
- ``tcp:HOST:PORT``     connect to a GCS; reconnect every ``retry_s`` while it is away.
- ``tcpin:HOST:PORT``   listen for GCS connections (any number).
- ``serial:DEVICE[:BAUD]``  a telemetry radio; reopened every ``retry_s`` if it vanishes.

A link never blocks the bridge loop: sockets are non-blocking, writes that cannot go out now
are queued up to ``MAX_PENDING`` bytes per connection and dropped (counted) beyond that. A
ground station that goes away and comes back is served again without a restart: UDP out keeps
sending, UDP in learns the new address, TCP reconnects/accepts, serial reopens.

Each link yields ``(peer, bytes)`` chunks; the bridge keeps one MAVLink parser per peer
(a byte stream must not be interleaved with another's).
"""
from __future__ import annotations

import errno
import logging
import socket
import time
from dataclasses import dataclass
from typing import Iterable

log = logging.getLogger(__name__)

MAX_PENDING = 256 * 1024      # bytes queued per stream connection before dropping
READ_SIZE = 65536
DEFAULT_SERIAL_BAUD = 57600   # serial:DEVICE without :BAUD (SiK radios' and mavutil's default)


class EndpointError(ValueError):
    """An endpoint string that does not parse."""


@dataclass
class LinkStats:
    rx_bytes: int = 0
    tx_bytes: int = 0
    tx_dropped: int = 0       # writes dropped (buffer full, no route)
    errors: int = 0           # socket/serial errors survived
    reconnects: int = 0


def parse_endpoint(text: str) -> tuple[str, str, int]:
    """'udpout:127.0.0.1:14550' -> ('udpout', '127.0.0.1', 14550); serial: (kind, device, baud)."""
    kind, _, rest = text.partition(":")
    kind = kind.strip().lower()
    if kind == "serial":
        dev, baud = rest, DEFAULT_SERIAL_BAUD
        head, sep, tail = rest.rpartition(":")
        if sep and tail.isdigit():
            dev, baud = head, int(tail)
        if not dev:
            raise EndpointError(f"{text!r}: expected serial:DEVICE[:BAUD]")
        return kind, dev, baud
    if kind not in ("udpout", "udpin", "tcp", "tcpin"):
        raise EndpointError(f"{text!r}: expected udpout:, udpin:, tcp:, tcpin: or serial:")
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise EndpointError(f"{text!r}: expected {kind}:HOST:PORT")
    return kind, host, int(port)


class Link:
    """Base: a transport with zero or more peers."""

    def __init__(self, endpoint: str):
        self.endpoint = endpoint
        self.stats = LinkStats()

    def open(self) -> None: ...
    def close(self) -> None: ...

    def fds(self) -> list:
        """Objects with fileno() to wait on for reading."""
        return []

    def read(self, fd) -> list[tuple[str, bytes]]:
        """Read what is waiting on ``fd``: chunks per peer."""
        return []

    def write(self, data: bytes, peer: str | None = None) -> None:
        """Send to one peer, or to every peer when ``peer`` is None."""

    def peers(self) -> list[str]:
        return []

    def maintain(self, now: float) -> None:
        """Reconnect, flush, forget silent peers. Called every loop turn."""


# ----------------------------------------------------------------------------- UDP

class _UdpLink(Link):
    """What the UDP links share: one non-blocking datagram socket (``self.sock``)."""

    sock: socket.socket | None = None

    def close(self) -> None:
        if self.sock:
            self.sock.close()
            self.sock = None

    def fds(self) -> list:
        return [self.sock] if self.sock else []


class UdpOut(_UdpLink):
    """Send to a fixed address; read the replies on the same socket."""

    def __init__(self, endpoint: str, host: str, port: int):
        super().__init__(endpoint)
        self.addr = (host, port)
        self.peer = f"{host}:{port}"
        self.sock: socket.socket | None = None

    def open(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        if self.addr[0].endswith(".255"):
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
        # An ephemeral local port: the GCS learns it from our packets and answers there.
        self.sock.bind(("0.0.0.0", 0))

    def read(self, fd) -> list[tuple[str, bytes]]:
        out = []
        while True:
            try:
                data, _ = self.sock.recvfrom(READ_SIZE)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError as e:  # ICMP port unreachable and the like: the GCS is not there yet
                self.stats.errors += 1
                log.debug("%s: recv %s", self.endpoint, e)
                return out
            self.stats.rx_bytes += len(data)
            out.append((self.peer, data))

    def write(self, data: bytes, peer: str | None = None) -> None:
        if self.sock is None:
            return
        try:
            self.sock.sendto(data, self.addr)
            self.stats.tx_bytes += len(data)
        except (BlockingIOError, InterruptedError):
            self.stats.tx_dropped += 1
        except OSError as e:
            self.stats.tx_dropped += 1
            self.stats.errors += 1
            log.debug("%s: send %s", self.endpoint, e)

    def peers(self) -> list[str]:
        return [self.peer]


class UdpIn(_UdpLink):
    """Listen; serve every sender until it has been silent for ``peer_timeout_s``."""

    def __init__(self, endpoint: str, host: str, port: int, peer_timeout_s: float):
        super().__init__(endpoint)
        self.bind = (host, port)
        self.peer_timeout_s = peer_timeout_s
        self.sock: socket.socket | None = None
        self._peers: dict[str, tuple[tuple[str, int], float]] = {}  # peer -> (addr, last rx)

    def open(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.setblocking(False)
        self.sock.bind(self.bind)

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def read(self, fd) -> list[tuple[str, bytes]]:
        out, now = [], time.monotonic()
        while True:
            try:
                data, addr = self.sock.recvfrom(READ_SIZE)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError as e:
                self.stats.errors += 1
                log.debug("%s: recv %s", self.endpoint, e)
                return out
            peer = f"{addr[0]}:{addr[1]}"
            if peer not in self._peers:
                log.info("%s: new peer %s", self.endpoint, peer)
            self._peers[peer] = (addr, now)
            self.stats.rx_bytes += len(data)
            out.append((peer, data))

    def write(self, data: bytes, peer: str | None = None) -> None:
        if self.sock is None:
            return
        targets = [self._peers[peer][0]] if peer in self._peers else \
            ([] if peer is not None else [a for a, _ in self._peers.values()])
        for addr in targets:
            try:
                self.sock.sendto(data, addr)
                self.stats.tx_bytes += len(data)
            except OSError:
                self.stats.tx_dropped += 1

    def peers(self) -> list[str]:
        return list(self._peers)

    def maintain(self, now: float) -> None:
        for peer, (_, seen) in list(self._peers.items()):
            if now - seen > self.peer_timeout_s:
                log.info("%s: peer %s silent for %.1f s, no longer served", self.endpoint, peer, now - seen)
                del self._peers[peer]


# ----------------------------------------------------------------------------- TCP

class _Stream:
    """One connected stream socket with a bounded outgoing queue."""

    def __init__(self, sock: socket.socket, stats: LinkStats):
        self.sock = sock
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.pending = bytearray()
        self.stats = stats
        self.dead = False

    def send(self, data: bytes) -> None:
        if self.dead:
            return
        if len(self.pending) + len(data) > MAX_PENDING:
            self.stats.tx_dropped += 1
            return
        self.pending += data
        self.flush()

    def flush(self) -> None:
        while self.pending and not self.dead:
            try:
                n = self.sock.send(self.pending)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                self.stats.errors += 1
                log.info("stream send failed: %s", e)
                self.dead = True
                return
            self.stats.tx_bytes += n
            del self.pending[:n]

    def recv(self) -> bytes | None:
        """Bytes waiting, b'' when none, None when the peer closed."""
        try:
            data = self.sock.recv(READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as e:
            self.stats.errors += 1
            log.info("stream recv failed: %s", e)
            return None
        if not data:
            return None
        self.stats.rx_bytes += len(data)
        return data

    def close(self) -> None:
        self.dead = True
        try:
            self.sock.close()
        except OSError:
            pass


class TcpClient(Link):
    """Connect to a GCS that listens (MAVProxy --master=tcpin:..., QGC TCP link)."""

    def __init__(self, endpoint: str, host: str, port: int, retry_s: float = 1.0):
        super().__init__(endpoint)
        self.addr = (host, port)
        self.peer = f"{host}:{port}"
        self.retry_s = retry_s
        self.conn: _Stream | None = None
        self._connecting: socket.socket | None = None
        self._next_try = 0.0

    def open(self) -> None:
        self.maintain(time.monotonic())

    def close(self) -> None:
        if self.conn:
            self.conn.close()
        if self._connecting:
            self._connecting.close()
        self.conn = self._connecting = None

    def fds(self) -> list:
        return [self.conn.sock] if self.conn and not self.conn.dead else []

    def read(self, fd) -> list[tuple[str, bytes]]:
        data = self.conn.recv() if self.conn else None
        if data is None:
            self._drop("closed by peer")
            return []
        return [(self.peer, data)] if data else []

    def write(self, data: bytes, peer: str | None = None) -> None:
        if self.conn:
            self.conn.send(data)

    def peers(self) -> list[str]:
        return [self.peer] if self.conn else []

    def _drop(self, why: str) -> None:
        if self.conn:
            log.info("%s: disconnected (%s)", self.endpoint, why)
            self.conn.close()
            self.conn = None
            self._next_try = time.monotonic() + self.retry_s

    def maintain(self, now: float) -> None:
        if self.conn:
            if self.conn.dead:
                self._drop("send failed")
            else:
                self.conn.flush()
            return
        if self._connecting is not None:
            err = self._connecting.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if err == 0:
                try:
                    self._connecting.getpeername()
                except OSError:
                    if now < self._next_try:
                        return  # still connecting
                    err = errno.ETIMEDOUT
            if err == 0:
                self.conn = _Stream(self._connecting, self.stats)
                self._connecting = None
                self.stats.reconnects += 1
                log.info("%s: connected", self.endpoint)
                return
            self._connecting.close()
            self._connecting = None
            self._next_try = now + self.retry_s
            return
        if now < self._next_try:
            return
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        try:
            s.connect(self.addr)
        except (BlockingIOError, InterruptedError):
            pass
        except OSError as e:
            log.debug("%s: connect %s", self.endpoint, e)
            s.close()
            self._next_try = now + self.retry_s
            return
        self._connecting = s
        self._next_try = now + self.retry_s  # connect timeout


class TcpServer(Link):
    """Listen; serve every GCS that connects."""

    def __init__(self, endpoint: str, host: str, port: int):
        super().__init__(endpoint)
        self.bind = (host, port)
        self.sock: socket.socket | None = None
        self.clients: dict[str, _Stream] = {}

    def open(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.setblocking(False)
        self.sock.bind(self.bind)
        self.sock.listen(8)

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def close(self) -> None:
        for c in self.clients.values():
            c.close()
        self.clients.clear()
        if self.sock:
            self.sock.close()
            self.sock = None

    def fds(self) -> list:
        return ([self.sock] if self.sock else []) + [c.sock for c in self.clients.values() if not c.dead]

    def read(self, fd) -> list[tuple[str, bytes]]:
        if fd is self.sock:
            try:
                s, addr = self.sock.accept()
            except OSError:
                return []
            peer = f"{addr[0]}:{addr[1]}"
            self.clients[peer] = _Stream(s, self.stats)
            log.info("%s: client %s connected", self.endpoint, peer)
            return []
        for peer, c in list(self.clients.items()):
            if c.sock is fd:
                data = c.recv()
                if data is None:
                    log.info("%s: client %s disconnected", self.endpoint, peer)
                    c.close()
                    del self.clients[peer]
                    return []
                return [(peer, data)] if data else []
        return []

    def write(self, data: bytes, peer: str | None = None) -> None:
        for p, c in self.clients.items():
            if peer is None or p == peer:
                c.send(data)

    def peers(self) -> list[str]:
        return list(self.clients)

    def maintain(self, now: float) -> None:
        for peer, c in list(self.clients.items()):
            if c.dead:
                c.close()
                del self.clients[peer]
            else:
                c.flush()


# ----------------------------------------------------------------------------- serial

class Serial(Link):
    """A serial port (telemetry radio, USB); reopened when it comes back."""

    def __init__(self, endpoint: str, device: str, baud: int, retry_s: float = 1.0):
        super().__init__(endpoint)
        self.device, self.baud, self.retry_s = device, baud, retry_s
        self.port = None
        self._next_try = 0.0

    def open(self) -> None:
        self.maintain(time.monotonic())

    def close(self) -> None:
        if self.port is not None:
            try:
                self.port.close()
            except Exception:  # noqa: BLE001 - closing a vanished port
                pass
            self.port = None

    def fds(self) -> list:
        return [self.port] if self.port is not None else []

    def read(self, fd) -> list[tuple[str, bytes]]:
        import serial
        try:
            data = self.port.read(self.port.in_waiting or 1)
        except (serial.SerialException, OSError) as e:
            self._lost(e)
            return []
        if data:
            self.stats.rx_bytes += len(data)
            return [(self.device, data)]
        return []

    def write(self, data: bytes, peer: str | None = None) -> None:
        import serial
        if self.port is None:
            return
        try:
            n = self.port.write(data)
            self.stats.tx_bytes += n or 0
            if n is not None and n < len(data):
                self.stats.tx_dropped += 1
        except serial.SerialTimeoutException:
            self.stats.tx_dropped += 1
        except (serial.SerialException, OSError) as e:
            self._lost(e)

    def peers(self) -> list[str]:
        return [self.device] if self.port is not None else []

    def _lost(self, e: Exception) -> None:
        log.warning("%s: %s; reopening every %.1f s", self.endpoint, e, self.retry_s)
        self.stats.errors += 1
        self.close()
        self._next_try = time.monotonic() + self.retry_s

    def maintain(self, now: float) -> None:
        if self.port is not None or now < self._next_try:
            return
        import serial
        try:
            self.port = serial.Serial(self.device, self.baud, timeout=0, write_timeout=0)
            self.stats.reconnects += 1
            log.info("%s: open", self.endpoint)
        except (serial.SerialException, OSError) as e:
            log.debug("%s: open failed: %s", self.endpoint, e)
            self._next_try = now + self.retry_s


def make_link(endpoint: str, *, peer_timeout_s: float = 5.0, retry_s: float = 1.0) -> Link:
    kind, a, b = parse_endpoint(endpoint)
    if kind == "udpout":
        return UdpOut(endpoint, a, b)
    if kind == "udpin":
        return UdpIn(endpoint, a, b, peer_timeout_s)
    if kind == "tcp":
        return TcpClient(endpoint, a, b, retry_s)
    if kind == "tcpin":
        return TcpServer(endpoint, a, b)
    return Serial(endpoint, a, b, retry_s)


def make_links(endpoints: Iterable[str], **kw) -> list[Link]:
    return [make_link(e, **kw) for e in endpoints]
