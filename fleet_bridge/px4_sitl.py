"""PX4 SITL with its built-in SIH physics: N real PX4 instances on this machine (fleet_bridge.sitl).

A package is a PX4 SITL tree (``bin/px4`` and its ROMFS ``etc/``), or a ``.tar.gz`` of one. Instance i has
system id i+1 and talks MAVLink like any PX4 SITL: the offboard/API link sends to UDP 14540+i and listens on
14580+i, the GCS link listens on 18570+i. PX4's own shutdown command stops it first.
"""
from __future__ import annotations

import subprocess
from pathlib import Path

from .sitl import SitlFleet

API_PORT, API_LISTEN, GCS_LISTEN = 14540, 14580, 18570
MODEL = "sihsim_quadx"


def api_url(i: int) -> str:
    """The MAVSDK/pymavlink URL of instance i's offboard link (what `fly --vehicle` takes)."""
    return f"udpin://0.0.0.0:{API_PORT + i}"


class Px4Fleet(SitlFleet):
    """N PX4 SIH instances; ``with Px4Fleet(package, homes) as fleet:`` runs them, leaving keeps nothing."""

    what = "PX4 SITL"
    log_name = "px4.log"
    missing = "no bin/px4 with its etc/ inside (a PX4 SITL build folder, e.g. build/px4_sitl_default, or its .tar.gz)"

    def find_tree(self, root: Path) -> Path | None:
        """The folder holding bin/px4 and etc/ at or below root (a tarball may wrap it in a folder)."""
        for cand in [root, *sorted(p.parent.parent for p in root.glob("*/bin/px4")),
                     *sorted(p.parent.parent for p in root.glob("*/*/bin/px4"))]:
            if (cand / "bin" / "px4").is_file() and (cand / "etc").is_dir():
                return cand
        return None

    def binary(self, tree: Path) -> Path:
        return tree / "bin" / "px4"

    def ports(self, i: int) -> list[int]:
        return [API_LISTEN + i, GCS_LISTEN + i]

    def command(self, i: int, home: tuple[float, float, float], wd: Path) -> tuple[list[str], dict[str, str]]:
        assert self.tree is not None
        lat, lon, alt = home
        env = {"HEADLESS": "1", "PX4_SIM_MODEL": MODEL, "PX4_SIMULATOR": "sihsim",
               "PX4_HOME_LAT": f"{lat:.8f}", "PX4_HOME_LON": f"{lon:.8f}", "PX4_HOME_ALT": f"{alt:.2f}"}
        return [str(self.binary(self.tree)), "-d", "-i", str(i), "-w", str(wd), str(self.tree / "etc")], env

    def shutdown(self, i: int, grace: float) -> None:
        assert self.tree is not None
        try:
            subprocess.run([str(self.tree / "bin" / "px4-shutdown"), "--instance", str(i)], timeout=grace,
                           capture_output=True, check=False, cwd=self.workdir / f"instance_{i}")
        except (OSError, subprocess.TimeoutExpired):
            pass
