"""The flight commands: fly, demo, emulate and px4-sitl, and what they print for the operator."""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from mission.config import MissionError, load_mission
from mission.errors import InputError

from .cli_types import fault_spec_arg, home_arg, metres_text

if TYPE_CHECKING:
    from mission.config import Mission, ShareConfig

    from .mqtt import BrokerSettings
    from .operator import OperatorOptions
    from .sitl import SitlFleet


def _print_photos(s: dict, out: Path) -> None:
    q = s.get("coverage_quality")
    if q:
        print(f"photos: {s['photos']} ({s.get('photos_captured', 0)} from the cameras) in {out / 'images.csv'} and "
              f"{out / 'geo.txt'}; views per canopy point median {q['views_median']:g}, azimuth sectors median "
              f"{q['azimuth_sectors_median']:g} of 8 ({out / 'coverage_quality.json'})")


EXIT_NOT_COMPLETED = 4      # 2: bad input, 3: preflight refused


EXIT_SORTIE_DONE = 5        # the batteries' sortie is flown; fly --continue goes on


def _console(args: argparse.Namespace) -> OperatorOptions:
    from .operator import OperatorOptions
    from .web import parse_listen, read_token

    web = parse_listen(args.web) if args.web else None
    token = read_token(args.web_token_file) if args.web_token_file else None
    return OperatorOptions(web=web, token=token, status=not args.no_status, verbose=args.verbose)


def _exit_for(summary: dict) -> int:
    """0 only for a completed mission; otherwise say how it ended."""
    if summary.get("completed"):
        return 0
    if summary.get("outcome") == "sortie_done":
        print(f"fleet-bridge: sortie {summary.get('sortie')} of {summary.get('sorties_planned')} done, everyone "
              "landed: swap the batteries, then fleet-bridge fly --continue RUN_DIR", file=sys.stderr)
        return EXIT_SORTIE_DONE
    print(f"fleet-bridge: the mission did not complete: outcome {summary.get('outcome', 'unknown')} "
          "(events.jsonl says why)", file=sys.stderr)
    return EXIT_NOT_COMPLETED


def cmd_fly(args: argparse.Namespace) -> int:
    import asyncio

    from .flight import FlyRequest, fly
    from .manager import PreflightError

    run = args.resume or args.continue_run
    if args.resume and args.continue_run:
        raise InputError("--resume (a crashed flight) or --continue (the next sortie), not both")
    if run:
        out = Path(run)
        m = load_mission(path=args.mission) if args.mission else load_mission(path=out / "mission.toml")
    elif args.mission:
        out, m = Path(args.out), load_mission(path=args.mission)
    else:
        raise MissionError("fly needs a MISSION file (or --resume / --continue RUN_DIR)")
    try:
        update = ({"on_end": args.on_end} if args.on_end else {}) | ({"fence": False} if args.no_fence else {})
        settings = m.flight.model_copy(update=update)
        if args.no_fence:
            print("warning: --no-fence: the autopilots get no geofence; only the bridge keeps the vehicles inside "
                  "the field", file=sys.stderr)
        res = asyncio.run(fly(FlyRequest(
            m, args.vehicle, out, _backend(args.backend, len(args.vehicle)), args.dry_run, settings=settings,
            priority=args.priority, broker=broker_from_args(args, m), resume=bool(run),
            console=_console(args), accept_risk=args.accept_risk, set_params=args.set_params,
            next_sortie=bool(args.continue_run), signing_key=_signing_key(args),
            plan_file=Path(args.plan) if args.plan else None, share=share_from_args(args, m))))
    except PreflightError as e:
        for r in e.report:
            print(f"{'ok  ' if r['ok'] else 'FAIL'} {r['check']}: {r['detail']}")
        print(_verdict(e.report), file=sys.stderr)
        print("preflight refused: no vehicle was armed", file=sys.stderr)
        return 3
    if args.dry_run:
        for r in res["preflight"]:
            print(f"{'ok  ' if r['ok'] else 'FAIL'} {r['check']}: {r['detail']}")
        print(_verdict(res["preflight"]))
        return 0 if all(r["ok"] for r in res["preflight"]) else 3
    print(_summary_line(res, out))
    return _exit_for(res)


def _verdict(report: list[dict]) -> str:
    """One line: the gate's verdict and the risks the operator accepted."""
    bad = [r["check"] for r in report if not r["ok"]]
    risks = [r["check"] for r in report if r["ok"] and "RISK" in str(r["detail"])]
    fixed = [r["check"] for r in report if "set by --set-params" in str(r["detail"])]
    head = f"preflight: {len(report) - len(bad)} of {len(report)} checks pass" + \
        (f"; FAILED: {', '.join(bad)}" if bad else "")
    return head + (f"; risks accepted (--accept-risk): {', '.join(risks)}" if risks else "") + \
        (f"; written by --set-params: {', '.join(fixed)}" if fixed else "")


def _summary_line(s: dict, out: Path) -> str:
    """What the operator needs at the end; the whole summary is in the run directory."""
    frac = s.get("J_final_fraction")
    sep = s.get("min_separation")
    return (f"outcome {s.get('outcome', 'unknown')}: J {100 * frac:.1f} % of J0 after {s.get('t_final', 0):.0f} s"
            if frac is not None else f"outcome {s.get('outcome', 'unknown')}") + \
        (f", min separation {sep:.2f} m" if isinstance(sep, int | float) else "") + \
        (f", {s['photos_captured']} photos" if s.get("photos_captured") else "") + \
        "".join(f"; vehicle {k} {v['phase']}" for k, v in s.get("vehicles", {}).items() if v["phase"] != "landed") + \
        f"; run directory {out} (summary.json, events.jsonl)"


MAVSDK_MAX_VEHICLES = 19   # libmavsdk 4.1 corrupts its heap with 20 or more instances (one per link)


def _backend(backend: str, vehicles: int) -> str:
    """The backend asked for, except MAVSDK for fleets it cannot hold: then pymavlink, said so."""
    if backend == "mavsdk" and vehicles > MAVSDK_MAX_VEHICLES:
        print(f"warning: {vehicles} vehicles: MAVSDK 4.1 fails with 20 or more links (a fence upload goes out "
              "corrupted, the process aborts on exit); flying them with --backend pymavlink", file=sys.stderr)
        return "pymavlink"
    return backend


def _signing_key(args: argparse.Namespace) -> bytes | None:
    from .signing import read_key
    return read_key(args.signing_key_file) if args.signing_key_file else None


def cmd_px4_sitl(args: argparse.Namespace) -> int:
    from mission.frames import spaced_homes

    from .px4_sitl import Px4Fleet

    if not 1 <= args.vehicles <= 10:
        raise InputError(f"--vehicles {args.vehicles}: allowed 1..10 (PX4 SITL gives instances above 9 one port)")
    return _run_sitl(Px4Fleet(args.package, spaced_homes(args.vehicles, home_arg(args.home), args.spacing),
                              args.workdir), "PX4")


def cmd_ardupilot_sitl(args: argparse.Namespace) -> int:
    from mission.frames import spaced_homes

    from .ardupilot_sitl import ArduCopterFleet

    if not 1 <= args.vehicles <= 10 or not 0 <= args.first_instance <= 10 - args.vehicles:
        raise InputError(f"--vehicles {args.vehicles} from --first-instance {args.first_instance}: instances 0..9 "
                         "(the ports of PX4 SITL's 10)")
    return _run_sitl(ArduCopterFleet(args.package, spaced_homes(args.vehicles, home_arg(args.home), args.spacing),
                                     args.workdir, speedup=args.speedup, first=args.first_instance,
                                     camera=args.camera), "ArduCopter",
                     args.first_instance)


def _run_sitl(fleet: SitlFleet, name: str, first: int = 0) -> int:
    """Run the instances in the foreground until Ctrl-C or SIGTERM, then stop every one of them."""
    from .px4_sitl import GCS_LISTEN, api_url
    from .sitl import SitlError

    stop: dict[str, int | None] = {"signal": None}

    def on_signal(sig: int, _frame: object) -> None:
        stop["signal"] = sig
    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        fleet.start()
        for i, home in enumerate(fleet.homes, start=first):
            print(f"vehicle {i + 1}: {name} SITL instance {i}, {api_url(i)} (GCS UDP {GCS_LISTEN + i}), home "
                  f"{home[0]:.7f}, {home[1]:.7f}, {home[2]:.1f}", flush=True)
        print(f"{fleet.n} {name} instances running in {fleet.workdir}; Ctrl-C stops them", flush=True)
        while stop["signal"] is None:
            dead = fleet.dead()
            if dead:
                tail = fleet.log(dead[0]).strip().splitlines()[-5:]
                raise SitlError(f"{name} instance {dead[0]} stopped on its own; its log ends:\n  "
                                + "\n  ".join(tail))
            time.sleep(0.2)
    finally:
        fleet.stop()
        for s, h in old.items():
            signal.signal(s, h)
    print(f"{name} instances shut down", flush=True)
    return 0


def cmd_emulate(args: argparse.Namespace) -> int:
    import asyncio

    from sim.emulator import EmulatedFleet

    home = home_arg(args.home)
    where: dict = {"home": home, "spacing": args.spacing}
    if args.mission:          # at the mission's start positions, as demo and px4-sitl put them
        from .flight import start_homes
        homes = start_homes(load_mission(path=args.mission))
        if len(homes) != args.vehicles:
            raise InputError(f"--mission {args.mission}: {len(homes)} start positions for --vehicles "
                             f"{args.vehicles}")
        where = {"homes": homes}
    # the faults are checked before any port is taken: bad input costs nothing
    faults = [(attr, *fault_spec_arg(item, attr, args.vehicles))
              for spec, attr in ((args.silent_at, "silent_at"), (args.gps_loss_at, "gps_loss_at"),
                                 (args.low_battery_at, "low_battery_at"), (args.rc_takeover_at, "rc_takeover_at"))
              for item in spec or []]

    async def run() -> dict:
        async with EmulatedFleet(args.vehicles, base_port=args.base_port, **where,
                                 speed_factor=args.speed_factor, loss=args.loss, latency=args.latency,
                                 listen_base=args.listen_base, camera=not args.no_camera,
                                 signing_key=_signing_key(args)) as fleet:
            for attr, i, t, span in faults:
                setattr(fleet.vehicles[i - 1].faults, attr, t)
                if span is not None:
                    fleet.vehicles[i - 1].faults.silent_for = span
            for ev in fleet.vehicles:
                print(f"vehicle {ev.sysid}: UDP {ev.port} -> {ev.target[0]}:{ev.target[1]}, home {ev.home}",
                      flush=True)
            print(f"{args.vehicles} vehicles at {args.speed_factor}x real time; Ctrl-C stops", flush=True)
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            await stop.wait()
            return fleet.report()

    report = asyncio.run(run())
    if args.stats_json:
        Path(args.stats_json).write_text(json.dumps(report))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    import asyncio

    from .flight import demo
    from .report import report

    console = _console(args)
    if args.px4 and args.ardupilot:
        raise InputError("--px4 and --ardupilot: one of them")
    if args.ardupilot:
        from .flight import demo_ardupilot
        if args.backend == "mavsdk":
            raise InputError("--ardupilot flies with --backend pymavlink (MAVSDK's ArduPilot support is partial)")
        s = asyncio.run(demo_ardupilot(args.vehicles, Path(args.out), args.ardupilot, broker=broker_from_args(args),
                                       console=console))
    elif args.px4:
        from .flight import demo_px4
        s = asyncio.run(demo_px4(args.vehicles, Path(args.out), args.px4, _backend(args.backend or "mavsdk",
                                 args.vehicles), broker=broker_from_args(args), console=console))
    else:
        s = asyncio.run(demo(args.vehicles, Path(args.out), _backend(args.backend or "mavsdk", args.vehicles),
                             args.base_port, args.speed_factor, broker=broker_from_args(args), console=console))
    figs = report(args.out)
    kind = "PX4 SITL" if args.px4 else "ArduCopter SITL" if args.ardupilot else "emulated"
    print(f"demo: {args.vehicles} {kind} vehicles, J {s['J0']:.4g} -> {s['J_final']:.4g} "
          f"({100 * s['J_final_fraction']:.1f} % of J0) in {s['t_final']:.0f} s of flight; "
          f"max speed {s['max_speed']:.2f} m/s, min separation {metres_text(s['min_separation'])}")
    print(f"run directory: {args.out}")
    print("figures: " + ", ".join(str(f) for f in figs))
    _print_photos(s, Path(args.out))
    return _exit_for(s)


def broker_from_args(args: argparse.Namespace, m: Mission | None = None) -> BrokerSettings | None:
    """Broker settings from --broker and friends, else the mission file's [mqtt] (off without either)."""
    from .mqtt import BrokerSettings, read_password

    if getattr(args, "broker", None):
        return BrokerSettings.parse(args.broker, username=args.mqtt_user, password=read_password(
            args.mqtt_password_file), tls=args.mqtt_tls, ca_file=args.mqtt_ca)
    if m is not None and m.mqtt is not None:
        return BrokerSettings.configured(m.mqtt)
    return None


def share_from_args(args: argparse.Namespace, m: Mission) -> ShareConfig | None:
    """fly --share BROKER --mission-id ID [--bridge NAME], over the mission's [share]; off without either."""
    from mission.config import ShareConfig

    if not (args.share or args.mission_id or args.bridge):
        return m.share
    base = m.share.model_dump() if m.share is not None else {}
    cli = {"broker": args.share, "mission_id": args.mission_id, "bridge": args.bridge}
    if args.share and args.mqtt_user:
        cli |= {"username": args.mqtt_user, "password_file": args.mqtt_password_file, "tls": args.mqtt_tls,
                "ca_file": args.mqtt_ca}
    merged = base | {k: v for k, v in cli.items() if v}
    if not merged.get("broker") or not merged.get("mission_id"):
        raise InputError("--share BROKER and --mission-id ID go together (or [share] broker and mission_id)")
    return ShareConfig.model_validate(merged)


def console_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--web", metavar="HOST:PORT", help="serve the operator's live web view (e.g. 127.0.0.1:8080; "
                   "loopback unless you name another address); the command token is printed at start")
    p.add_argument("--web-token-file", metavar="FILE", help="read the web view's command token from this file")
    p.add_argument("--no-status", action="store_true", help="no status line on the terminal")
    p.add_argument("--verbose", action="store_true", help="show MAVSDK's own log lines")


def broker_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--broker", help="MQTT broker HOST[:PORT] for live telemetry (off when not given)")
    p.add_argument("--mqtt-user")
    p.add_argument("--mqtt-password-file", metavar="FILE",
                   help="read the broker password from this file (else $FLEET_BRIDGE_MQTT_PASSWORD; never on argv)")
    p.add_argument("--mqtt-tls", action="store_true")
    p.add_argument("--mqtt-ca", help="CA certificate file for TLS")
