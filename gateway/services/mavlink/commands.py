"""The request side of MAVLink: parameters, commands, streams, missions, time sync, FTP.

Every COMMAND_LONG / COMMAND_INT addressed to the vehicle (target system ours or 0, component
ours or 0) gets one COMMAND_ACK:

- MAV_CMD_REQUEST_MESSAGE (and the older REQUEST_AUTOPILOT_CAPABILITIES, GET_HOME_POSITION):
  ACCEPTED then the message; TEMPORARILY_REJECTED when there is nothing honest to send yet
  (no state); UNSUPPORTED for a message the bridge never produces.
- MAV_CMD_SET_MESSAGE_INTERVAL: ACCEPTED / UNSUPPORTED (a message it cannot produce) /
  DENIED (a malformed interval). MAV_CMD_GET_MESSAGE_INTERVAL: MESSAGE_INTERVAL + ACCEPTED.
- anything else: UNSUPPORTED (the gateway observes the vehicle; it cannot arm it, change its
  mode or move it).
A state-changing command refused by the security gate is answered DENIED. A DENIED command, an
UNSUPPORTED action and a refused PARAM_SET are also explained to the requester in a STATUSTEXT
(what was refused and why), which MAVProxy and QGC show; the probing requests a GCS sends at
connect (REQUEST_*, GET_*) are answered by their ACK alone.

Missions (MISSION_INT claimed): the gateway holds none. MISSION_REQUEST_LIST -> MISSION_COUNT 0 with the mission
type echoed; an upload of n > 0 items -> MISSION_ACK UNSUPPORTED; clearing -> ACCEPTED.

MAVLink FTP: there is no file system. Claiming ArduPilot makes QGroundControl ask for
@PARAM/param.pck first; every open/list is answered NAK FileNotFound at once (QGC then falls
back to PARAM_REQUEST_LIST immediately), session operations NAK InvalidSession, writes NAK
FileProtected, ResetSessions ACK.
"""
from __future__ import annotations

import hashlib
import logging
import math
import struct
import time
from collections import Counter
from importlib import metadata
from typing import Callable

from pymavlink import mavftp_op as ftp
from pymavlink.mavftp import FtpError

from gateway.contract.config import Config

from . import mavlink as mav
from .params import Params
from .signing import Security
from .telemetry import SPECS, Scheduler, Telemetry

log = logging.getLogger(__name__)

Send = Callable[[object], None]
Notify = Callable[[int, str, Send], None]   # (severity, text, reply): a STATUSTEXT to the requester

GATE_TEXT = {"not_gcs": "sysid {sysid} not in gcs_system_ids", "unsigned": "unsigned (signing is on)",
             "bad_signature": "bad signature"}


def _notify_directly(severity: int, text: str, reply: Send) -> None:
    reply(mav.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0))


def gate_text(why: str, msg) -> str:
    """A gate refusal as a pilot reads it."""
    return GATE_TEXT.get(why, why).format(sysid=msg.get_header().srcSystem)


def command_name(cmd: int) -> str:
    entry = mav.enums["MAV_CMD"].get(cmd)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else f"command {cmd}"


def explains_unsupported(cmd: int) -> bool:
    """An action a pilot asked for (arm, mode, move, reboot), not a ground station probing
    what the vehicle offers (REQUEST_*, GET_*: QGC sends dozens at connect)."""
    name = command_name(cmd)
    return not name.startswith(("REQUEST_", "GET_", "SET_MESSAGE_INTERVAL", "command "))

# Capabilities the bridge really has (AUTOPILOT_VERSION): MAVLink 2 (with signing), COMMAND_INT,
# ArduPilot's C-cast parameter encoding, and the MISSION_INT protocol (MAVSDK refuses to download
# missions, fences or rally points without it; every list is empty). No FTP, no offboard control.
CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT)

# flight_sw_version: the ArduSub release whose ground-station behaviour the bridge follows.
# QGroundControl picks its pages by it (below 3.5 a Flight Modes page and no Frame page); the
# gateway's own version goes in middleware_sw_version.
ARDUSUB_VERSION = (4, 1, 0)

READ_ONLY_COMMANDS = {mav.MAV_CMD_REQUEST_MESSAGE, mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                      mav.MAV_CMD_GET_HOME_POSITION, mav.MAV_CMD_GET_MESSAGE_INTERVAL}

FTP_NAK = {  # request opcode -> error: nothing exists, nothing may be written, no sessions
    ftp.OP_ListDirectory: FtpError.FileNotFound, ftp.OP_OpenFileRO: FtpError.FileNotFound,
    ftp.OP_RemoveFile: FtpError.FileNotFound, ftp.OP_RemoveDirectory: FtpError.FileNotFound,
    ftp.OP_TruncateFile: FtpError.FileNotFound, ftp.OP_Rename: FtpError.FileNotFound,
    ftp.OP_CalcFileCRC32: FtpError.FileNotFound,
    ftp.OP_CreateFile: FtpError.FileProtected, ftp.OP_CreateDirectory: FtpError.FileProtected,
    ftp.OP_OpenFileWO: FtpError.FileProtected, ftp.OP_WriteFile: FtpError.InvalidSession,
    ftp.OP_ReadFile: FtpError.InvalidSession, ftp.OP_BurstReadFile: FtpError.InvalidSession,
    ftp.OP_TerminateSession: FtpError.InvalidSession,
}


def _params(msg) -> list[float]:
    """param1..7 of a COMMAND_LONG, or of a COMMAND_INT (x, y, z as params 5..7)."""
    if msg.get_type() == "COMMAND_INT":
        return [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
    return [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]


def pack_version(major: int, minor: int, patch: int, vtype: int) -> int:
    return (major << 24) | (minor << 16) | (patch << 8) | vtype


def gateway_version() -> int:
    """AUTOPILOT_VERSION.middleware_sw_version: the installed gateway package's version."""
    try:
        text = metadata.version("kambara-gateway")
    except metadata.PackageNotFoundError:
        text = "0.0.0"
    nums = [int(p) for p in text.split(".")[:3] if p.isdigit()] + [0, 0, 0]
    vtype = mav.FIRMWARE_VERSION_TYPE_DEV if nums[0] == 0 else mav.FIRMWARE_VERSION_TYPE_OFFICIAL
    return pack_version(nums[0], nums[1], nums[2], vtype)


def firmware_version() -> int:
    """AUTOPILOT_VERSION.flight_sw_version: ARDUSUB_VERSION, type DEV (it is no ArduSub release;
    QGC compares only OFFICIAL versions with ArduSub's latest stable and warns when older)."""
    return pack_version(*ARDUSUB_VERSION, mav.FIRMWARE_VERSION_TYPE_DEV)


class Protocol:
    def __init__(self, cfg: Config, telemetry: Telemetry, scheduler: Scheduler, params: Params,
                 security: Security, broadcast: Send, notify: Notify | None = None):
        self.cfg = cfg
        self.notify = notify or _notify_directly
        self.tel = telemetry
        self.sched = scheduler
        self.params = params
        self.sec = security
        self.broadcast = broadcast
        self.counts: Counter[str] = Counter()
        self.sysid = cfg.mavlink.system_id
        self.compid = cfg.mavlink.component_id
        self._handlers = {
            "PARAM_REQUEST_LIST": self._param_request_list,
            "PARAM_REQUEST_READ": self._param_request_read,
            "PARAM_SET": self._param_set,
            "COMMAND_LONG": self._command,
            "COMMAND_INT": self._command,
            "REQUEST_DATA_STREAM": self._request_data_stream,
            "MISSION_REQUEST_LIST": self._mission_request_list,
            "MISSION_COUNT": self._mission_count,
            "MISSION_CLEAR_ALL": self._mission_clear_all,
            "MISSION_REQUEST": self._mission_request,
            "MISSION_REQUEST_INT": self._mission_request,
            "TIMESYNC": self._timesync,
            "FILE_TRANSFER_PROTOCOL": self._ftp,
            "AUTOPILOT_VERSION_REQUEST": self._autopilot_version_request,
            "SETUP_SIGNING": self._setup_signing,
            "SET_MODE": self._set_mode,
        }

    # ------------------------------------------------------------------ dispatch

    def handle(self, msg, reply: Send, source: str) -> None:
        fn = self._handlers.get(msg.get_type())
        if fn is not None:
            self.counts[msg.get_type()] += 1
            fn(msg, reply, source)

    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, self.compid)

    # ------------------------------------------------------------------ parameters

    def _param_request_list(self, msg, reply: Send, source: str) -> None:
        if self._for_us(msg):
            for i in range(self.params.count):
                reply(self.params.param_value(i))

    def _param_request_read(self, msg, reply: Send, source: str) -> None:
        if not self._for_us(msg):
            return
        idx = self.params.lookup(msg.param_id, msg.param_index)
        if idx is not None:
            reply(self.params.param_value(idx))

    def _param_set(self, msg, reply: Send, source: str) -> None:
        if not self._for_us(msg):
            return
        why = self.sec.refusal(msg)
        idx, refused = self.params.set(msg.param_id, float(msg.param_value), msg.param_type,
                                       source=source, authorized=why)
        if refused:
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else str(msg.param_id)
            reason = gate_text(why, msg) if why else ("unknown parameter" if idx is None else refused)
            self.notify(mav.MAV_SEVERITY_WARNING, f"{name}: {reason}", reply)
        if idx is None:
            return
        if refused:
            reply(self.params.param_value(idx))       # the current value: nothing changed
        else:
            self.broadcast(self.params.param_value(idx))  # every GCS learns the new value

    # ------------------------------------------------------------------ commands

    def _ack(self, reply: Send, msg, command: int, result: int) -> None:
        hdr = msg.get_header()
        reply(mav.MAVLink_command_ack_message(command, result, 0, 0, hdr.srcSystem, hdr.srcComponent))

    def _command(self, msg, reply: Send, source: str) -> None:
        if not self._for_us(msg):
            return
        cmd = msg.command
        why = "" if cmd in READ_ONLY_COMMANDS else self.sec.refusal(msg)
        if why:
            self._ack(reply, msg, cmd, mav.MAV_RESULT_DENIED)
            self.notify(mav.MAV_SEVERITY_WARNING, f"{command_name(cmd)} denied: {gate_text(why, msg)}", reply)
            return
        try:
            self._dispatch_command(msg, reply, cmd, _params(msg))
        except Exception:
            self._ack(reply, msg, cmd, mav.MAV_RESULT_FAILED)  # still one ACK per command
            raise

    def _dispatch_command(self, msg, reply: Send, cmd: int, p: list[float]) -> None:
        now = time.monotonic()
        if cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            self._request_message(msg, reply, int(p[0]) if math.isfinite(p[0]) else -1,
                                  broadcast=p[6] == 2, now=now)
        elif cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._request_message(msg, reply, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION, now=now)
        elif cmd == mav.MAV_CMD_GET_HOME_POSITION:
            self._request_message(msg, reply, mav.MAVLINK_MSG_ID_HOME_POSITION, now=now)
        elif cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._ack(reply, msg, cmd, self._set_interval(p[0], p[1]))
        elif cmd == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
            mid = int(p[0]) if math.isfinite(p[0]) else -1
            iv = self.sched.interval_s(mid) if mid in SPECS else 0
            us = 0 if mid not in SPECS else (-1 if iv is None else int(round(iv * 1e6)))
            self._ack(reply, msg, cmd, mav.MAV_RESULT_ACCEPTED)
            reply(mav.MAVLink_message_interval_message(max(0, mid), us))
        else:
            self.counts["unsupported_command"] += 1
            self._ack(reply, msg, cmd, mav.MAV_RESULT_UNSUPPORTED)
            if explains_unsupported(cmd):
                self.notify(mav.MAV_SEVERITY_NOTICE, f"{command_name(cmd)} unsupported: no control", reply)

    def _request_message(self, msg, reply: Send, msgid: int, *, broadcast: bool = False, now: float) -> None:
        if msgid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            out = self.autopilot_version()
        elif msgid in SPECS:
            out = self.tel.build(msgid, now)
        else:
            self._ack(reply, msg, msg.command, mav.MAV_RESULT_UNSUPPORTED)
            return
        if out is None:
            self._ack(reply, msg, msg.command, mav.MAV_RESULT_TEMPORARILY_REJECTED)
            return
        self._ack(reply, msg, msg.command, mav.MAV_RESULT_ACCEPTED)
        (self.broadcast if broadcast else reply)(out)

    def _set_interval(self, p1: float, p2: float) -> int:
        if not (math.isfinite(p1) and math.isfinite(p2)) or (p2 < 0 and p2 != -1):
            return mav.MAV_RESULT_DENIED
        return mav.MAV_RESULT_ACCEPTED if self.sched.set_interval(int(p1), p2) else mav.MAV_RESULT_UNSUPPORTED

    def autopilot_version(self):
        version = firmware_version()
        uid = int.from_bytes(hashlib.sha256(
            f"kambara/{self.cfg.vehicle.name}/{self.sysid}".encode()).digest()[:8], "little")
        return mav.MAVLink_autopilot_version_message(
            CAPABILITIES, version, gateway_version(), 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid, [0] * 18)

    def _autopilot_version_request(self, msg, reply: Send, source: str) -> None:
        if self._for_us(msg):
            reply(self.autopilot_version())

    # ------------------------------------------------------------------ streams

    def _request_data_stream(self, msg, reply: Send, source: str) -> None:
        if not self._for_us(msg) or self.sec.refusal(msg):
            return
        hz = float(msg.req_message_rate) if msg.start_stop else 0.0
        self.sched.set_group_rate(msg.req_stream_id, hz)
        log.info("stream %d -> %.1f Hz (REQUEST_DATA_STREAM from %s)", msg.req_stream_id, hz, source)

    # ------------------------------------------------------------------ missions

    def _mission_ack(self, reply: Send, msg, result: int) -> None:
        hdr = msg.get_header()
        reply(mav.MAVLink_mission_ack_message(hdr.srcSystem, hdr.srcComponent, result,
                                              getattr(msg, "mission_type", 0)))

    def _mission_request_list(self, msg, reply: Send, source: str) -> None:
        if self._for_us(msg):
            hdr = msg.get_header()
            reply(mav.MAVLink_mission_count_message(hdr.srcSystem, hdr.srcComponent, 0, msg.mission_type))

    def _mission_count(self, msg, reply: Send, source: str) -> None:
        if not self._for_us(msg):
            return
        if self.sec.refusal(msg):
            self._mission_ack(reply, msg, mav.MAV_MISSION_DENIED)
        else:
            self._mission_ack(reply, msg, mav.MAV_MISSION_ACCEPTED if msg.count == 0 else mav.MAV_MISSION_UNSUPPORTED)

    def _mission_clear_all(self, msg, reply: Send, source: str) -> None:
        if self._for_us(msg):
            ok = not self.sec.refusal(msg)
            self._mission_ack(reply, msg, mav.MAV_MISSION_ACCEPTED if ok else mav.MAV_MISSION_DENIED)

    def _mission_request(self, msg, reply: Send, source: str) -> None:
        if self._for_us(msg):
            self._mission_ack(reply, msg, mav.MAV_MISSION_INVALID_SEQUENCE)

    # ------------------------------------------------------------------ misc

    def _timesync(self, msg, reply: Send, source: str) -> None:
        if msg.tc1 == 0:  # a request (tc1 != 0 would be an answer to a request of ours)
            reply(mav.MAVLink_timesync_message(time.monotonic_ns(), msg.ts1))

    def _ftp(self, msg, reply: Send, source: str) -> None:
        if not self._for_us(msg) or msg.target_network != 0:
            return
        payload = bytes(msg.payload)
        seq, session, opcode, _size, _req, _burst, _pad, _offset = struct.unpack_from("<HBBBBBBI", payload)
        self.counts[f"ftp_op_{opcode}"] += 1
        if opcode == ftp.OP_ResetSessions:
            op = ftp.FTP_OP((seq + 1) & 0xFFFF, session, ftp.OP_Ack, 0, opcode, 0, 0, None)
        else:
            err = FTP_NAK.get(opcode, FtpError.UnknownCommand)
            op = ftp.FTP_OP((seq + 1) & 0xFFFF, session, ftp.OP_Nack, 1, opcode, 0, 0, bytearray([int(err)]))
        body = op.pack()
        body += bytes(251 - len(body))
        hdr = msg.get_header()
        reply(mav.MAVLink_file_transfer_protocol_message(0, hdr.srcSystem, hdr.srcComponent, list(body)))

    def _setup_signing(self, msg, reply: Send, source: str) -> None:
        if self._for_us(msg):
            self.sec.refused["setup_signing"] += 1
            log.warning("SETUP_SIGNING from %s refused: the key comes from mavlink.signing_key_file", source)

    def _set_mode(self, msg, reply: Send, source: str) -> None:
        if msg.target_system == self.sysid:
            self.counts["set_mode_refused"] += 1
            log.info("SET_MODE %d/%d from %s ignored: the gateway does not control the vehicle",
                     msg.base_mode, msg.custom_mode, source)
