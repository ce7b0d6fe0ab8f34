import os
from pathlib import Path

import numpy as np
import pytest

from mission.config import load_mission

DATA = Path(__file__).resolve().parent / "data"      # test inputs shipped with the repository (README there)
os.environ.setdefault("MPLBACKEND", "Agg")


def small_mission(**over) -> "Mission":  # noqa: F821
    """A 20 m x 20 m field with the ifac2022 gains: fast enough for many runs."""
    base = {"name": "small", "field": {"x": [0.0, 20.0], "y": [0.0, 20.0]},
            "fleet": {"start": [[2.0, 2.0], [5.0, 2.0]]}, "run": {"duration": 10.0}}
    from mission.config import merge
    return load_mission(preset="ifac2022", overrides=merge(base, over))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def free_udp_base(n: int) -> int:
    """A base port with n consecutive free UDP ports on localhost."""
    import random
    import socket

    for _ in range(200):
        base = random.randint(20000, 32000 - n)        # below the ephemeral range
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind(("0.0.0.0", base + i))
                socks.append(s)
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free UDP ports")
