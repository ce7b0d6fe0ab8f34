"""PX4 SITL with its built-in SIH physics: N real PX4 instances on this machine, started and stopped cleanly.

A package is a PX4 SITL tree (``bin/px4`` and its ROMFS ``etc/``), or a
``.tar.gz`` of one (unpacked into the run's own folder). Instance i runs in
its own working directory (its parameters, logs and dataman live there), has
system id i+1 and talks MAVLink like any PX4 SITL: the offboard/API link
sends to UDP 14540+i and listens on 14580+i, the GCS link listens on 18570+i.
Every instance runs in its own process group, so stopping leaves nothing
behind: PX4's shutdown command first, then SIGTERM, then SIGKILL.
"""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import tarfile
import tempfile
import time
from pathlib import Path

from mission.errors import FleetBridgeError

API_PORT, API_LISTEN, GCS_LISTEN = 14540, 14580, 18570
MODEL = "sihsim_quadx"


class Px4Error(FleetBridgeError):
    """A PX4 SITL package or instance that cannot be used; the message says what is missing."""


def api_url(i: int) -> str:
    """The MAVSDK/pymavlink URL of instance i's offboard link (what `fly --vehicle` takes)."""
    return f"udpin://0.0.0.0:{API_PORT + i}"


def find_tree(root: Path) -> Path | None:
    """The folder holding bin/px4 and etc/ at or below root (a tarball may wrap it in a folder)."""
    for cand in [root, *sorted(p.parent.parent for p in root.glob("*/bin/px4")),
                 *sorted(p.parent.parent for p in root.glob("*/*/bin/px4"))]:
        if (cand / "bin" / "px4").is_file() and (cand / "etc").is_dir():
            return cand
    return None


def unpack(archive: Path, into: Path) -> Path:
    """Unpack a package archive (regular files, folders and links inside it only) and find its tree."""
    try:
        with tarfile.open(archive) as tf:
            tf.extractall(into, filter="data")
    except (tarfile.TarError, OSError) as e:
        raise Px4Error(f"{archive}: not a readable PX4 SITL archive: {e}") from None
    tree = find_tree(into)
    if tree is None:
        raise Px4Error(f"{archive}: no bin/px4 with its etc/ inside")
    return tree


def check_binary(px4: Path) -> None:
    """Refuse early, with the reason, a binary this machine cannot run (permissions, loader, glibc)."""
    if not os.access(px4, os.X_OK):
        raise Px4Error(f"{px4}: not executable (chmod +x it, or unpack the package again)")
    try:
        res = subprocess.run([str(px4), "-h"], capture_output=True, text=True, timeout=10, check=False)
    except OSError as e:
        raise Px4Error(f"{px4}: cannot be run here: {e} (a PX4 SITL build for Linux x86-64 needs glibc >= 2.34 "
                       "and libstdc++)") from None
    except subprocess.TimeoutExpired:
        return
    err = (res.stderr or "") + (res.stdout or "")
    if "GLIBC" in err or "error while loading shared libraries" in err:
        line = next(ln for ln in err.splitlines() if "GLIBC" in ln or "shared libraries" in ln)
        raise Px4Error(f"{px4}: this machine's C library is too old or incomplete: {line.strip()}")


def ports_taken(i: int) -> list[int]:
    """The UDP ports instance i binds that something else holds already."""
    taken = []
    for port in (API_LISTEN + i, GCS_LISTEN + i):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            taken.append(port)
        finally:
            s.close()
    return taken


class Px4Fleet:
    """N PX4 SIH instances; ``with Px4Fleet(package, homes) as fleet:`` runs them, leaving keeps nothing."""

    def __init__(self, package: str | Path, homes: list[tuple[float, float, float]], workdir: str | Path | None = None,
                 params: dict[str, float] | None = None):
        self.package = Path(package)
        if not self.package.exists():
            raise Px4Error(f"--package {package}: not found")
        if not homes:
            raise Px4Error("no vehicles to start")
        self.homes = homes
        self._own_dir = workdir is None
        self.workdir = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="fleet-bridge-px4-"))
        self.params = params or {}
        self.procs: list[subprocess.Popen] = []
        self.tree: Path | None = None

    @property
    def n(self) -> int:
        return len(self.homes)

    def _tree(self) -> Path:
        if self.package.is_dir():
            tree = find_tree(self.package)
            if tree is None:
                raise Px4Error(f"--package {self.package}: no bin/px4 with its etc/ (a PX4 SITL build folder, "
                               "e.g. build/px4_sitl_default, or its .tar.gz)")
            return tree
        return unpack(self.package, self.workdir / "package")

    def start(self) -> Px4Fleet:
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.tree = self._tree()
        px4 = self.tree / "bin" / "px4"
        check_binary(px4)
        for i in range(self.n):
            taken = ports_taken(i)
            if taken:
                raise Px4Error(f"instance {i}: UDP port(s) {', '.join(map(str, taken))} already in use "
                               "(another PX4 SITL or emulator running?)")
        try:
            for i, (lat, lon, alt) in enumerate(self.homes):
                wd = self.workdir / f"instance_{i}"
                wd.mkdir(exist_ok=True)
                env = {**os.environ, "HEADLESS": "1", "PX4_SIM_MODEL": MODEL, "PX4_SIMULATOR": "sihsim",
                       "PX4_HOME_LAT": f"{lat:.8f}", "PX4_HOME_LON": f"{lon:.8f}", "PX4_HOME_ALT": f"{alt:.2f}"}
                log = open(wd / "px4.log", "wb")
                self.procs.append(subprocess.Popen(
                    [str(px4), "-d", "-i", str(i), "-w", str(wd), str(self.tree / "etc")], env=env, cwd=wd,
                    stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
                log.close()
        except BaseException:
            self.stop()
            raise
        return self

    def dead(self) -> list[int]:
        """Instances whose process has ended."""
        return [i for i, p in enumerate(self.procs) if p.poll() is not None]

    def log(self, i: int) -> str:
        path = self.workdir / f"instance_{i}" / "px4.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def stop(self, grace: float = 5.0) -> None:
        """PX4's own shutdown for every instance, then the process group; nothing is left running."""
        assert self.tree is not None or not self.procs
        for i, p in enumerate(self.procs):
            if p.poll() is None and self.tree is not None:
                try:
                    subprocess.run([str(self.tree / "bin" / "px4-shutdown"), "--instance", str(i)], timeout=grace,
                                   capture_output=True, check=False, cwd=self.workdir / f"instance_{i}")
                except (OSError, subprocess.TimeoutExpired):
                    pass
        end = time.monotonic() + grace
        for p in self.procs:
            while p.poll() is None and time.monotonic() < end:
                time.sleep(0.05)
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for p in self.procs:
                if p.poll() is None:
                    try:
                        os.killpg(p.pid, sig)
                    except ProcessLookupError:
                        pass
            for p in self.procs:
                try:
                    p.wait(timeout=grace)
                except subprocess.TimeoutExpired:
                    pass
        for p in self.procs:       # PX4's worker threads or a stray child of the group
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        self.procs = []
        if self._own_dir:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> Px4Fleet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
