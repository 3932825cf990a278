"""MAVLink 2 message signing and who may change what.

Signing is on when ``mavlink.signing_key_file`` names a key file: 32 raw bytes, or 64 hex
characters on one line (for a MAVProxy passphrase P the key is sha256(P):
``python -c "import hashlib; print(hashlib.sha256(b'P').hexdigest())" > key``). While it is on,
every message the bridge sends is signed, and an incoming message that would change anything
(PARAM_SET, state-changing commands, stream-rate requests, mission writes) must carry a valid
signature (pymavlink checks the SHA-256 signature and the replay time stamp); unsigned and
wrongly signed ones are refused and counted (``unsigned``, ``bad_signature``). Read-only traffic
(heartbeats, parameter reads, REQUEST_MESSAGE) is answered either way.

Independently of signing, only the system ids in ``mavlink.gcs_system_ids`` may change anything
(``not_gcs``). A SETUP_SIGNING from a GCS is refused: the key comes only from the file.
"""
from __future__ import annotations

import hashlib
import logging
import os
import stat
import time
from collections import Counter
from pathlib import Path

from gateway.contract.config import ConfigError, Mavlink

from . import mavlink as mav

log = logging.getLogger(__name__)

LINK_ID = 0   # the bridge's signing link id (one signing stream for all its endpoints)
SIGNING_EPOCH_S = 1420070400   # MAVLink signing time stamps: 10 us units since 2015-01-01 UTC


class Parser(mav.MAVLink):
    """pymavlink's parser, checking a signature's hash before its time stamp.

    pymavlink records a stream's time stamp before it compares the hash, so one forged packet
    with a time stamp far ahead would make the real GCS's packets look like replays. Checking
    the hash first leaves only genuinely signed packets able to move the replay window."""

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
        digest = hashlib.sha256(self.signing.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if digest != bytes(msgbuf[-6:]):
            return False
        return super().check_signature(msgbuf, srcSystem, srcComponent)


def load_key(path: str | Path) -> bytes:
    p = Path(os.path.expanduser(str(path)))
    try:
        data = p.read_bytes()
    except OSError as e:
        raise ConfigError(f"mavlink.signing_key_file = {str(path)!r}: {e.strerror}") from None
    text = data.strip()
    if len(text) == 64:
        try:
            key = bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            key = b""
        if len(key) == 32:
            _warn_if_readable(p)
            return key
    if len(data) == 32:
        _warn_if_readable(p)
        return data
    raise ConfigError(f"mavlink.signing_key_file = {str(path)!r}: expected 32 bytes or 64 hex characters")


def _warn_if_readable(p: Path) -> None:
    mode = p.stat().st_mode
    if mode & (stat.S_IRGRP | stat.S_IROTH):
        log.warning("signing key %s is readable by other users (chmod 600 it)", p)


class Security:
    """Signing set-up for the encoder and parsers, and the gate for state-changing messages."""

    def __init__(self, m: Mavlink):
        self.key = load_key(m.signing_key_file) if m.signing_key_file else None
        bad = [s for s in m.gcs_system_ids if not 1 <= s <= 255]
        if bad:
            raise ConfigError(f"mavlink.gcs_system_ids = {list(m.gcs_system_ids)}: ids are 1..255")
        self.gcs_ids = frozenset(m.gcs_system_ids)
        self.refused: Counter[str] = Counter()
        # One replay window for every peer of every link: a signed packet captured on one
        # link and replayed from another address is still a replay.
        self.rx_signing = mav.MAVLinkSigning()
        if self.key is not None:
            self.rx_signing.secret_key = self.key
            self.rx_signing.allow_unsigned_callback = lambda _mav, _msgid: True

    def parser(self):
        """A parser for one peer's byte stream (robust: bad bytes become BAD_DATA, no raise)."""
        p = Parser(None, srcSystem=0, srcComponent=0)
        p.robust_parsing = True
        if self.key is not None:
            p.signing = self.rx_signing
        return p

    @property
    def signing(self) -> bool:
        return self.key is not None

    def setup_encoder(self, encoder) -> None:
        if self.key is not None:
            encoder.signing.secret_key = self.key
            encoder.signing.link_id = LINK_ID
            encoder.signing.sign_outgoing = True
            # Start from the clock (as mavutil does) so a GCS that remembers our last stream
            # time stamp does not take the new packets for replays.
            encoder.signing.timestamp = int((time.time() - SIGNING_EPOCH_S) * 1e5)

    def refusal(self, msg) -> str:
        """Why a state-changing message must be refused ('' when it may act)."""
        hdr = msg.get_header()
        if self.key is not None and not getattr(msg, "_signed", False):
            why = "bad_signature" if hdr.incompat_flags & mav.MAVLINK_IFLAG_SIGNED else "unsigned"
        elif hdr.srcSystem not in self.gcs_ids:
            why = "not_gcs"
        else:
            return ""
        self.refused[why] += 1
        n = sum(self.refused.values())
        if n <= 20 or n % 100 == 0:
            log.warning("refused %s from %d/%d: %s [%d refused]", msg.get_type(), hdr.srcSystem,
                        hdr.srcComponent, why, n)
        return why
