"""docker/: no engine here, so validate what can be: the compose file and the Dockerfile."""
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

DOCKER = Path(__file__).resolve().parents[1] / "docker"


def _tool(name):
    path = shutil.which(name) or (str(Path(sys.executable).parent / name)
                                  if (Path(sys.executable).parent / name).exists() else None)
    if path is None:
        pytest.skip(f"{name} is not installed (.ci/run installs it)")
    return path


def test_compose_file_is_valid():
    r = subprocess.run([_tool("docker-compose"), "-f", str(DOCKER / "compose.yaml"), "config"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    cfg = yaml.safe_load(r.stdout)
    svc = cfg["services"]
    px4 = sorted(k for k in svc if k.startswith("px4-"))
    assert px4 == ["px4-0", "px4-1", "px4-2"] and "mosquitto" in svc and "bridge" in svc
    assert all(svc[k]["image"].startswith("px4io/px4-sitl") for k in px4)
    # instance i is -i i; the bridge listens on 14540 + i for each
    cmd = svc["bridge"]["command"]
    urls = [cmd[i + 1] for i, c in enumerate(cmd) if c == "--vehicle"]
    assert urls == [f"udpin://0.0.0.0:{14540 + i}" for i in range(3)]
    assert [svc[k]["command"] for k in px4] == [["-i", str(i)] for i in range(3)]
    homes = {(svc[k]["environment"]["PX4_HOME_LAT"], svc[k]["environment"]["PX4_HOME_LON"]) for k in px4}
    assert len(homes) == 3                      # distinct homes: the preflight separation check passes
    # the bridge's command is one the CLI takes, and fixes the SITL's risky defaults (else refused) itself
    from fleet_bridge.cli import parser
    args = parser().parse_args(cmd)
    assert args.func.__name__ == "cmd_fly" and args.set_params and not args.accept_risk and len(args.vehicle) == 3


def test_dockerfile_passes_hadolint():
    r = subprocess.run([_tool("hadolint"), str(DOCKER / "Dockerfile")], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_compose_mission_is_a_valid_mission():
    from mission.config import load_mission

    m = load_mission(path=DOCKER / "mission.toml")
    assert m.field.origin[2] == 300.0 and m.fleet.n == 3
