"""ArduCopter SITL with its built-in physics: N real ArduCopter instances on this machine (fleet_bridge.sitl).

A package is an ArduCopter SITL tree (``bin/arducopter`` and ``params/copter.parm``, the defaults ArduPilot's
own autotest flies its quad with) or a ``.tar.gz`` of one. Instance i has system id i+1 and sends MAVLink
to UDP 14540+i, the port PX4 SITL's offboard link uses, so ``fly --vehicle udpin://0.0.0.0:14540`` works
unchanged; its second MAVLink port sends to UDP 18570+i (PX4's GCS port number: a ground station or a
pilot listens there). ArduPilot's serial ports would otherwise listen on TCP on every address; its RC
input (UDP 5501+10i) still does, as ArduPilot's SITL always binds it.
"""
from __future__ import annotations

from pathlib import Path

from .px4_sitl import API_PORT, GCS_LISTEN
from .sitl import SitlError, SitlFleet


class ArduCopterFleet(SitlFleet):
    """N ArduCopter SITL instances; ``with ArduCopterFleet(package, homes, speedup=S) as fleet:``."""

    what = "ArduCopter SITL"
    missing = "no bin/arducopter with its params/copter.parm inside (an ArduCopter SITL build, or its .tar.gz)"

    def __init__(self, package: str | Path, homes: list[tuple[float, float, float]], workdir: str | Path | None = None,
                 speedup: float = 1.0, api_port: int = API_PORT, gcs_port: int = GCS_LISTEN):
        """``api_port``, ``gcs_port``: instance 0's (tests move them off PX4's)."""
        super().__init__(package, homes, workdir)
        if not 0.1 <= speedup <= 100:
            raise SitlError(f"--speedup {speedup:g}: allowed 0.1..100")
        self.speedup, self.api_port, self.gcs_port = speedup, api_port, gcs_port

    def find_tree(self, root: Path) -> Path | None:
        for cand in [root, *sorted(p.parent.parent for p in root.glob("*/bin/arducopter"))]:
            if (cand / "bin" / "arducopter").is_file() and (cand / "params" / "copter.parm").is_file():
                return cand
        return None

    def binary(self, tree: Path) -> Path:
        return tree / "bin" / "arducopter"

    def command(self, i: int, home: tuple[float, float, float], wd: Path) -> tuple[list[str], dict[str, str]]:
        assert self.tree is not None
        lat, lon, alt = home
        return [str(self.binary(self.tree)), "--model", "quad", "--home", f"{lat:.8f},{lon:.8f},{alt:.2f},0",
                "--defaults", str(self.tree / "params" / "copter.parm"), "-I", str(i), "--sysid", str(i + 1), "-w",
                "--speedup", f"{self.speedup:g}", "--serial0", f"udpclient:127.0.0.1:{self.api_port + i}",
                "--serial1", f"udpclient:127.0.0.1:{self.gcs_port + i}", "--serial2", "none"], {}
