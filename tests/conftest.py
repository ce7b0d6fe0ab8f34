import importlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mission.config import load_mission

DATA = Path(__file__).resolve().parent / "data"      # test inputs shipped with the repository (README there)
os.environ.setdefault("MPLBACKEND", "Agg")

# The tests that run one at a time on one xdist worker: those that bind PX4 SITL's fixed ports (14540+i, its
# GCS 14550) or fly a real SITL, and the real-time emulated flights too short of slack to fly beside them (at a
# 2.5-3x speed factor PX4's 1 s offboard-loss window is 0.33-0.4 s of wall time, and with three PX4 SITL
# instances on the other core a bridge fell that far behind: the 20-vehicle demo, 2026-12-23, and the MQTT
# demo, 2026-12-24, each lost its whole fleet to Return once)
SITL_WORKER = pytest.mark.xdist_group("px4-ports")


def small_mission(**over) -> "Mission":  # noqa: F821
    """A 20 m x 20 m field with the ifac2022 gains: fast enough for many runs."""
    base = {"name": "small", "field": {"x": [0.0, 20.0], "y": [0.0, 20.0]},
            "fleet": {"start": [[2.0, 2.0], [5.0, 2.0]]}, "run": {"duration": 10.0}}
    from mission.config import merge
    return load_mission(preset="ifac2022", overrides=merge(base, over))


def pytest_configure(config):
    """xdist's controller, before it starts its workers: numba compiles the kernels into its cache once, and the
    workers (and the vehicles' processes they start) load them, where in a fresh clone each would compile
    them at the same time (15 s of CPU each). A flight's imports hold every kernel compiled at import."""
    if not hasattr(config, "workerinput") and config.getoption("numprocesses", None):
        importlib.import_module("fleet_bridge.flight")


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


_HANDED_OUT: set[int] = set()


def free_udp_base(n: int) -> int:
    """A base port with n consecutive free UDP ports on localhost. Each xdist worker draws from its own slice
    of 20000-32000 (below the ephemeral range), and never the same port twice: a port found free is bound
    by a process that starts seconds later, and a fresh-clone CI lost one to another worker's draw meanwhile."""
    import random
    import socket

    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    worker = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0")[2:] or 0)
    span = 12000 // max(workers, 1)
    lo = 20000 + worker * span
    for _ in range(200):
        base = random.randint(lo, lo + span - n)
        ports = set(range(base, base + n))
        if ports & _HANDED_OUT:
            continue
        socks = []
        try:
            for p in ports:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("0.0.0.0", p))
                socks.append(s)
            _HANDED_OUT.update(ports)
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free UDP ports")


def emulate(base: int, vehicles: int, *extra: str, home: tuple[float, ...] | None = None,
            spacing: float | None = None, speed_factor: float | None = None) -> subprocess.Popen:
    """`fleet-bridge emulate --vehicles N` in a process of its own (as users run it), once it has said where its
    vehicles are (its first four lines): ``home``, ``spacing`` and ``speed_factor`` as its options, ``extra``
    any others."""
    args = ["--vehicles", str(vehicles), "--base-port", str(base), "--listen-base", "0"]
    if home is not None:
        lat, lon, alt = home
        args += ["--home", f"{lat},{lon},{alt}"]
    if spacing is not None:
        args += ["--spacing", str(spacing)]
    if speed_factor is not None:
        args += ["--speed-factor", str(speed_factor)]
    emu = subprocess.Popen([sys.executable, "-m", "fleet_bridge.cli", "emulate", *args, *extra],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    assert emu.stdout is not None
    for _ in range(4):
        emu.stdout.readline()
    return emu
