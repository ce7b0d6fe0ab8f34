"""MAVLink 2 message signing on a pymavlink codec: the key from a file, every message out signed, only
correctly signed messages in.

The key file holds 64 hex digits (the 32-byte secret) or a passphrase, whose SHA-256 is the secret, as
MAVProxy's `signing setup PASSPHRASE` derives it, so the same file serves both. The secret is read from the
file only: never from the command line or the environment, never written into a run directory.
"""
from __future__ import annotations

import hashlib
import logging
import stat
import time
from pathlib import Path
from typing import Any

from mission.errors import InputError

log = logging.getLogger(__name__)

EPOCH_2015 = 1420070400      # s: MAVLink signing timestamps count 10 us units from 2015-01-01 UTC


def read_key(path: str | Path) -> bytes:
    """The 32-byte secret in a key file (64 hex digits, or a passphrase); warns when others can read it."""
    p = Path(path)
    try:
        text = p.read_text().strip()
        mode = p.stat().st_mode
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"--signing-key-file {path}: cannot read it: {e}") from None
    if not text:
        raise InputError(f"--signing-key-file {path}: empty; give 64 hex digits or a passphrase")
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("warning: %s can be read by other users (chmod 600 it)", path)
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass
    return hashlib.sha256(text.encode()).digest()


def timestamp_now() -> int:
    return int((time.time() - EPOCH_2015) * 1e5)


def secure(mav: Any, key: bytes, link_id: int = 0) -> None:
    """Sign everything ``mav`` packs, and make it refuse (as BAD_DATA) anything unsigned or signed otherwise."""
    s = mav.signing
    s.secret_key = key
    s.sign_outgoing = True
    s.link_id = link_id
    s.timestamp = timestamp_now()
    s.allow_unsigned_callback = None


def refused(m: Any) -> bool:
    """A parsed message that is the codec's refusal of a signature (none, wrong, or replayed)."""
    return m.get_type() == "BAD_DATA" and "signature" in str(getattr(m, "reason", ""))
