"""N software-in-the-loop autopilots on this machine, started and stopped cleanly: what PX4 SITL and ArduCopter
SITL share. A package is a build tree or a ``.tar.gz`` of one (unpacked into the run's own folder); instance
i runs in its own working directory and its own process group, so stopping leaves nothing behind: the
autopilot's own shutdown first (where it has one), then SIGTERM, then SIGKILL."""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import tarfile
import tempfile
import time
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Self

from mission.errors import FleetBridgeError


class SitlError(FleetBridgeError):
    """A SITL package or instance that cannot be used; the message says what is missing."""


def unpack(archive: Path, into: Path, what: str) -> None:
    """Unpack a package archive: regular files, folders and links inside it only."""
    try:
        with tarfile.open(archive) as tf:
            tf.extractall(into, filter="data")
    except (tarfile.TarError, OSError) as e:
        raise SitlError(f"{archive}: not a readable {what} archive: {e}") from None


def check_binary(binary: Path, args: list[str]) -> None:
    """Refuse early, with the reason, a binary this machine cannot run (permissions, loader, glibc)."""
    if not os.access(binary, os.X_OK):
        raise SitlError(f"{binary}: not executable (chmod +x it, or unpack the package again)")
    try:
        res = subprocess.run([str(binary), *args], capture_output=True, text=True, timeout=10, check=False)
    except OSError as e:
        raise SitlError(f"{binary}: cannot be run here: {e} (a SITL build for Linux x86-64 needs glibc >= 2.34 "
                        "and libstdc++)") from None
    except subprocess.TimeoutExpired:
        return
    err = (res.stderr or "") + (res.stdout or "")
    if "GLIBC" in err or "error while loading shared libraries" in err:
        line = next(ln for ln in err.splitlines() if "GLIBC" in ln or "shared libraries" in ln)
        raise SitlError(f"{binary}: this machine's C library is too old or incomplete: {line.strip()}")


def udp_ports_taken(ports: list[int]) -> list[int]:
    """Those of ``ports`` that something on this machine holds already."""
    taken = []
    for port in ports:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("0.0.0.0", port))
        except OSError:
            taken.append(port)
        finally:
            s.close()
    return taken


class SitlFleet(ABC):
    """N instances of one autopilot; ``with Fleet(package, homes) as fleet:`` runs them, leaving keeps nothing.
    A subclass says where the binary is in a tree and how instance i is started."""

    what = "SITL"          # the package's name in messages
    log_name = "sitl.log"
    missing = "no autopilot binary inside"     # what a package without one is told

    def __init__(self, package: str | Path, homes: list[tuple[float, float, float]], workdir: str | Path | None = None):
        self.package = Path(package)
        if not self.package.exists():
            raise SitlError(f"--package {package}: not found")
        if not homes:
            raise SitlError("no vehicles to start")
        self.homes = homes
        self._own_dir = workdir is None
        self.workdir = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="fleet-bridge-sitl-"))
        self.procs: list[subprocess.Popen] = []
        self.tree: Path | None = None

    @property
    def n(self) -> int:
        return len(self.homes)

    # -- what differs per autopilot ------------------------------------------------------------------------
    @abstractmethod
    def find_tree(self, root: Path) -> Path | None:
        """The build tree at or below ``root``, if there is one."""

    @abstractmethod
    def binary(self, tree: Path) -> Path:
        """The autopilot's executable in ``tree``."""

    def ports(self, i: int) -> list[int]:
        """The UDP ports instance i binds."""
        return []

    @abstractmethod
    def command(self, i: int, home: tuple[float, float, float], wd: Path) -> tuple[list[str], dict[str, str]]:
        """argv and environment of instance i."""

    def shutdown(self, i: int, grace: float) -> None:
        """The autopilot's own shutdown of instance i, if it has one (default: none, signals only)."""
        return None

    # -- shared ----------------------------------------------------------------------------------------------
    def _tree(self) -> Path:
        if self.package.is_dir():
            tree = self.find_tree(self.package)
            if tree is None:
                raise SitlError(f"--package {self.package}: {self.missing}")
            return tree
        unpack(self.package, self.workdir / "package", self.what)
        tree = self.find_tree(self.workdir / "package")
        if tree is None:
            raise SitlError(f"{self.package}: {self.missing}")
        return tree

    def start(self) -> Self:
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.tree = self._tree()
        check_binary(self.binary(self.tree), ["-h"])
        for i in range(self.n):
            taken = udp_ports_taken(self.ports(i))
            if taken:
                raise SitlError(f"instance {i}: UDP port(s) {', '.join(map(str, taken))} already in use "
                                "(another SITL or emulator running?)")
        try:
            for i, home in enumerate(self.homes):
                wd = self.workdir / f"instance_{i}"
                wd.mkdir(exist_ok=True)
                argv, env = self.command(i, home, wd)
                log = open(wd / self.log_name, "wb")
                self.procs.append(subprocess.Popen(argv, env={**os.environ, **env}, cwd=wd, stdin=subprocess.DEVNULL,
                                                   stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
                log.close()
        except BaseException:
            self.stop()
            raise
        return self

    def dead(self) -> list[int]:
        """Instances whose process has ended."""
        return [i for i, p in enumerate(self.procs) if p.poll() is not None]

    def log(self, i: int) -> str:
        path = self.workdir / f"instance_{i}" / self.log_name
        return path.read_text(errors="replace") if path.exists() else ""

    def stop(self, grace: float = 5.0) -> None:
        """The autopilot's own shutdown for every instance, then the process group; nothing is left running."""
        for i, p in enumerate(self.procs):
            if p.poll() is None and self.tree is not None:
                self.shutdown(i, grace)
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
        for p in self.procs:       # worker threads or a stray child of the group
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        self.procs = []
        if self._own_dir:
            shutil.rmtree(self.workdir, ignore_errors=True)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
