"""How well the velocity response flights are planned with (mission.vehicle.response) follows PX4 SIH on a whole
flight: PX4's own ULog of each vehicle gives the offboard velocity setpoints it took (trajectory_setpoint) and
the velocity it flew (vehicle_local_position_groundtruth); the setpoints are stepped through the model from the
vehicle's first velocity and compared with PX4's over the first ``--seconds`` of offboard flight, for the
model's constants and for a grid of others.

    FLEET_BRIDGE_BENCH_KEEP=DIR python tests/bench/px4.py setpoints --mode velocity   # flights with their ULogs
    python tests/bench/response_fit.py DIR                                          # every ULog under DIR

PX4's logger keeps trajectory_setpoint at 5 Hz, not the bridge's 20: the setpoints are held between samples,
so the figures are an upper bound on the model's error. Prints one JSON object: per log the model's RMS error
(m/s), and the grid's best constants over all logs.
"""
import argparse
import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from mission.vehicle.response import ACC_HOR, TAU, VEL_FF, VEL_TI, XY_VEL_MAX  # noqa: E402

DT = 0.02                 # the emulator's physics step
OFFBOARD = 14             # vehicle_status.nav_state


def flight(log: Path, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """(setpoints held at DT, PX4's true velocity at DT), horizontal NED, over the first ``seconds`` offboard."""
    from pyulog import ULog

    u = ULog(str(log), ["trajectory_setpoint", "vehicle_local_position_groundtruth", "vehicle_status"])
    status = u.get_dataset("vehicle_status").data
    offboard = status["timestamp"][status["nav_state"] == OFFBOARD]
    if not len(offboard):
        raise ValueError(f"{log}: never in offboard")
    sp = u.get_dataset("trajectory_setpoint").data
    ts = sp["timestamp"] / 1e6
    keep = (ts >= offboard[0] / 1e6) & np.isfinite(sp["velocity[0]"])
    ts, vn, ve = ts[keep], sp["velocity[0]"][keep], sp["velocity[1]"][keep]
    truth = u.get_dataset("vehicle_local_position_groundtruth").data
    tt = truth["timestamp"] / 1e6
    t = np.arange(ts[0] + 0.5, min(ts[0] + seconds, ts[-1]), DT)
    k = np.searchsorted(ts, t, side="right") - 1
    return (np.stack([vn[k], ve[k]], 1).astype(float),
            np.stack([np.interp(t, tt, truth["vx"]), np.interp(t, tt, truth["vy"])], 1))


def respond(u: np.ndarray, v0: np.ndarray, ff: float, tau: float, acc: float) -> np.ndarray:
    """mission.vehicle.response.horizontal_step's velocity-only response, its constants as arguments."""
    v, vint, out = v0.copy(), np.zeros(2), np.empty_like(u)
    gain, lim = min(1.0, DT / tau), acc * DT
    for i, ui in enumerate(u):
        out[i] = v
        s = math.hypot(*ui)
        ui = ui * (XY_VEL_MAX / s) if s > XY_VEL_MAX else ui
        vint += (ui - v) * DT / VEL_TI
        d = (ff * ui + vint - v) * gain
        a = math.hypot(*d)
        v = v + (d * lim / a if a > lim else d)
    return out


def rms(u: np.ndarray, truth: np.ndarray, ff: float, tau: float, acc: float) -> float:
    return float(np.sqrt(np.mean(np.sum((respond(u, truth[0], ff, tau, acc) - truth) ** 2, axis=1))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", nargs="+", type=Path, help="folders holding PX4 ULogs (searched recursively)")
    ap.add_argument("--seconds", type=float, default=40.0, help="offboard flight compared, s")
    args = ap.parse_args()
    logs = sorted(p for d in args.dirs for p in d.rglob("*.ulg"))
    if not logs:
        ap.error("no .ulg under " + ", ".join(map(str, args.dirs)))
    flights = [flight(p, args.seconds) for p in logs]
    model = (VEL_FF, TAU, ACC_HOR)
    grid = list(itertools.product((0.6, 0.75, 0.9), (0.2, 0.35, 0.5, 0.7), (3.0, 5.0, 10.0)))
    score = {g: float(np.mean([rms(u, tr, *g) for u, tr in flights])) for g in grid}
    best = min(score, key=score.__getitem__)
    print(json.dumps({
        "bench": "response-fit", "logs": len(logs), "seconds": args.seconds,
        "model": {"ff": model[0], "tau_s": model[1], "acc": model[2],
                  "rms_mps": [round(rms(u, tr, *model), 3) for u, tr in flights]},
        "best": {"ff": best[0], "tau_s": best[1], "acc": best[2],
                 "rms_mps": [round(rms(u, tr, *best), 3) for u, tr in flights]},
        "speed_mps": [round(float(np.mean(np.hypot(*tr.T))), 2) for _, tr in flights]}))


if __name__ == "__main__":
    main()
