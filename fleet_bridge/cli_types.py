"""The command line's argument types (and the one formatter they share): each number, pair or spec checked
where it is read, so a bad value is one line and exit 2, never a traceback."""
from __future__ import annotations

import argparse
import math

from mission.errors import InputError


def positive_arg(text: str) -> float:
    v = float(text)
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"{text}: must be > 0")
    return v


def _whole(text: str, least: int) -> int:
    """A whole number at least ``least``."""
    try:
        v: int | None = int(text)
    except ValueError:
        v = None
    if v is None or v < least:
        raise argparse.ArgumentTypeError(f"{text}: a whole number {'> 0' if least == 1 else f'>= {least}'}")
    return v


def positive_int(text: str) -> int:
    return _whole(text, 1)


def seed_arg(text: str) -> int:
    """A random draw's seed: numpy's generators take whole numbers >= 0 only."""
    return _whole(text, 0)


def positive_or_zero_arg(text: str) -> float:
    v = float(text)
    if not math.isfinite(v) or v < 0:
        raise argparse.ArgumentTypeError(f"{text}: a length in metres, >= 0")
    return v


def pair_arg(text: str, form: str) -> tuple[float, float]:
    """Two numbers "A,B" (``form`` names them for the error)."""
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text}: give {form}") from None
    return a, b


def size_arg(text: str) -> tuple[float, float]:
    """W,H in metres, both finite and > 0 (an empty field has nothing to draw)."""
    w, h = pair_arg(text, "W,H in metres")
    if not (math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0):
        raise argparse.ArgumentTypeError(f"{text}: W and H must be finite and > 0 m")
    return w, h


def finite_arg(text: str) -> float:
    v = float(text)
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text}: must be a finite number")
    return v


def latlon_arg(text: str) -> tuple[float, float]:
    lat, lon = pair_arg(text, "LAT,LON in degrees")
    if not (abs(lat) <= 90 and abs(lon) <= 180):
        raise argparse.ArgumentTypeError(f"{text}: latitude within +-90 and longitude within +-180 degrees")
    return lat, lon


def fault_spec_arg(item: str, attr: str, n: int) -> tuple[int, float, float | None]:
    """``I:T`` of --silent-at and its kin: a vehicle that exists and a finite time >= 0; --silent-at also takes
    ``I:T:S``, silent for S seconds only (a link that fades out and comes back)."""
    flag = "--" + attr.replace("_", "-")
    parts = item.split(":")
    try:
        if len(parts) not in ((2, 3) if attr == "silent_at" else (2,)):
            raise ValueError
        k, when = int(parts[0]), float(parts[1])
        span = float(parts[2]) if len(parts) == 3 else None
    except ValueError:
        raise InputError(f"{flag} {item}: give VEHICLE:TIME, e.g. 2:30"
                         + (" (or VEHICLE:TIME:SECONDS, e.g. 2:30:3)" if attr == "silent_at" else "")) from None
    if not 1 <= k <= n:
        raise InputError(f"{flag} {item}: vehicle {k} does not exist (vehicles 1..{n})")
    if not (math.isfinite(when) and when >= 0):
        raise InputError(f"{flag} {item}: the time must be a finite number of seconds >= 0")
    if span is not None and not (math.isfinite(span) and span > 0):
        raise InputError(f"{flag} {item}: the silence must last a finite number of seconds > 0")
    return k, when, span


def home_arg(spec: str) -> tuple[float, float, float]:
    try:
        lat, lon, alt = (float(v) for v in spec.split(","))
    except ValueError:
        raise InputError(f"--home {spec!r}: expected LAT,LON,ALT") from None
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise InputError(f"--home {spec!r}: latitude in [-90, 90], longitude in [-180, 180]")
    if not math.isfinite(alt):
        raise InputError(f"--home {spec!r}: the altitude must be a finite number of metres")
    return lat, lon, alt


def metres_text(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f} m"
