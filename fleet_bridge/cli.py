"""The `fleet-bridge` command line."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from mission.config import Mission, load_mission, preset_names
from mission.errors import FleetBridgeError

from .cli_flight import (
    broker_from_args,
    broker_options,
    cmd_ardupilot_sitl,
    cmd_demo,
    cmd_emulate,
    cmd_fly,
    cmd_px4_sitl,
    console_options,
)
from .cli_maps import map_commands
from .cli_photos import photo_commands
from .cli_types import finite_arg, positive_arg

if TYPE_CHECKING:
    from mission.scenario import Scenario


def _mission(args: argparse.Namespace) -> Mission:
    overrides = {}
    if getattr(args, "duration", None) is not None:
        overrides["run"] = {"duration": args.duration}
    if args.mission:
        return load_mission(path=args.mission, overrides=overrides)
    return load_mission(preset=args.preset or "ifac2022", overrides=overrides)


def cmd_simulate(args: argparse.Namespace) -> int:
    from mission.sources import scenario_for
    from sim.simulator import simulate

    from .rundir import RunRecorder

    m = _mission(args)
    if args.planner:
        from .compare import with_planner
        m = with_planner(m, args.planner, args.lane_spacing)
    sc = scenario_for(m, args.priority)
    for w in sc.warnings:
        print(f"warning: {w}", file=sys.stderr)
    _plan(sc, args.quiet)
    broker = broker_from_args(args, m)
    with RunRecorder(args.out, sc) as rec:
        observers = [rec]
        if broker is not None:
            from .mqtt import live_simulation
            s = live_simulation(sc, rec, broker, progress=not args.quiet)
        else:
            simulate(sc, observers, progress=not args.quiet)
            s = rec.close(completed=True)
    print(f"J: {s['J0']:.4g} -> {s['J_final']:.4g} ({100 * s['J_final_fraction']:.1f} % of J0) "
          f"in {s['t_final']:.0f} s; "
          f"10 % {_at(s['t_10pct'])}, 1 % {_at(s['t_1pct'])}; max speed {s['max_speed']:.2f} m/s, "
          f"min separation {s['min_separation']} m; dropped {100 * s['dropped_fraction']:.3f} %")
    print(f"run directory: {args.out}  (draw the figures with: fleet-bridge report {args.out})")
    return 0


def _at(t: float | None) -> str:
    return "not reached" if t is None else f"at {t} s"


def cmd_plan(args: argparse.Namespace) -> int:
    from mission.plans.planner import Choice
    from mission.sources import scenario_for

    from . import planfile
    from .flight import plan_for_flight

    m = load_mission(path=args.mission)
    sc = scenario_for(m, args.priority)
    for w in sc.warnings:
        print(f"warning: {w}", file=sys.stderr)
    choice = plan_for_flight(sc, m.flight) or Choice("aacc", None, None)
    out = Path(args.out)
    planfile.write(out / "plan.json", choice, sc, m.flight)
    print(choice.describe(m.plan.target))
    if choice.plan is not None:
        files = planfile.qgc_plans(out, choice.plan, sc, m.fleet.u_max)
        print(f"QGroundControl plans: {', '.join(str(f) for f in files)}")
    print(f"fly it without planning again: fleet-bridge fly {args.mission} --plan {out / 'plan.json'} --vehicle ...")
    return 0


def _plan(sc: Scenario, quiet: bool = False) -> None:
    """Plan before take-off (plan.planner = "auto") and say what was chosen."""
    say = None if quiet else (lambda text: print(text, file=sys.stderr, flush=True))
    choice = sc.plan_flight(say)
    if choice is not None and choice.candidates:
        print(choice.describe(sc.mission.plan.target), file=sys.stderr)


def cmd_compare(args: argparse.Namespace) -> int:
    from .compare import compare, table

    m = _mission(args)
    rows = compare(m, [p.strip() for p in args.planners.split(",") if p.strip()], args.out, args.priority)
    print(table(rows))
    print(f"figure: {Path(args.out) / 'compare.png'}; table: {Path(args.out) / 'compare.csv'}")
    return 0


def cmd_coverage_quality(args: argparse.Namespace) -> int:
    from .images import quality

    q = quality(args.run_dir)
    print(f"{q['photos']} photos, {q['points']} canopy points: views median {q['views_median']:g} "
          f"(p10 {q['views_p10']:g}), azimuth sectors median {q['azimuth_sectors_median']:g} of 8, "
          f"{100 * q['share_ge3_sectors']:.1f} % of points seen from >= 3 sectors, max triangulation angle median "
          f"{q['max_triangulation_deg_median']:.1f} deg")
    print(f"{Path(args.run_dir) / 'coverage_quality.json'}, {Path(args.run_dir) / 'figures' / 'coverage_quality.png'}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from .report import report

    for p in report(args.run_dir):
        print(p)
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run, stdout_to_stderr

    with stdout_to_stderr():       # stdout carries exactly one JSON object
        res = run(args.scenario)
    print(json.dumps(res) if args.json else json.dumps(res, indent=2))
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from .replay import replay

    m = load_mission(path=args.mission) if args.mission else None
    s = replay(args.logs, args.out, m, gated=not args.any_altitude, max_speed=args.max_speed)
    print(f"replay: J {s['J0']:.4g} -> {s['J_final']:.4g} ({100 * s['J_final_fraction']:.1f} % of J0) over "
          f"{s['t_final']:.1f} s; run directory: {args.out}  (figures: fleet-bridge report {args.out})")
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    import asyncio

    from .watch import watch

    web = None
    if args.web:
        from .web import parse_listen
        web = parse_listen(args.web)
    asyncio.run(watch(broker_from_args(args), args.mission, args.seconds, web=web))
    return 0


def _mission_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("--preset", help=f"a shipped preset: {', '.join(preset_names())} (default ifac2022)")
    g.add_argument("--mission", help="a mission file (.toml or .yaml); it may name `preset = ...` to extend")


def _home_args(p: argparse.ArgumentParser) -> None:
    """Where a command puts its vehicles: vehicle 1's home and the others' spacing eastwards."""
    p.add_argument("--home", default="47.397742,8.545594,488.0", help="LAT,LON,ALT of vehicle 1")
    p.add_argument("--spacing", type=finite_arg, default=2.5, help="m between homes, eastwards")


def _live_outputs(p: argparse.ArgumentParser, func: Callable[[argparse.Namespace], int]) -> None:
    """A flight command's live outputs (MQTT, the console and the operator page), and what runs it."""
    broker_options(p)
    console_options(p)
    p.set_defaults(func=func)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="fleet-bridge", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("simulate", help="fly a mission in the in-process simulator")
    _mission_args(p)
    p.add_argument("--priority", help="priority raster (GeoTIFF, .npy or PNG) as phi(0)")
    p.add_argument("--duration", type=float, help="mission length in seconds")
    p.add_argument("--out", required=True, help="run directory to write")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--planner", choices=["auto", "aacc", "survey", "crosshatch"],
                   help="default: the mission's plan.planner. auto: the fastest of AACC and lane plans, chosen by "
                        "simulation before take-off; aacc: the coverage controller alone; or a survey over the field "
                        "(lanes along the rows; crosshatch adds lanes across)")
    p.add_argument("--lane-spacing", type=float, help="survey lane spacing, m (default 2 sigma)")
    broker_options(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("compare", help="planners on the same field: J(t) curves and a table")
    _mission_args(p)
    p.add_argument("--priority", help="priority raster as phi(0)")
    p.add_argument("--duration", type=float, help="mission length in seconds")
    p.add_argument("--planners", default="auto,aacc,survey,crosshatch",
                   help="comma-separated: auto (planned before take-off), aacc (the controller alone), survey, "
                        "crosshatch (surveys sweep their lane spacing, 1-3.5 sigma)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_compare)

    p = sub.add_parser("coverage-quality", help="what the photos of a run give photogrammetry: views, "
                       "directions, triangulation angles per canopy point")
    p.add_argument("run_dir")
    p.set_defaults(func=cmd_coverage_quality)

    p = sub.add_parser("report", help="draw the figures of a run directory")
    p.add_argument("run_dir")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("demo", help="the main job: fly the ifac2022 mission with emulated vehicles over MAVLink")
    p.add_argument("--vehicles", type=int, default=3)
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--backend", choices=["mavsdk", "pymavlink"],
                   help="default mavsdk (pymavlink with --ardupilot)")
    p.add_argument("--base-port", type=int, default=14540)
    p.add_argument("--speed-factor", type=float, default=2.5, help="simulated time per wall second")
    p.add_argument("--px4", metavar="PACKAGE", help="fly real PX4 SITL (SIH) instances from this package "
                   "(a PX4 SITL tree or its .tar.gz) instead of the emulator; real time")
    p.add_argument("--ardupilot", metavar="PACKAGE", help="fly real ArduCopter SITL instances from this package "
                   "(bin/arducopter and params/copter.parm, or its .tar.gz) instead of the emulator; pymavlink, 2x")
    _live_outputs(p, cmd_demo)

    p = sub.add_parser("px4-sitl", help="run N PX4 SITL (SIH) instances in the foreground; Ctrl-C stops them")
    p.add_argument("--vehicles", type=int, default=3)
    p.add_argument("--package", required=True, help="PX4 SITL tree (bin/px4 and etc/) or its .tar.gz")
    _home_args(p)
    p.add_argument("--workdir", help="instances' working directories (default: a temporary folder, removed)")
    p.set_defaults(func=cmd_px4_sitl)

    p = sub.add_parser("ardupilot-sitl", help="run N ArduCopter SITL instances in the foreground (instance i sends "
                                              "MAVLink to UDP 14540+i, as PX4 SITL does); Ctrl-C stops them")
    p.add_argument("--vehicles", type=int, default=3)
    p.add_argument("--package", required=True, help="ArduCopter SITL tree (bin/arducopter and params/copter.parm) "
                                                    "or its .tar.gz")
    _home_args(p)
    p.add_argument("--speedup", type=float, default=1.0, help="simulation speed over real time (ArduPilot's own)")
    p.add_argument("--first-instance", type=int, default=0, metavar="K",
                   help="number the instances from K (system id K+1, UDP 14540+K): beside PX4 SITL instances 0..K-1")
    p.add_argument("--camera", action="store_true", help="a camera on each (CAM1_TYPE 1): photos reported as "
                                                         "CAMERA_FEEDBACK")
    p.add_argument("--workdir", help="instances' working directories (default: a temporary folder, removed)")
    p.set_defaults(func=cmd_ardupilot_sitl)

    p = sub.add_parser("plan", help="plan a flight once (plan.json and each vehicle's QGroundControl .plan), to "
                                    "fly later with fly --plan")
    p.add_argument("mission", help="mission file (.toml or .yaml)")
    p.add_argument("--priority", help="priority raster as phi(0)")
    p.add_argument("--out", required=True, help="folder for plan.json and vehicle_N.plan")
    p.set_defaults(func=cmd_plan)

    p = sub.add_parser("fly", help="fly a mission with PX4 vehicles (SITL or real)")
    p.add_argument("mission", nargs="?", help="mission file (.toml or .yaml); with --resume, the run's own")
    p.add_argument("--vehicle", action="append", required=True,
                   help="connection URL per vehicle (udpin://0.0.0.0:14540, serial:///dev/ttyUSB0:57600); "
                        "URL#SYSID picks one system id on a shared link")
    p.add_argument("--backend", choices=["mavsdk", "pymavlink"], default="mavsdk")
    p.add_argument("--priority", help="priority raster as phi(0)")
    p.add_argument("--out", default="runs/flight")
    p.add_argument("--dry-run", action="store_true", help="connect and run the preflight gate only")
    p.add_argument("--plan", metavar="PLAN_JSON", help="fly this plan (fleet-bridge plan) without planning again; "
                                                     "refused if it was made for another mission")
    p.add_argument("--resume", metavar="RUN_DIR", help="go on with an interrupted flight from its last psi")
    p.add_argument("--continue", dest="continue_run", metavar="RUN_DIR",
                   help="the run's next sortie: take off again (fresh batteries) and go on from its psi")
    p.add_argument("--accept-risk", action="store_true",
                   help="fly even with risky autopilot settings (offboard loss to Position, no geofence action, ...)")
    p.add_argument("--set-params", action="store_true",
                   help="write the recommended value of every risky autopilot setting on each vehicle (shown in "
                        "the preflight report), read it back, then judge")
    p.add_argument("--on-end", choices=["land", "return"], default=None,
                   help="what the vehicles do at the end (default: the mission's flight.on_end, land)")
    p.add_argument("--signing-key-file", metavar="FILE",
                   help="MAVLink 2 signing with the key in FILE (64 hex digits or a passphrase, as MAVProxy's "
                        "`signing setup`): everything sent signed, only signed messages believed (pymavlink backend)")
    p.add_argument("--no-fence", action="store_true",
                   help="do not upload the flight box as the autopilots' geofence (warned: if the bridge dies, "
                        "nothing on board keeps them over the field)")
    p.add_argument("--share", metavar="BROKER", help="share the field with the other bridges flying --mission-id "
                   "over this MQTT broker HOST[:PORT] (positions, coverage; the mission's [share] by default; "
                   "TLS and credentials as --mqtt-*)")
    p.add_argument("--mission-id", help="the shared field's id: bridges with the same id fly one field")
    p.add_argument("--bridge", help="this bridge's name among them (default: host and process id; a resumed run "
                   "keeps its own)")
    _live_outputs(p, cmd_fly)

    p = sub.add_parser("emulate", help="N PX4-like vehicles on UDP, like PX4 SITL instances")
    p.add_argument("--vehicles", type=int, default=3)
    p.add_argument("--base-port", type=int, default=14540, help="vehicle i sends to this + i")
    p.add_argument("--listen-base", type=int, default=14580, help="vehicle i listens on this + i (0: any)")
    p.add_argument("--mission", help="put the vehicles at this mission's start positions (instead of --home)")
    _home_args(p)
    p.add_argument("--speed-factor", type=float, default=1.0)
    p.add_argument("--loss", type=float, default=0.0, help="packet loss probability, each direction")
    p.add_argument("--latency", type=float, default=0.0, help="added latency, s, each direction")
    p.add_argument("--silent-at", action="append", metavar="I:T[:S]",
                   help="vehicle I goes silent at time T (for S seconds only: a link that comes back)")
    p.add_argument("--gps-loss-at", action="append", metavar="I:T", help="vehicle I loses GPS at time T")
    p.add_argument("--low-battery-at", action="append", metavar="I:T", help="vehicle I's battery drops at T")
    p.add_argument("--rc-takeover-at", action="append", metavar="I:T",
                   help="at time T a pilot switches vehicle I to Position on the RC and holds it there")
    p.add_argument("--no-camera", action="store_true", help="vehicles without a camera component (id 100)")
    p.add_argument("--signing-key-file", metavar="FILE",
                   help="accept only MAVLink 2 messages signed with the key in FILE, and sign everything sent")
    p.add_argument("--stats-json", help="write link and setpoint statistics here on exit")
    p.set_defaults(func=cmd_emulate)

    map_commands(sub)
    photo_commands(sub)

    p = sub.add_parser("watch", help="live terminal view of a mission's MQTT telemetry")
    broker_options(p)
    p.add_argument("--mission", default="+", help="mission name (default: every mission)")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long")
    p.add_argument("--web", metavar="HOST:PORT", help="also serve the operator page, fed from MQTT (read-only)")
    p.set_defaults(func=cmd_watch)

    p = sub.add_parser("replay", help="recompute psi, phi and J from recorded positions")
    p.add_argument("logs", nargs="+", help="run directories, PX4 .ulg, MAVLink .tlog or ArduPilot DataFlash .bin files")
    p.add_argument("--mission", help="mission file (field frame, model); default: ifac2022 at the first position")
    p.add_argument("--any-altitude", action="store_true",
                   help="count all of the exposure at any altitude (else it follows the height off z_c)")
    p.add_argument("--max-speed", type=positive_arg, default=30.0,
                   help="m/s: a fix implying more than this from the last one is cut out (reported)")
    p.add_argument("--out", required=True)
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("bench", help="benchmark the controller, the compression and a mission")
    p.add_argument("--json", action="store_true", help="one JSON object on one line")
    p.add_argument("--scenario", choices=["ifac2022", "large"], default="ifac2022")
    p.set_defaults(func=cmd_bench)
    return ap


def main(argv: list[str] | None = None) -> int:
    # the library reports progress and warnings through logging; the command line shows its own, bare, on
    # stderr (not the root logger: aiohttp would log every request of the web view)
    ours = logging.getLogger("fleet_bridge")
    if not ours.handlers:
        shown = logging.StreamHandler(sys.stderr)
        shown.setFormatter(logging.Formatter("%(message)s"))
        ours.addHandler(shown)
        ours.setLevel(logging.INFO)
        ours.propagate = False
    args = parser().parse_args(argv)
    try:
        return args.func(args)
    except FleetBridgeError as err:        # user-facing; anything else is a bug and keeps its traceback
        print(f"fleet-bridge: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fleet-bridge: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
