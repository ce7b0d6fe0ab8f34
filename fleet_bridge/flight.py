"""Wiring for `fleet-bridge demo`, `fly` and `emulate`: links, recorder, manager, signals."""
from __future__ import annotations

import asyncio
import dataclasses
import functools
import json
import logging
import signal
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mission.config import FlightConfig, Mission, ShareConfig, load_mission
from mission.errors import InputError
from mission.frames import FieldFrame
from mission.plans.planner import Choice
from mission.scenario import Scenario
from mission.sources import scenario_for
from mission.vehicle.px4 import defaults
from mission.vehicle.response import OffboardResponse

from . import planfile
from .autopilots import PX4
from .link import LinkError, VehicleLink
from .live import LiveState
from .manager import MissionManager, Outlets, PreflightError
from .operator import OperatorConsole, OperatorOptions
from .rundir import RunRecorder

if TYPE_CHECKING:
    from .mqtt import BrokerSettings, Telemetry
    from .share import FieldShare

log = logging.getLogger(__name__)

DEMO_SPEED_FACTOR = 2.5     # the 4-minute ifac2022 mission in under 2 minutes of wall time


def make_link(url: str, backend: str, sysid: int | None, tlog: Path | None,
              signing_key: bytes | None = None) -> VehicleLink:
    if backend == "mavsdk":
        if signing_key is not None:
            raise InputError("--signing-key-file: MAVSDK has no MAVLink signing API; sign with --backend pymavlink")
        from .mavsdk_link import MavsdkLink
        return MavsdkLink(url, sysid, tlog)
    if backend == "pymavlink":
        from .mavlink_link import MavlinkLink
        return MavlinkLink(url, sysid, tlog, signing_key)
    raise LinkError(f"backend {backend!r}: allowed mavsdk, pymavlink")


def parse_vehicle(spec: str) -> tuple[str, int | None]:
    """URL or URL#SYSID (several system ids on one link: repeat the URL with each id)."""
    url, _, sid = spec.partition("#")
    return url, int(sid) if sid else None


def start_homes(m: Mission) -> list[tuple[float, float, float]]:
    """Each vehicle's home (WGS84) at its start position of the mission, on the ground."""
    frame = FieldFrame(m.field.origin, m.field.heading_deg)
    out = []
    for x, y in m.fleet.start:
        lat, lon, alt = frame.to_geodetic(x, y, 0.0)
        out.append((float(lat), float(lon), float(alt)))
    return out


def demo_mission(n: int) -> Mission:
    """ifac2022, with start positions along the field edge for fleets other than 3."""
    over = {"fleet": {"start": [[5.0 + 2.5 * i, 0.5] for i in range(n)]}} if n != 3 else {}
    return load_mission(preset="ifac2022", overrides=over)


def _resume_point(out: Path, m: Mission | None, next_sortie: bool) -> tuple[Mission, dict]:
    """An interrupted flight's (or a finished sortie's) mission and its last saved state (t, J, sortie)."""
    if not (out / "psi" / "latest.npy").exists():
        raise LinkError(f"{out}: nothing to resume (no psi/latest.npy)")
    summary = out / "summary.json"
    if next_sortie and summary.exists() and json.loads(summary.read_text()).get("outcome") == "completed":
        raise LinkError(f"{out}: the mission completed: nothing to continue")
    return m or load_mission(path=out / "mission.toml"), json.loads((out / "psi" / "latest.json").read_text())


def _url_links(vehicles: list[str], backend: str, tlogs: Path, signing_key: bytes | None) -> list[VehicleLink]:
    links = []
    for i, spec in enumerate(vehicles):
        url, sid = parse_vehicle(spec)
        links.append(make_link(url, backend, sid, tlogs / f"vehicle_{i + 1}.tlog", signing_key))
    return links


def _log_tlogs(links: list[VehicleLink], tlogs: Path, rec: RunRecorder) -> None:
    """Which system id each link's tlog holds. Files stay named by link (vehicle_<order of --vehicle>):
    renaming them by system id could move one link's open file onto another's."""
    for i, ln in enumerate(links):
        src = tlogs / f"vehicle_{i + 1}.tlog"
        if src.exists():
            rec.event("tlog", file=str(src.relative_to(tlogs.parent)), url=ln.url, sysid=ln.state.sysid)


async def _judged(mgr: MissionManager, rec: RunRecorder) -> None:
    """The preflight gate; a refusal closes the run directory with its report."""
    try:
        await mgr.judge()
    except PreflightError as e:
        rec.close(completed=False, outcome="refused", preflight=e.report)
        raise


async def _run_with_signals(mgr: MissionManager, rec: RunRecorder, judged: bool = False) -> dict:
    """Fly, with SIGINT/SIGTERM turned into an abort (land everyone, keep the run)."""
    loop = asyncio.get_running_loop()
    try:
        loop.add_signal_handler(signal.SIGINT, mgr.abort, "SIGINT")
        loop.add_signal_handler(signal.SIGTERM, mgr.abort, "SIGTERM")
    except (NotImplementedError, RuntimeError):
        pass
    try:
        return await mgr.run(judged)
    except PreflightError as e:
        rec.close(completed=False, outcome="refused", preflight=e.report)
        raise
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.remove_signal_handler(sig)
            except (NotImplementedError, RuntimeError):
                pass


def plan_for_flight(sc: Scenario, fs: FlightConfig, px4: bool = True) -> Choice | None:
    """The plan before take-off, with PX4's response to the flight's setpoints (the emulator's, fitted to SIH),
    the flight's look-ahead and the safety filter it flies; lanes flown as missions (plan.execution) with
    PX4's own trajectory at its default parameters where every vehicle is a ``px4`` (ArduCopter's waypoint
    navigation does not stop at lane ends: its missions flew within 6 % of the offboard prediction)."""
    n = sc.mission.fleet.n
    as_missions = px4 and sc.mission.plan.execution == "mission"
    missions = defaults() if as_missions else None

    def response() -> OffboardResponse:
        r = OffboardResponse(n, fs.setpoint == "velocity", corrected=fs.velocity_correction)
        # the bridge inverts PX4's velocity loop on lanes it sends; lanes flown as missions are screened as
        # offboard lanes sent as they are, as the mission flights were measured with (README)
        r.on_lanes = not as_missions
        return r
    return sc.plan_flight(log.info, response, fs.lookahead, fs, missions)


@dataclass
class FlyRequest:
    """What a user asks of a flight: the fly command's options.

    ``vehicles``: URLs (``udpin://...``, ``URL#SYSID``). ``resume``: ``out`` is the run directory of an
    interrupted flight; its mission and its last psi (at most a second old) come back and the mission
    goes on from there. ``next_sortie`` (with resume): the vehicles are on the ground with fresh
    batteries and the run's next sortie takes off. ``plan_file``: a plan.json from ``fleet-bridge plan``,
    flown without planning again once it is found to be made for this mission. ``accept_risk``: risky
    autopilot settings warn instead of refusing (refused by default, as on the command line).
    ``set_params``: risky autopilot settings are written with the recommended values (preflight.settings)
    and read back before they are judged. ``signing_key``: MAVLink 2 signing on every link (pymavlink
    backend). ``console``: the operator's web view and status line.
    """

    mission: Mission | None
    vehicles: list[str]
    out: Path
    backend: str = "mavsdk"
    dry_run: bool = False
    settings: FlightConfig | None = None
    priority: str | Path | None = None
    resume: bool = False
    next_sortie: bool = False
    plan_file: Path | None = None
    accept_risk: bool = False
    set_params: bool = False
    signing_key: bytes | None = None
    broker: BrokerSettings | None = None
    console: OperatorOptions | None = None
    share: ShareConfig | None = None


def _shared(sc: Scenario, cfg: ShareConfig | None, out: Path, resume: bool) -> FieldShare | None:
    """This bridge's side of a shared field (None: not shared); a resumed run goes on as the same bridge from
    what it saved, and only shared."""
    from .share import FieldShare, broker_for

    saved = out / "share.npz"
    if cfg is None:
        if resume and saved.exists():
            raise InputError(f"{out} shared its field with other bridges: resume it with --share BROKER "
                             "--mission-id ID again, or it would cover their part of the field as if alone")
        return None
    m = sc.mission
    if m.plan.planner in ("survey", "crosshatch"):
        raise InputError(f"[share]: plan.planner = {m.plan.planner!r}: a lane plan is made for one bridge's "
                         "vehicles and would cover the others' lanes again; shared fields fly AACC "
                         "(plan.planner = \"aacc\" or \"auto\")")
    if m.importance.update != "exact":
        raise InputError("[share]: importance.update must be \"exact\": exposures from several bridges add only then")
    if resume and saved.exists():
        with np.load(saved) as d:
            bridge, base = str(d["bridge"]), d["exposed"].copy()
        share = FieldShare(cfg, broker_for(cfg), sc.state, sc.grid, bridge=bridge, base=base)
        share.restore(saved)
        return share
    return FieldShare(cfg, broker_for(cfg), sc.state, sc.grid)


async def fly(req: FlyRequest, links: list[VehicleLink] | None = None,
              on_manager: Callable[[MissionManager], None] | None = None) -> dict:
    """Connect, preflight and (unless dry_run) fly the mission; returns the summary or the preflight report.

    ``links``: ready links (the in-memory fleet) instead of the request's URLs. ``on_manager``: called with
    the manager before the preflight (tests and embedding programs).
    """
    m, vehicles, backend, dry_run, settings = req.mission, req.vehicles, req.backend, req.dry_run, req.settings
    resume, next_sortie, plan_file, broker = req.resume, req.next_sortie, req.plan_file, req.broker
    out = Path(req.out)
    latest = None
    if resume:
        m, latest = _resume_point(out, m, next_sortie)
    if m is None:
        raise LinkError("fly needs a mission (or resume=True with a run directory)")
    sc = scenario_for(m, req.priority)
    if latest is not None:
        sc.state.restore(np.load(out / "psi" / "latest.npy"))
    elif plan_file is not None:          # made before (fleet-bridge plan): checked, not planned again
        sc.plan = planfile.read(plan_file, sc, settings or sc.mission.flight)
        log.info("plan: %s (from %s, made for this mission)", sc.plan.label, plan_file)
    # else planned once the vehicles passed the preflight (a resumed flight goes on with AACC from its psi)
    m = sc.mission                       # a priority raster may carry the field frame
    share_cfg = req.share or m.share
    # a shared field flies AACC: a lane plan is one bridge's alone
    to_plan = latest is None and plan_file is None and not dry_run and share_cfg is None
    frame = FieldFrame(m.field.origin, m.field.heading_deg)
    tlogs = out / "tlogs"
    tlogs.mkdir(parents=True, exist_ok=True)
    links = _url_links(vehicles, backend, tlogs, req.signing_key) if links is None else links
    share = None if dry_run else _shared(sc, share_cfg, out, resume)
    rec = RunRecorder(out, sc, altitude=True, resume=resume)
    if share is not None:
        rec.before_latest = lambda: share.save(out / "share.npz")   # first: what psi holds is never merged twice
        rec.event("share", mission_id=share.id, bridge=share.bridge, epoch=share.epoch, broker=share.cfg.broker,
                  peers=sorted(share.peers), planner="aacc")
        share.start()
    for w in sc.warnings:
        log.warning("warning: %s", w)
        rec.event("warning", text=w)
    if latest is not None:
        rec.sortie = int(latest.get("sortie", 1)) + (1 if next_sortie else 0)
        rec.event("sortie_start" if next_sortie else "resume", t=latest["t"], J=sc.state.J, J_saved=latest["J"],
                  sortie=rec.sortie)
    pub = telemetry = None
    if broker is not None:
        from .mqtt import Publisher, Telemetry
        pub = Publisher(broker, m.name if share is None else f"{m.name}.{share.bridge}")   # a bridge's own topics
        pub.start()
        telemetry = Telemetry(pub)
    f = sc.field
    live = LiveState(m.name, (f.x0, f.x1, f.y0, f.y1), m.sensing.sigma)
    sinks = [live.event] + ([telemetry.event] if telemetry is not None else [])

    def on_event(r: dict) -> None:
        for sink in sinks:
            sink(r)
    rec.on_event = on_event
    try:
        async with OperatorConsole(req.console or OperatorOptions(status=False, verbose=True), live) as op:
            return await _connect_and_fly(sc, links, frame, rec, settings, telemetry, latest, on_manager,
                                          dry_run, tlogs, op, (req.accept_risk, req.set_params), next_sortie,
                                          to_plan, share)
    finally:
        await asyncio.gather(*(ln.close() for ln in links), return_exceptions=True)
        if not rec.closed:
            rec.close(completed=False, outcome="incomplete")
        if pub is not None:
            await pub.close()
        if share is not None:
            await share.close()


async def _connect_and_fly(sc: Scenario, links: list[VehicleLink], frame: FieldFrame, rec: RunRecorder,
                           settings: FlightConfig | None, telemetry: Telemetry | None, latest: dict | None,
                           on_manager: Callable[[MissionManager], None] | None, dry_run: bool, tlogs: Path,
                           op: OperatorConsole, risk: tuple[bool, bool], next_sortie: bool, to_plan: bool,
                           share: FieldShare | None = None) -> dict:
    await asyncio.gather(*(ln.connect() for ln in links))
    _log_tlogs(links, tlogs, rec)
    outlets = Outlets(telemetry=telemetry, live=op.live, accept_risk=risk[0], set_params=risk[1], share=share)
    if latest is not None:     # a new sortie starts on the ground; a resumed flight may find its vehicles aloft
        outlets = dataclasses.replace(outlets, resuming=not next_sortie, t_offset=float(latest["t"]),
                                      sortie=rec.sortie)
    mgr = MissionManager(sc, links, frame, rec, settings, outlets)
    op.attach(mgr)
    if on_manager:
        on_manager(mgr)
    if dry_run:
        rep = await mgr.preflight()
        ok = all(r["ok"] for r in rep)
        rec.close(completed=False, outcome="dry_run" if ok else "refused", dry_run=True, preflight_ok=ok)
        return {"preflight": rep}
    if to_plan:     # the gate first, so that a refusal costs seconds; then the plan, the links kept alive
        await _judged(mgr, rec)
        # the flight's own settings: its braking as the preflight found the vehicles' autopilots
        plan = functools.partial(plan_for_flight, sc, mgr.s, all(mb.st.family is PX4 for mb in mgr.fleet))
        # beside vehicles in the loop's own time the plan is computed in it: no time passes for them meanwhile
        choice = plan() if any(ln.in_loop_time for ln in links) else await asyncio.to_thread(plan)
        if choice is not None:
            log.info("%s", choice.describe(sc.mission.plan.target))
            rec.planned(choice)
    s = await _run_with_signals(mgr, rec, judged=to_plan)
    op.live.finished = s.get("outcome", "ended")
    return s


async def demo(n: int, out: Path, backend: str = "mavsdk", base_port: int = 14540,
               speed_factor: float = DEMO_SPEED_FACTOR, mission: Mission | None = None,
               settings: FlightConfig | None = None, fleet_options: dict | None = None,
               on_fleet: Callable[[Any], None] | None = None,
               on_manager: Callable[[MissionManager], None] | None = None, broker: BrokerSettings | None = None,
               console: OperatorOptions | None = None, share: ShareConfig | None = None) -> dict:
    """N emulated vehicles at the mission's start positions, flown through real MAVLink.

    The vehicles run in a process of their own, as autopilots do, unless ``on_fleet`` wants the fleet object
    here (tests that inject faults). ``backend = "memory"``: the in-memory fleet and links instead (no
    sockets; the event loop's time).
    """
    from sim.emulator import EmulatedFleet
    from sim.emulator_process import EmulatorProcess

    m = mission or demo_mission(n)
    opts = {"homes": start_homes(m), **(fleet_options or {})}
    if backend == "memory":
        from .memory_link import MemoryFleet

        async with MemoryFleet(**opts) as mem:
            if on_fleet:
                on_fleet(mem)
            return await fly(FlyRequest(m, [], out, backend, settings=settings, broker=broker, console=console,
                                        accept_risk=True), links=list(mem.links()), on_manager=on_manager)
    kind = EmulatedFleet if on_fleet else EmulatorProcess
    async with kind(len(opts["homes"]), base_port=base_port, speed_factor=speed_factor, **opts) as fleet:
        if on_fleet:
            on_fleet(fleet)
        urls = [f"udpin://0.0.0.0:{base_port + i}" for i in range(fleet.n)]
        return await fly(FlyRequest(m, urls, out, backend, settings=settings, broker=broker, console=console,
                                    accept_risk=True, share=share), on_manager=on_manager)


async def demo_px4(n: int, out: Path, package: str | Path, backend: str = "mavsdk", mission: Mission | None = None,
                   settings: FlightConfig | None = None, on_manager: Callable[[MissionManager], None] | None = None,
                   broker: BrokerSettings | None = None, console: OperatorOptions | None = None) -> dict:
    """The demo mission flown by N real PX4 SITL (SIH) instances started from ``package``, in real time."""
    from .px4_sitl import Px4Fleet, api_url

    m = mission or demo_mission(n)
    with Px4Fleet(package, start_homes(m), Path(out) / "px4"):
        return await fly(FlyRequest(m, [api_url(i) for i in range(m.fleet.n)], out, backend, settings=settings,
                                    broker=broker, console=console, accept_risk=True), on_manager=on_manager)


async def demo_ardupilot(n: int, out: Path, package: str | Path, speedup: float = 2.0, mission: Mission | None = None,
                         settings: FlightConfig | None = None, broker: BrokerSettings | None = None,
                         console: OperatorOptions | None = None) -> dict:
    """The demo mission flown by N real ArduCopter SITL instances started from ``package`` (pymavlink: MAVSDK's
    ArduPilot support is partial), at ``speedup`` once their EKFs are ready."""
    from .ardupilot_sitl import ArduCopterFleet
    from .px4_sitl import api_url

    m = mission or demo_mission(n)
    with ArduCopterFleet(package, start_homes(m), Path(out) / "ardupilot", speedup=speedup):
        return await fly(FlyRequest(m, [api_url(i) for i in range(m.fleet.n)], out, "pymavlink", settings=settings,
                                    broker=broker, console=console, accept_risk=True))
