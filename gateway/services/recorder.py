"""Recording to MCAP: every sample, state and health message, as Foxglove opens them.

`kambara record` (a surface or onboard client) and `kambara run --record DIR` (a
component of the onboard service) both use :class:`McapRecorder`:

* one MCAP channel per Zenoh key (the topic is the full key, e.g.
  ``kambara/kambara/sensors/motionpak``), message encoding ``json`` (the payload as it
  travelled; a packed one, the high-rate kinds', in its JSON form, the same values),
  schema encoding ``jsonschema`` with :func:`gateway.contract.schema.json_schema`
  of the kind named by the sample's Zenoh encoding. Foxglove plots the fields directly.
  Samples of an unknown encoding are kept too, on a schemaless channel.
* log time = arrival at the recorder, publish time = the sample's Zenoh (HLC) timestamp,
  both Unix nanoseconds. The sensor time stays in the payload (``t_s``).
* never blocks the data path: the Zenoh callback only appends to a bounded queue
  (``recorder.queue_max``; beyond it messages are dropped and counted); a writer
  thread does the encoding, compression and I/O.
* crash loss: every ``recorder.flush_s`` (<= 1 s) the chunk in progress is closed,
  written, flushed and fsynced, so a crash or power loss costs at most that much; a
  truncated file (no summary) is still readable sequentially by :func:`read_mcap`
  (and by ``mcap recover``).
* rotation: a new file past ``rotate_size_mb`` or ``rotate_s``; names
  ``<name>-<UTC start>-<NNN>.mcap``.
* a full disk: one event, "recording stopped: no space left on DEVICE" (logged, and a
  ServiceEvent the bridge sends as a STATUSTEXT); the file in progress keeps what was
  flushed (a file that got no message is removed); messages meanwhile are dropped and
  counted; once ``recorder.min_free_mb`` is free again it records on into a new file.
* health: a DriverHealth "recorder" at 1 Hz (received, written, dropped), also the
  supervisor's heartbeat of the component.

:func:`read_mcap` reads a file or a directory of rotated files back into decoded
messages (see there; ``kambara replay`` uses it for MCAP input).
"""
from __future__ import annotations

import errno
import json
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, NamedTuple

from gateway.contract import service_kinds  # noqa: F401  (registers the services' kinds)
from gateway.contract.config import finite_float
from gateway.contract.schema import KINDS, Message, SchemaError, json_schema, parse_schema_name

log = logging.getLogger(__name__)

_STOP = object()
def zenoh_time_ns(ts) -> int | None:
    """A sample's Zenoh (HLC) timestamp as Unix nanoseconds, None if it has none."""
    return None if ts is None else ts.get_time_as_ntp64().as_nanos()


@dataclass
class RecorderStats:
    received: int = 0
    written: int = 0
    dropped: int = 0            # queue full: the writer could not keep up
    files: int = 0
    bytes_closed: int = 0       # size of the files already rotated out
    errors: int = 0
    dropped_no_space: int = 0   # the disk was full: not written
    disk_full: int = 0          # times the disk filled up


class McapRecorder:
    """Queue + writer thread into rotating MCAP files in ``out_dir``."""

    def __init__(self, out_dir: str | Path, rc, *, name: str = "kambara", metadata: dict | None = None,
                 on_event=None):
        """``on_event(severity, text)``: what an operator should see (MAV_SEVERITY, <= 50 chars)."""
        from mcap.writer import CompressionType
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.rc = rc
        self.name = name
        self.metadata = {k: str(v) for k, v in (metadata or {}).items()}
        self.stats = RecorderStats()
        self.paths: list[Path] = []
        self._compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                             "none": CompressionType.NONE}[rc.compression]
        self._q: queue.Queue = queue.Queue(rc.queue_max)
        self._thread = threading.Thread(target=self._loop, name="mcap-writer", daemon=True)
        self._by_encoding = {k.encoding(): k for k in KINDS.values()}
        self._packed = {k.packed_encoding(): k for k in KINDS.values() if k.PACKED}
        self._writer = None
        self._file = None
        self._file_messages = 0
        self.no_space = ""          # the device, while the disk is full
        self._on_event = on_event or (lambda severity, text: None)

    # -- data path side (any thread, never blocks)
    def offer(self, key: str, encoding: str, payload: bytes, publish_time_ns: int | None = None) -> bool:
        self.stats.received += 1
        now = time.time_ns()
        try:
            self._q.put_nowait((key, encoding, payload, now, publish_time_ns or now))
            return True
        except queue.Full:
            self.stats.dropped += 1
            return False

    def zenoh_handler(self, sample) -> None:
        """A Zenoh subscriber callback."""
        self.offer(str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes(),
                   zenoh_time_ns(sample.timestamp))

    def start(self) -> "McapRecorder":
        self._thread.start()
        return self

    @property
    def queue_depth(self) -> int:
        """Messages received and not yet written (bounded by recorder.queue_max)."""
        return self._q.qsize()

    @property
    def alive(self) -> bool:
        """The writer thread is running (False after close() or a write failure)."""
        return self._thread.is_alive()

    def close(self, timeout_s: float = 1.0) -> None:
        """Write what is queued (within timeout_s), finish the file (summary, index)."""
        try:
            self._q.put(_STOP, timeout=timeout_s)
        except queue.Full:
            pass
        self._thread.join(timeout_s)

    # -- writer thread
    def _open(self) -> None:
        from mcap.writer import Writer
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        path = self.out_dir / f"{self.name}-{stamp}-{len(self.paths):03d}.mcap"
        self._file = open(path, "wb")
        self._writer = Writer(self._file, compression=self._compression,
                              chunk_size=1 << 20)  # and closed every flush_s anyway
        self._writer.start(profile="", library="kambara-gateway")
        if self.metadata:
            self._writer.add_metadata("kambara", self.metadata)
        self._channels: dict[tuple[str, str], int] = {}
        self._schemas: dict[str, int] = {}
        self._opened = time.monotonic()
        self._file_messages = 0
        self.paths.append(path)
        self.stats.files += 1
        log.info("recording to %s", path)

    def _finish(self) -> None:
        if self._writer is None:
            return
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self.stats.bytes_closed += self._file.tell()
            self._file.close()
            self._writer = self._file = None

    def _as_json(self, encoding: str, payload: bytes) -> tuple[str, bytes]:
        """A packed sample in its JSON form, what the file's JSON Schemas describe (the same
        values: the packed layout's float64 and the JSON text both keep every bit)."""
        kind = self._packed.get(encoding)
        if kind is None:
            return encoding, payload
        return kind.encoding(), kind.from_bytes(payload, encoding).to_bytes()

    def _channel(self, key: str, encoding: str) -> int:
        ch = self._channels.get((key, encoding))
        if ch is not None:
            return ch
        kind = self._by_encoding.get(encoding)
        schema_id = 0
        if kind is not None:
            schema_id = self._schemas.get(kind.schema_name(), 0)
            if not schema_id:
                schema_id = self._writer.register_schema(
                    name=kind.schema_name(), encoding="jsonschema",
                    data=json.dumps(json_schema(kind)).encode())
                self._schemas[kind.schema_name()] = schema_id
        msg_encoding = "json" if kind is not None or encoding.startswith(("application/json", "text/json")) \
            else encoding
        ch = self._writer.register_channel(topic=key, message_encoding=msg_encoding, schema_id=schema_id,
                                           metadata={"zenoh_encoding": encoding})
        self._channels[(key, encoding)] = ch
        return ch

    # -- a full disk
    def _disk_full(self, e: OSError) -> None:
        """Stop writing: keep what the file in progress has on disk (remove it if it holds
        no message), and say so once."""
        f, self._writer, self._file = self._file, None, None
        if f is not None:
            path = Path(f.name)
            try:
                f.close()
            except OSError:
                pass   # its buffer cannot be written either: what was flushed stays
            if self._file_messages == 0:
                try:
                    path.unlink()
                    self.paths.remove(path)
                except (OSError, ValueError):
                    pass
        self.stats.disk_full += 1
        device, mount = device_of(self.out_dir)
        self.no_space = f"{device} ({mount})"
        log.error("recording stopped: no space left on %s (%s); waiting for %.0f MB free", self.no_space,
                  os.strerror(e.errno), self.rc.min_free_mb)
        self._on_event(2, f"recording stopped: no space left on {device}")

    def _space_back(self) -> bool:
        try:
            st = os.statvfs(self.out_dir)
        except OSError:
            return False
        if st.f_bavail * st.f_frsize < self.rc.min_free_mb * 1e6:
            return False
        log.warning("recording resumed: %s has space again (%d messages not recorded meanwhile)",
                    self.no_space, self.stats.dropped_no_space)
        self._on_event(5, "recording resumed")
        self.no_space = ""
        return True

    def _loop(self) -> None:
        flush_every = self.rc.flush_s
        rotate_bytes = self.rc.rotate_size_mb * 1e6
        next_flush = time.monotonic() + flush_every
        dirty = False
        try:
            while True:
                try:
                    item = self._q.get(timeout=max(0.0, next_flush - time.monotonic()))
                except queue.Empty:
                    item = None
                if item is _STOP:
                    break
                if self.no_space:
                    if item is not None:
                        self.stats.dropped_no_space += 1
                    now = time.monotonic()
                    if now >= next_flush:
                        next_flush = now + max(flush_every, 1.0)
                        self._space_back()
                    continue
                try:
                    if item is not None:
                        if self._writer is None:
                            self._open()
                        key, encoding, payload, log_ns, pub_ns = item
                        try:
                            encoding, payload = self._as_json(encoding, payload)
                            self._writer.add_message(self._channel(key, encoding), log_time=log_ns,
                                                     data=payload, publish_time=pub_ns)
                            self.stats.written += 1
                            self._file_messages += 1
                            dirty = True
                        except OSError:
                            raise
                        except Exception as e:  # one bad message must not end the recording
                            self.stats.errors += 1
                            if self.stats.errors <= 10 or self.stats.errors % 1000 == 0:
                                log.warning("recorder: cannot write a message on %s: %s", key, e)
                    now = time.monotonic()
                    if now >= next_flush:
                        if dirty and self._writer is not None:
                            self._writer.flush()   # closes the chunk: readable after a crash
                            self._file.flush()
                            os.fsync(self._file.fileno())
                            dirty = False
                            if self._file.tell() >= rotate_bytes or now - self._opened >= self.rc.rotate_s:
                                self._finish()
                        next_flush = now + flush_every
                except OSError as e:
                    if e.errno not in (errno.ENOSPC, errno.EDQUOT):
                        raise
                    dirty = False
                    self._disk_full(e)
        except Exception as e:  # file system gone: counted, and `alive` says so
            self.stats.errors += 1
            log.error("recorder: the writer stopped: %r", e)
        finally:
            try:
                self._finish()
            except Exception as e:  # the same disk: at least the chunks already flushed remain
                self.stats.errors += 1
                log.error("recorder: cannot finish %s: %r", self.paths[-1] if self.paths else "-", e)


# ----------------------------------------------------------------------------- reading

class Recorded(NamedTuple):
    key: str                    # the full Zenoh key
    log_time_s: float           # arrival at the recorder (Unix s)
    publish_time_s: float       # the Zenoh timestamp (Unix s)
    msg: Message | None         # decoded; None for an unknown or undecodable payload
    data: bytes                 # the payload as recorded


def _mcap_files(path: str | Path) -> list[Path]:
    p = Path(path)
    if p.is_dir():
        files = sorted(p.glob("*.mcap"))
        if not files:
            raise FileNotFoundError(f"{p}: no .mcap files")
        return files
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such recording")
    return [p]


def read_mcap(path: str | Path, kinds: Iterable[type[Message]] | None = None) -> Iterator[Recorded]:
    """Messages of a recording (a file, or a directory of rotated files) in recorded order.

    Reads sequentially, so a file cut short by a crash yields everything up to its last
    complete chunk (a warning is logged). ``kinds``: only these message classes. A message of
    an older version of its kind comes in this version's fields and units when the kind keeps
    a converter (gateway/contract/schema.py ``OLDER``), else with ``msg`` None and a warning.
    """
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader
    by_name = {k.__name__: k for k in KINDS.values()}
    wanted = None if kinds is None else {k.__name__ for k in kinds}
    warned: set[str] = set()
    for f in _mcap_files(path):
        with open(f, "rb") as stream:
            reader = NonSeekingReader(stream)
            try:
                for schema, channel, message in reader.iter_messages(log_time_order=False):
                    name = schema.name if schema is not None else ""
                    kind_version = parse_schema_name(name)
                    kind = by_name.get(kind_version[0]) if kind_version else None
                    if wanted is not None and (kind is None or kind.__name__ not in wanted):
                        continue
                    msg = None
                    if kind is not None:
                        try:
                            msg = kind.from_recorded(message.data, kind_version[1])
                        except SchemaError as e:
                            if e.reason != "version" or name not in warned:
                                log.warning("%s: undecodable %s message: %s", f, name, e)
                            warned.add(name)
                    yield Recorded(channel.topic, message.log_time * 1e-9, message.publish_time * 1e-9,
                                   msg, message.data)
            except (McapError, EOFError, ValueError, OSError) as e:
                log.warning("%s ends early (%s): a crash or a file still being written", f, e)


def device_of(path: Path) -> tuple[str, str]:
    """(device, mount point) of a path, from /proc/self/mounts: what an operator looks for
    when it is full."""
    try:
        p = Path(path).resolve()
        dev = os.stat(p).st_dev
        while p.parent != p and os.stat(p.parent).st_dev == dev:
            p = p.parent
        with open("/proc/self/mounts") as f:
            for line in f:
                fields = line.split()
                if len(fields) > 1 and fields[1] == str(p):
                    return fields[0], str(p)
        return str(p), str(p)
    except OSError:
        return str(path), str(path)


# ----------------------------------------------------------------------------- runtime

def record(cfg, bus, stop: threading.Event, out_dir: str, key_expr: str | None = None,
           duration_s: float | None = None) -> RecorderStats:
    """Record ``<prefix>/<key_expr>`` from ``bus`` into ``out_dir`` until ``stop``."""
    from gateway.contract.schema import DriverHealth
    from gateway.contract.service_kinds import ServiceEvent

    def on_event(severity: int, text: str) -> None:
        try:
            bus.publish(ServiceEvent(t_s=time.time(), severity=severity, component="recorder",
                                     event="disk_full" if severity <= 3 else "resumed", text=text[:50]))
        except Exception as e:  # reporting must not stop the recording
            log.warning("recorder: event not published: %s", e)

    rec = McapRecorder(out_dir, cfg.recorder, name=cfg.vehicle.name, on_event=on_event,
                       metadata={"vehicle": cfg.vehicle.name, "config": cfg.source,
                                 "prefix": bus.prefix}).start()
    sub = bus.session.declare_subscriber(f"{bus.prefix}/{key_expr or cfg.recorder.key_expr}",
                                         rec.zenoh_handler)
    deadline = None if duration_s is None else time.monotonic() + duration_s
    last = next_health = 0.0
    try:
        while not stop.wait(0.2):
            if deadline is not None and time.monotonic() >= deadline:
                break
            if time.monotonic() >= next_health:
                next_health = time.monotonic() + 1.0
                st = rec.stats
                try:
                    bus.publish(DriverHealth(
                        t_s=time.time(), driver="recorder", connected=rec.alive and not rec.no_space,
                        frames_seen=st.received, published=st.written, gaps=0,
                        rejects={"queue_full": st.dropped, "no_space": st.dropped_no_space, "errors": st.errors},
                        last_error=f"no space left on {rec.no_space}" if rec.no_space else "",
                        extra={"files": st.files, "queue_depth": rec.queue_depth}), name="recorder")
                except Exception as e:
                    log.debug("recorder health not published: %s", e)
            if not rec.alive:
                # Return: `kambara record` exits 1 (stats.errors), the `run --record`
                # component is restarted by the supervisor into a new file.
                log.error("recorder: the writer thread stopped; recording ends")
                break
            if time.monotonic() - last >= 10.0:
                last = time.monotonic()
                log.debug("recorder: %s", rec.stats)
    finally:
        sub.undeclare()
        rec.close()
    if rec.stats.dropped:
        log.warning("recorder: %d messages dropped (queue full)", rec.stats.dropped)
    log.info("recorded %d messages in %d file(s) under %s", rec.stats.written, rec.stats.files, out_dir)
    return rec.stats


def run_component(cfg, bus, stop, out_dir: str) -> None:
    """The `run --record DIR` component (gateway/services/supervisor.py runs it in its own process)."""
    record(cfg, bus, stop, out_dir)


def add_arguments(p) -> None:
    p.add_argument("--config", help="configuration file (default: the nominal kambara)")
    p.add_argument("--out", default="recordings", metavar="DIR", help="directory for the .mcap files")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint (repeatable; default zenoh.connect, else service.sim_listen)")
    p.add_argument("--key", default=None, help="key expression under the prefix (default recorder.key_expr)")
    p.add_argument("--duration", type=finite_float, help="stop after S seconds")


def run(args) -> int:
    from gateway.services.surface import run_surface_client

    def body(cfg, bus, stop) -> int:
        stats = record(cfg, bus, stop, args.out, args.key, args.duration)
        return 0 if stats.errors == 0 else 1
    return run_surface_client(args, body)
