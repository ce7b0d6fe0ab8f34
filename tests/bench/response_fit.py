"""How well the velocity response flights are planned with (mission.vehicle.response) follows PX4 SIH on a whole
flight: the offboard velocity setpoints each vehicle took are stepped through the model from its first velocity
and compared with the velocity it flew (its ULog's vehicle_local_position_groundtruth) over the first
``--seconds`` of offboard flight, for the model's constants and for a grid of others.

    FLEET_BRIDGE_BENCH_KEEP=DIR python tests/bench/px4.py setpoints --mode velocity   # flights with their ULogs
    python tests/bench/response_fit.py DIR                                          # every PX4 run under DIR

The setpoints are the bridge's own, at 20 Hz (controller.csv's ux_i, uy_i, put on PX4's clock by matching them
to what PX4 logged), or where a run has none, the ULog's trajectory_setpoint: PX4's logger keeps it at 5 Hz, held
between samples, so those figures are an upper bound on the model's error. Prints one JSON object: per vehicle
flight the model's RMS error (m/s) and the setpoints' source, and the grid's best constants over all of them.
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

from mission.vehicle.response import ACC_TILT, TAU_VELOCITY, VEL_FF, VEL_TI, XY_VEL_MAX  # noqa: E402

DT = 0.02                 # the emulator's physics step
OFFBOARD = 14             # vehicle_status.nav_state


def px4_log(log: Path) -> dict:
    """PX4's offboard start, the setpoints it logged and its true velocity, on its own clock (s)."""
    from pyulog import ULog

    u = ULog(str(log), ["trajectory_setpoint", "vehicle_local_position_groundtruth", "vehicle_status"])
    status = u.get_dataset("vehicle_status").data
    offboard = status["timestamp"][status["nav_state"] == OFFBOARD]
    if not len(offboard):
        raise ValueError(f"{log}: never in offboard")
    sp = u.get_dataset("trajectory_setpoint").data
    keep = np.isfinite(sp["velocity[0]"])
    truth = u.get_dataset("vehicle_local_position_groundtruth").data
    return {"t0": offboard[0] / 1e6, "ts": sp["timestamp"][keep] / 1e6,
            "sp": np.stack([sp["velocity[0]"][keep], sp["velocity[1]"][keep]], 1).astype(float),
            "tt": truth["timestamp"] / 1e6, "truth": np.stack([truth["vx"], truth["vy"]], 1).astype(float)}


def sent_ned(run: Path, vehicle: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The bridge's record of what it sent the vehicle (controller.csv), its mission clock and north-east."""
    from fleet_bridge.rundir import read_table
    from mission.config import load_mission
    from mission.frames import FieldFrame

    c = read_table(run, "controller.csv")
    if f"ux{vehicle}" not in c:
        return None
    keep = np.isfinite(c[f"ux{vehicle}"])
    if not keep.any():
        return None
    m = load_mission(path=run / "mission.toml")
    u = np.stack([c[f"ux{vehicle}"][keep], c[f"uy{vehicle}"][keep]], 1)
    return c["t"][keep], FieldFrame(m.field.origin, m.field.heading_deg).velocity_to_ned(u)


def held(ts: np.ndarray, values: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The last value at or before each of t (a setpoint holds until the next)."""
    return values[np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 1)]


def flight(log: Path, run: Path | None, vehicle: int, seconds: float) -> tuple[np.ndarray, np.ndarray, str]:
    """(setpoints at DT, PX4's true velocity at DT, their source), north-east, over the first ``seconds`` of
    offboard flight."""
    px = px4_log(log)
    t = np.arange(px["t0"] + 1.0, min(px["t0"] + seconds, px["ts"][-1]), DT)
    truth = np.stack([np.interp(t, px["tt"], px["truth"][:, k]) for k in range(2)], 1)
    sent = sent_ned(run, vehicle) if run is not None and (run / "controller.csv").exists() else None
    if sent is None:
        return held(px["ts"], px["sp"], t), truth, "ulog 5 Hz"
    # the mission clock onto PX4's: the offset at which the 20 Hz record best matches what PX4 logged taking it
    ts_m, u = sent
    logged = (px["ts"] >= t[0]) & (px["ts"] <= t[-1])
    first = px["ts"][logged][0] - ts_m[0]

    def miss(off: float) -> float:
        return float(np.mean(np.sum((held(ts_m + off, u, px["ts"][logged]) - px["sp"][logged]) ** 2, axis=1)))
    coarse = min(np.arange(first - 600.0, first + 600.0, 0.5), key=miss)
    off = min(np.arange(coarse - 0.5, coarse + 0.5, 0.005), key=miss)
    recorded = (t >= ts_m[0] + off) & (t <= ts_m[-1] + off)      # the record starts with the coverage
    # the match is loose where the controller chatters (the seed's AACC: 1 % of its ticks change it by 2-8 m/s), as PX4's
    # log stamps when it published, not when the setpoint left the bridge
    return held(ts_m + off, u, t[recorded]), truth[recorded], f"bridge 20 Hz, aligned to {math.sqrt(miss(off)):.2f} m/s"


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
    # RUN/px4/instance_K/log/DATE/*.ulg is vehicle K + 1 of the run directory RUN
    where = [(p.parents[4] if p.parents[3].name == "px4" else None, int(p.parents[2].name.split("_")[-1]) + 1)
             for p in logs]
    flights = [flight(p, run, vehicle, args.seconds) for p, (run, vehicle) in zip(logs, where)]
    model = (VEL_FF, TAU_VELOCITY, ACC_TILT)
    grid = list(itertools.product((0.6, 0.75, 0.9), (0.35, 0.5, 0.7, 0.85, 1.0), (3.0, 5.0, ACC_TILT)))
    score = {g: float(np.mean([rms(u, tr, *g) for u, tr, _ in flights])) for g in grid}
    best = min(score, key=score.__getitem__)
    print(json.dumps({
        "bench": "response-fit", "logs": len(logs), "seconds": args.seconds,
        "model": {"ff": model[0], "tau_s": model[1], "acc": model[2],
                  "rms_mps": [round(rms(u, tr, *model), 3) for u, tr, _ in flights]},
        "best": {"ff": best[0], "tau_s": best[1], "acc": best[2],
                 "rms_mps": [round(rms(u, tr, *best), 3) for u, tr, _ in flights]},
        "speed_mps": [round(float(np.mean(np.hypot(*tr.T))), 2) for _, tr, _ in flights],
        "setpoints": [src for *_, src in flights]}))


if __name__ == "__main__":
    main()
