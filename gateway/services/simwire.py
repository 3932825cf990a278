"""A CAN 'wire' between processes on one machine, for `kambara run --sim`.

python-can's ``virtual`` interface only connects buses inside one process, but the
simulated ADC1 node and the CAN driver run in different processes (a crash or kill of
the driver must leave the simulated hardware running, as on the vehicle). This bus is
the wire between them: the channel is a directory, every bus instance binds one
``AF_UNIX`` datagram socket in it, and ``send`` delivers the frame to every other socket
there, like a broadcast bus. Nothing leaves the machine (no IP at all), no port is
taken, and a listener that is gone (killed driver) only means frames nobody receives,
which is what the real bus does while a driver restarts.

Receive timestamps are the kernel's (``SO_TIMESTAMP``) when available, like SocketCAN.
"""
from __future__ import annotations

import array
import errno
import itertools
import logging
import os
import select
import socket
import struct
import time
from pathlib import Path

import can

log = logging.getLogger(__name__)

_HEAD = struct.Struct("<IBB")  # arbitration id, flags, dlc; then the data bytes
_EXT, _RTR, _ERR, _FD = 1, 2, 4, 8
_PEERS_REFRESH_S = 0.2
_counter = itertools.count()
# Linux's SO_TIMESTAMP (= SCM_TIMESTAMP, a struct timeval); Python does not export it.
_SO_TIMESTAMP = getattr(socket, "SO_TIMESTAMP", 29 if os.uname().sysname == "Linux" else None)


def encode(msg: can.Message) -> bytes:
    flags = (_EXT if msg.is_extended_id else 0) | (_RTR if msg.is_remote_frame else 0) | \
        (_ERR if msg.is_error_frame else 0) | (_FD if msg.is_fd else 0)
    return _HEAD.pack(msg.arbitration_id, flags, msg.dlc) + bytes(msg.data)


def decode(raw: bytes, timestamp: float, channel: str) -> can.Message:
    arb, flags, dlc = _HEAD.unpack_from(raw)
    return can.Message(timestamp=timestamp, arbitration_id=arb, is_extended_id=bool(flags & _EXT),
                       is_remote_frame=bool(flags & _RTR), is_error_frame=bool(flags & _ERR),
                       is_fd=bool(flags & _FD), dlc=dlc, data=raw[_HEAD.size:], channel=channel,
                       is_rx=True)


class WireBus(can.BusABC):
    """python-can bus over AF_UNIX datagrams in the directory ``channel``."""

    def __init__(self, channel: str, receive_own_messages: bool = False, **kwargs):
        super().__init__(channel=channel, **kwargs)
        self.channel_info = f"sim wire {channel}"
        self._dir = Path(channel)
        self._dir.mkdir(parents=True, exist_ok=True)
        self._path = self._dir / f"{os.getpid()}-{next(_counter)}.sock"
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(str(self._path))
        self._sock.setblocking(False)
        try:
            self._sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMP, 1)
        except (OSError, TypeError):
            pass  # then time.time() at the read, a little later than the kernel's stamp
        self._peers: dict[str, socket.socket] = {}
        self._peers_t = 0.0
        self.send_timeout_s = 0.05
        self._stuck_until: dict[str, float] = {}
        self.sent = 0
        self.undelivered = 0      # frames a listener could not take (gone or full)
        self._open = True

    def fileno(self) -> int:
        return self._sock.fileno()

    def _refresh_peers(self) -> None:
        me = str(self._path)
        paths = {str(p) for p in self._dir.glob("*.sock") if str(p) != me}
        for gone in set(self._peers) - paths:
            self._peers.pop(gone).close()
        for path in paths - set(self._peers):
            out = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            try:
                out.connect(path)
            except OSError:        # a stale file of a killed listener
                out.close()
                _unlink(path)
                continue
            out.settimeout(self.send_timeout_s)
            self._peers[path] = out
        self._peers_t = time.monotonic()

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("bus is shut down")
        if time.monotonic() - self._peers_t > _PEERS_REFRESH_S:
            self._refresh_peers()
        raw = encode(msg)
        now = time.monotonic()
        for path, out in list(self._peers.items()):
            try:
                # Connected, so a full receive queue (net.unix.max_dgram_qlen, only 10 by
                # default) blocks this send until the listener reads, as a CAN controller's
                # FIFO would buffer; a listener stuck for send_timeout_s loses frames, and
                # for the next second it is not waited for (a stopped process must not
                # slow the wire for the others).
                if now < self._stuck_until.get(path, 0.0):
                    out.setblocking(False)
                    out.send(raw)
                    out.settimeout(self.send_timeout_s)
                else:
                    out.send(raw)
            except (socket.timeout, BlockingIOError):
                self.undelivered += 1
                out.settimeout(self.send_timeout_s)
                if now >= self._stuck_until.get(path, 0.0):
                    self._stuck_until[path] = now + 1.0
            except OSError:        # ECONNREFUSED: the listener was killed
                self.undelivered += 1
                self._peers.pop(path).close()
                _unlink(path)
        self.sent += 1

    def _recv_internal(self, timeout: float | None):
        if not self._open:
            raise can.CanOperationError("bus is shut down")
        try:
            ready, _, _ = select.select([self._sock], [], [], timeout)
        except (OSError, ValueError) as e:  # closed under us during shutdown
            raise can.CanOperationError(str(e)) from None
        if not ready:
            return None, False
        try:
            raw, anc, _, _ = self._sock.recvmsg(80, socket.CMSG_SPACE(16))
        except BlockingIOError:
            return None, False
        t = time.time()
        for level, kind, data in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMP and len(data) >= 16:
                sec, usec = array.array("q", data[:16])
                t = sec + usec * 1e-6
        if len(raw) < _HEAD.size:
            return None, False
        return decode(raw, t, str(self._dir)), False

    def shutdown(self) -> None:
        if not self._open:
            return
        self._open = False
        super().shutdown()
        self._sock.close()
        for out in self._peers.values():
            out.close()
        self._peers.clear()
        _unlink(self._path)


def _unlink(path) -> None:
    try:
        os.unlink(path)
    except OSError as e:
        if e.errno != errno.ENOENT:
            raise
