"""px4-sitl's and ardupilot-sitl's checks of a package, without the autopilot itself: what a user with a wrong
package is told."""
import socket

import pytest

from fleet_bridge.ardupilot_sitl import ArduCopterFleet
from fleet_bridge.px4_sitl import Px4Fleet
from fleet_bridge.sitl import SitlError

from .conftest import SITL_WORKER

pytestmark = SITL_WORKER

HOME = [(47.0, 8.0, 400.0)]


def test_unusable_packages_are_refused_clearly(tmp_path):
    with pytest.raises(SitlError, match="not found"):
        Px4Fleet(tmp_path / "missing.tar.gz", HOME)
    (tmp_path / "junk.tar.gz").write_bytes(b"not an archive")
    with pytest.raises(SitlError, match="not a readable PX4 SITL archive"):
        Px4Fleet(tmp_path / "junk.tar.gz", HOME, tmp_path / "w").start()
    tree = tmp_path / "tree"
    (tree / "bin").mkdir(parents=True)
    (tree / "etc").mkdir()
    (tree / "bin" / "px4").write_text("#!/bin/sh\n")
    with pytest.raises(SitlError, match="not executable"):
        Px4Fleet(tree, HOME, tmp_path / "w2").start()


def test_ports_taken_are_named(tmp_path):
    tree = tmp_path / "tree"
    (tree / "bin").mkdir(parents=True)
    (tree / "etc").mkdir()
    (tree / "bin" / "px4").write_text("#!/bin/sh\nexit 0\n")
    (tree / "bin" / "px4").chmod(0o755)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("0.0.0.0", 14580))
    except OSError:
        pytest.skip("UDP 14580 is in use on this machine already")
    try:
        with pytest.raises(SitlError, match="14580 already in use"):
            Px4Fleet(tree, HOME, tmp_path / "w").start()
    finally:
        s.close()


def test_unusable_ardupilot_packages_are_refused_clearly(tmp_path):
    tree = tmp_path / "tree"
    (tree / "bin").mkdir(parents=True)
    (tree / "params").mkdir()
    (tree / "params" / "copter.parm").write_text("")
    (tree / "bin" / "arducopter").write_text("#!/bin/sh\n")
    with pytest.raises(SitlError, match="not executable"):
        ArduCopterFleet(tree, HOME, tmp_path / "w").start()
    (tmp_path / "empty").mkdir()
    with pytest.raises(SitlError, match="no bin/arducopter"):
        ArduCopterFleet(tmp_path / "empty", HOME, tmp_path / "w2").start()
    with pytest.raises(SitlError, match="--speedup 0: allowed"):
        ArduCopterFleet(tree, HOME, tmp_path / "w3", speedup=0)
