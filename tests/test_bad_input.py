"""Bad input gets exit 2 and one clear line naming the key or flag: never a traceback, a hang or a wrong rc 0."""
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ORTHO = Path(__file__).parent / "data" / "multispectral_rows_615.tif"

BOMB = "\n".join(["a: &a [x, x, x, x, x, x, x, x, x]"] +
                 [f"{c}: &{c} [{', '.join(['*' + p] * 9)}]" for p, c in zip("abcdef", "bcdefg")]) + "\n"

IMAGES_CSV = ("vehicle,index,t,lat,lon,alt,x,y,z,yaw_deg,pitch_deg,roll_deg,file\n"
              "1,1,0.0,44.59,7.49,10.0,5.0,5.0,10.0,0.0,-90.0,0.0,../../x.jpg\n")
# (name, files to write, argv after `fleet-bridge`, text the error line must hold)
CASES = [
    ("gamma nan", {"m.toml": 'preset = "ifac2022"\n[controller]\ngamma = nan\n'},
     ["simulate", "--mission", "m.toml", "--duration", "1"], "controller.gamma"),
    ("u_max inf", {"m.toml": 'preset = "ifac2022"\n[fleet]\nu_max = inf\n'},
     ["simulate", "--mission", "m.toml", "--duration", "1"], "fleet.u_max = inf: Input should be a finite number"),
    ("duration inf", {"m.toml": 'preset = "ifac2022"\n[run]\nduration = inf\n'},
     ["simulate", "--mission", "m.toml"], "run.duration = inf"),
    ("origin nan", {"m.toml": 'preset = "ifac2022"\n[field]\norigin = [nan, 7.49, 0.0]\n'},
     ["simulate", "--mission", "m.toml", "--duration", "1"], "field.origin.0 = nan"),
    ("duration flag nan", {}, ["simulate", "--duration", "nan"], "run.duration = nan"),
    ("priority not a raster", {"p.tif": "not a raster\n"},
     ["simulate", "--priority", "p.tif", "--duration", "1"], "p.tif: not a readable GeoTIFF"),
    ("YAML alias bomb", {"m.yaml": BOMB}, ["simulate", "--mission", "m.yaml", "--duration", "1"],
     "aliases (*name) are not allowed"),
    ("mission file too large", {"m.toml": "# " + "x" * (1 << 20) + "\n"}, ["simulate", "--mission", "m.toml"],
     "a mission file is at most"),
    ("mission name with a wildcard", {"m.toml": 'preset = "ifac2022"\nname = "a+b"\n[mqtt]\nbroker = "127.0.0.1:1"\n'},
     ["simulate", "--mission", "m.toml", "--duration", "1", "--broker", "127.0.0.1:1"], "mission name 'a+b'"),
    ("silent-at a vehicle that does not exist", {}, ["emulate", "--vehicles", "2", "--silent-at", "5:10"],
     "--silent-at 5:10: vehicle 5 does not exist"),
    ("silent-at garbage", {}, ["emulate", "--vehicles", "2", "--silent-at", "two"], "give VEHICLE:TIME"),
    ("speed factor nan", {}, ["emulate", "--vehicles", "1", "--speed-factor", "nan"], "--speed-factor nan"),
    ("ports past 65535", {}, ["emulate", "--base-port", "65534"], "need UDP ports 65534..65536, within 1..65535"),
    ("demo's ports past 65535", {}, ["demo", "--base-port", "70000", "--out", "d"], "--base-port 70000: 3 vehicles"),
    ("listen ports below 1", {}, ["emulate", "--listen-base", "-3"], "--listen-base -3: 3 vehicles need"),
    ("home spacing nan", {}, ["emulate", "--spacing", "nan"], "--spacing: nan: must be a finite number"),
    ("home altitude nan", {}, ["emulate", "--home", "44.59,7.49,nan"], "the altitude must be a finite number"),
    ("SITL home altitude inf", {}, ["ardupilot-sitl", "--package", "p", "--home", "1,2,inf"], "'1,2,inf'"),
    ("broker down", {}, ["watch", "--broker", "127.0.0.1:1", "--seconds", "2"], "cannot reach the broker"),
    ("password file missing", {}, ["watch", "--broker", "127.0.0.1:1", "--mqtt-password-file", "nope.txt"],
     "--mqtt-password-file nope.txt"),
    ("web address", {}, ["demo", "--web", "localhost"], "--web localhost: give HOST:PORT"),
    ("web token too short", {"tok": "short\n"}, ["demo", "--web", "127.0.0.1:0", "--web-token-file", "tok"],
     "at least 16 characters"),
    ("replay max speed", {}, ["replay", "x.tlog", "--max-speed", "0", "--out", "r"], "--max-speed"),
    ("priority-map radius", {}, ["priority-map", "o.tif", "--opening-m", "-1", "--out", "p.tif"], "--opening-m"),
    ("coverage-quality on nothing", {}, ["coverage-quality", "missing_run"], "missing_run"),
    ("train-segmenter on no threads", {}, ["train-segmenter", "o.tif", "--threads", "0", "--out", "m.onnx"],
     "--threads: 0: a whole number > 0"),
    ("train-segmenter for no steps", {}, ["train-segmenter", "o.tif", "--steps", "0", "--out", "m.onnx"],
     "--steps: 0: a whole number > 0"),
    ("train-segmenter on tiles the U-Net cannot halve", {}, ["train-segmenter", str(ORTHO), "--tile", "6", "--out",
                                                              "m.onnx"], "--tile 6: a multiple of 4 px"),
    ("synth-orchard of no size", {}, ["synth-orchard", "--size", "0,0", "--out", "o.tif"], "--size: 0,0: W and H"),
    ("synth-orchard size garbage", {}, ["synth-orchard", "--size", "big", "--out", "o.tif"], "give W,H"),
    ("synth-orchard pixel nan", {}, ["synth-orchard", "--pixel", "nan", "--out", "o.tif"], "--pixel: nan"),
    ("synth-orchard negative seed", {}, ["synth-orchard", "--seed", "-1", "--out", "o.tif"], "--seed: -1: a whole"),
    ("synth-orchard origin off the earth", {}, ["synth-orchard", "--origin", "95,7", "--out", "o.tif"],
     "latitude within"),
    ("render on nothing", {}, ["render", "missing_run"], "missing_run"),
    ("render of no width", {}, ["render", "r", "--width", "0"], "--width: 0: a whole number > 0"),
    ("render a file name that climbs out", {"mission.toml": 'preset = "ifac2022"\n', "images.csv": IMAGES_CSV},
     ["render", "."], "file names must be unique plain names"),
    ("render without a camera", {"mission.toml": "[fleet]\nstart = [[5.0, 0.5]]\n", "images.csv": IMAGES_CSV},
     ["render", "."], "the mission has no [camera]"),
    ("reconstruct with guessed poses", {}, ["reconstruct", "r", "--out", "o", "--poses", "guessed"], "--poses"),
    ("reconstruct radius", {}, ["reconstruct", "r", "--out", "o", "--radius", "-1"], "--radius: -1"),
    ("reconstruct before render", {"mission.toml": 'preset = "ifac2022"\n', "images.csv": IMAGES_CSV.replace(
        "../../x.jpg", "a.jpg")}, ["reconstruct", ".", "--out", "o"], "run fleet-bridge render first"),
    ("a plan that is no plan", {"m.toml": 'preset = "ifac2022"\n', "p.json": "[]"},
     ["fly", "m.toml", "--plan", "p.json", "--vehicle", "udpin://127.0.0.1:9", "--out", "f"],
     "--plan p.json: not a plan file"),
]


def _prepared(tmp_path, files: dict[str, str], argv: list[str]) -> list[str]:
    """A case's input files written; its command line with a run directory where it simulates."""
    for fname, text in files.items():
        (tmp_path / fname).write_text(text)
    return [*argv, "--out", "run", "--quiet"] if argv[0] == "simulate" and "--out" not in argv else argv


@pytest.mark.parametrize("name, files, argv, says", CASES, ids=[c[0] for c in CASES])
def test_bad_input_exits_2_with_one_clear_line(tmp_path, monkeypatch, capfd, name, files, argv, says):
    """The command line's main() in this process (the rc `fleet-bridge` exits with; an exception other than
    its own errors escapes it and fails the test as a traceback would): 1.5 s less a case than a process each.
    The tests below start the real process."""
    from fleet_bridge.cli import main

    argv = _prepared(tmp_path, files, argv)
    monkeypatch.chdir(tmp_path)
    try:
        rc = main(argv)
    except SystemExit as e:                       # argparse's own refusals
        rc = e.code
    err = capfd.readouterr().err
    assert rc == 2, (rc, err[-2000:])
    assert says in err, err[-2000:]
    assert len(err) < 4000                        # a line or a short list, not a dump of the input


def test_bad_input_in_a_process_of_its_own(tmp_path):
    """One case as a user meets it: `fleet-bridge` exits 2 with the short list and no traceback."""
    _, files, argv, says = CASES[0]
    r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", *_prepared(tmp_path, files, argv)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert says in r.stderr and len(r.stderr) < 4000, r.stderr[-2000:]


def test_a_port_in_use_is_named(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("0.0.0.0", 0))
        port = s.getsockname()[1]
        (tmp_path / "m.toml").write_text('preset = "ifac2022"\n')
        r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "fly", "m.toml", "--vehicle",
                            f"udpin://0.0.0.0:{port}", "--backend", "pymavlink", "--dry-run", "--out", "f"],
                           cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and f"udpin://0.0.0.0:{port}: cannot open" in r.stderr, r.stderr[-1000:]


def test_an_emulator_port_in_use_is_named():
    """Another emulator or a PX4 SITL holding the listen port: exit 2 naming it, not a traceback from bind."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        r = subprocess.run([sys.executable, "-m", "fleet_bridge.cli", "emulate", "--vehicles", "1",
                            "--listen-base", str(port), "--base-port", str(port + 1)],
                           capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-1000:]
    assert f"--listen-base {port}: vehicle 1 cannot listen on UDP {port}" in r.stderr, r.stderr[-1000:]
