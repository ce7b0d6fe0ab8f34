"""Mission files (TOML or YAML) validated into typed models; presets are data files.

A bad value is reported with its dotted key, the value given and what is
allowed, e.g. ``controller.sigma = -1: Input should be greater than 0``.
Unknown keys are errors too, so a typo never silently falls back to a default.
"""
from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import tomli_w
import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from .coverage.grid import Box
from .errors import FleetBridgeError

Pair = tuple[float, float]


def _auto_or_nonnegative(v: Any) -> Any:
    if v != "auto" and v < 0:
        raise ValueError("must be >= 0 or 'auto'")
    return v


AutoOrNonNegative = Annotated[float | Literal["auto"], AfterValidator(_auto_or_nonnegative)]


class MissionError(FleetBridgeError, ValueError):
    """A mission file or value that cannot be used; the message names the key."""


class _Model(BaseModel):
    # every number finite: nan and inf are refused in every numeric field (gamma, u_max, duration, origin, ...)
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


class FieldConfig(_Model):
    """Target field in the field frame (origin at a field corner, x across rows, y along rows)."""

    x: Pair = (0.0, 60.0)
    y: Pair = (0.0, 97.5)
    flight_margin: AutoOrNonNegative = "auto"
    flight_box: tuple[float, float, float, float] | None = None    # [x0, x1, y0, y1]: overrides the margin
    origin: tuple[float, float, float] = (44.590556, 7.491667, 0.0)
    heading_deg: float = Field(0.0, ge=-360, le=360)

    @property
    def box(self) -> Box:
        """The field's rectangle in the field frame."""
        return Box(self.x[0], self.x[1], self.y[0], self.y[1])

    @field_validator("x", "y")
    @classmethod
    def _ordered(cls, v: Pair) -> Pair:
        if not v[1] > v[0]:
            raise ValueError(f"needs [min, max] with max > min, got {list(v)}")
        return v

    @field_validator("flight_box")
    @classmethod
    def _box(cls, v: Any) -> Any:
        if v is not None and not (v[1] > v[0] and v[3] > v[2] and all(math.isfinite(x) for x in v)):
            raise ValueError(f"needs [x0, x1, y0, y1] with x1 > x0 and y1 > y0, got {list(v)}")
        return v



class FleetConfig(_Model):
    start: list[Pair] = Field(min_length=1)
    z_c: float = Field(10.0, gt=0)
    u_max: float = Field(5.0, gt=0)
    battery_minutes: float | None = Field(None, gt=0)   # flight time of a full battery (None: the autopilot's estimate)

    @property
    def n(self) -> int:
        return len(self.start)


class SensingConfig(_Model):
    sigma: float = Field(1.0, gt=0)
    delta: float = Field(5.0, gt=0)


class ControllerConfig(_Model):

    gamma: AutoOrNonNegative = "auto"         # the product's rule; the ifac2022 preset keeps the paper's 5000
    auto_gamma_factor: float = Field(2.0, gt=0)
    eps: float = Field(1e-4, gt=0)
    slack_weight: float = Field(1.0, gt=0)
    a: float = Field(5.0, gt=0)
    box_gain: float = Field(5.0, gt=0)
    collision_gain: float = Field(5.0, gt=0)
    d_ca: float = Field(0.5, ge=0)
    # m/s2 the vehicles can brake at: no pair closes faster than it can stop before d_ca (None: at once,
    # single integrators as the paper's); a flight sets flight.brake_decel
    brake_decel: float | None = Field(None, gt=0)
    brake_delay: float = Field(0.0, ge=0)     # s a vehicle runs on before it brakes (with brake_decel)
    nominal: Literal["zero", "centroid"] = "zero"
    nominal_max: float = Field(5.0, gt=0)
    nominal_weight: float = Field(1.0, gt=0)
    polygon_sides: int = Field(16, ge=16, le=256)
    speed_limit: Literal["polygon", "clip"] = "polygon"   # |u| <= u_max in the QP, or the QP unbounded and
    #                                                      u scaled to u_max after it (the authors' code)
    max_neighbours: int = Field(8, ge=1, le=64)


class VirtualFieldConfig(_Model):
    ground_cell: float = Field(0.3, gt=0)
    azimuth_bins: int = Field(60, ge=1, le=3600)
    elevation_bins: int = Field(5, ge=1, le=900)
    elevation_step_deg: float = Field(6.0, gt=0, le=90)
    elevation_top_deg: float = Field(90.0, gt=0, le=90)
    target_z: float = 0.0

    @model_validator(mode="after")
    def _above_horizon(self) -> VirtualFieldConfig:
        if self.elevation_top_deg - self.elevation_bins * self.elevation_step_deg < -1e-9:
            raise ValueError(
                f"elevation_bins * elevation_step_deg = {self.elevation_bins * self.elevation_step_deg} "
                f"must not exceed elevation_top_deg = {self.elevation_top_deg} (bins below the horizon)")
        return self


class GridConfig(_Model):
    cell: Pair = (0.75, 0.77)

    @field_validator("cell")
    @classmethod
    def _positive(cls, v: Pair) -> Pair:
        if min(v) <= 0:
            raise ValueError(f"cell sizes must be > 0, got {list(v)}")
        return v


class Psi0Config(_Model):
    """A ready psi0 grid: .npy indexed [ix, iy], with its first and last cell centres."""

    path: str
    x: Pair
    y: Pair
    cell: Pair


class ImportanceConfig(_Model):
    source: Literal["synthetic", "raster", "psi0"] = "synthetic"
    raster: str | None = None
    raster_cell: float | None = Field(None, gt=0)
    scale_max: float | None = Field(255.0, gt=0)
    psi0: Psi0Config | None = None
    update: Literal["exact", "euler"] = "exact"
    seed: int = 0

    @model_validator(mode="after")
    def _source_given(self) -> ImportanceConfig:
        if self.source == "raster" and not self.raster:
            raise ValueError("source = 'raster' needs importance.raster (a GeoTIFF, .npy or PNG)")
        if self.source == "psi0" and self.psi0 is None:
            raise ValueError("source = 'psi0' needs an [importance.psi0] table (path, x, y, cell)")
        return self


class RunConfig(_Model):
    dt: float = Field(0.05, gt=0, le=1.0)
    duration: float = Field(240.0, gt=0)
    snapshot_every: float = Field(5.0, gt=0)
    end_fraction: float = Field(0.0, ge=0, lt=1)
    velocity_lag: float = Field(0.0, ge=0)


class FlightConfig(_Model):
    """How a flight through real (or emulated) autopilots is run: end, margins, timeouts, failsafes."""

    end_fraction: float = Field(0.05, ge=0, lt=1)        # end when J <= this fraction of J0
    time_limit: float | None = Field(None, gt=0)          # s of vehicle time in the coverage loop; None: run.duration
    on_end: Literal["land", "return"] = "land"
    battery_min: float = Field(0.5, ge=0, le=1)          # preflight
    battery_home: float = Field(0.2, ge=0, le=1)         # in flight: below this a vehicle goes home
    silent_after: float = Field(1.5, gt=0)               # s without positions: the vehicle leaves the partition
    own_stall_s: float = Field(0.9, gt=0)               # s between ticks that count as the bridge's own stall
    climb_tolerance: float = Field(0.5, gt=0)            # m around z_c
    # velocity: velocity only, the altitude by the loop below on the local height; trajectory: position (z at
    # z_c) with the QP's velocity fed forward, the autopilot's position loop holding z and closing the lag.
    # velocity is the default by measurement on PX4 SIH (README: the orchard 254 against 263 s to 10 % of J0)
    setpoint: Literal["trajectory", "velocity"] = "velocity"
    # off a plan's lanes too (on them they always are), velocity setpoints through the autopilot's velocity loop
    # inverted where it falls short (PX4: fleet_bridge.steering): the vehicle flies the filtered velocity and
    # stops where the filter brakes it. Off by default until what it brings is solved (README): 0.6-0.7 m past
    # the flight box at 5 m/s, one flight of a silent vehicle's obstacle entered 1.02 m (0.2 m in others; 0.9 m
    # without), and with it on for the whole test suite an emulated end-to-end flight came to 0.23 m on a
    # loaded machine (session 26)
    velocity_correction: bool = False
    leash: float = Field(1.0, gt=0)                      # m a trajectory reference may lead the vehicle's position
    z_gain: float = Field(1.0, gt=0)                     # 1/s, the velocity mode's vertical loop on the height
    vz_max: float = Field(1.0, gt=0)                     # m/s
    tick_budget: float = Field(0.25, gt=0)               # s of compute per tick before it counts as an overrun
    collision_margin: float = Field(0.5, ge=0)           # m added to d_ca: real vehicles lag their setpoints ...
    brake_decel: float = Field(3.0, gt=0)                # m/s2 ... and brake at most this hard (PX4's MPC_ACC_HOR)
    brake_delay: float = Field(0.0, ge=0)                # s ... after running on this long (the preflight may
                                                         # raise both from the autopilots' own limits)
    obstacle_drift: float = Field(0.5, ge=0)             # m/s a silent vehicle's clearance grows by (its drift) ...
    obstacle_radius_max: float = Field(10.0, gt=0)       # ... up to this many metres
    lookahead: float = Field(0.3, ge=0)                  # s: ... so the controller steers on p + v * lookahead
    takeoff_timeout: float = Field(60.0, gt=0)           # s
    preflight_wait: float = Field(15.0, ge=0)            # s for every vehicle's telemetry before the gate judges
    land_timeout: float = Field(120.0, gt=0)             # s
    fence: bool = True                                   # upload the flight box as the autopilots' own geofence ...
    fence_margin: float = Field(5.0, ge=0)               # ... this many metres outside it (PX4 runs 6 m on at 4.4 m/s)


class MqttConfig(_Model):
    """Live telemetry broker (off unless given here or with --broker)."""

    broker: str
    username: str | None = None
    password_file: str | None = None    # the password itself never sits in a mission (it is copied into runs)
    tls: bool = False
    ca_file: str | None = None


class ShareConfig(_Model):
    """One field flown by several bridges (fly --share): the broker they exchange positions and coverage on."""

    broker: str
    mission_id: str                     # bridges flying the same id share the field
    bridge: str | None = None           # this bridge's name (a topic level); default: host and process id
    username: str | None = None
    password_file: str | None = None    # as [mqtt]: the password never sits in a mission
    tls: bool = False
    ca_file: str | None = None
    exposure_hz: float = Field(5.0, gt=0, le=50)     # exposure deltas per second (positions go every tick)
    snapshot_s: float = Field(2.0, gt=0)             # s between retained snapshots of the whole exposure
    peer_silent_s: float = Field(1.5, gt=0)          # s without a peer's report: its vehicles are lost to us


class CameraConfig(_Model):
    """The camera the drones carry: what a photo sees (coverage quality) and how often one is taken."""

    hfov_deg: float = Field(73.7, gt=0, lt=180)     # across the track
    vfov_deg: float = Field(53.1, gt=0, lt=180)     # along the track
    resolution: tuple[int, int] = (4000, 3000)       # [w, h] px
    pitch_deg: float = Field(0.0, ge=0, le=80)      # gimbal tilt from nadir, forwards
    interval_s: float | None = Field(None, gt=0)
    distance_m: float | None = Field(None, gt=0)    # when set, triggers by distance (interval_s is ignored)

    @model_validator(mode="after")
    def _one_trigger(self) -> CameraConfig:
        if self.interval_s is None and self.distance_m is None:
            raise ValueError("give camera.interval_s or camera.distance_m")
        if min(self.resolution) < 1:
            raise ValueError(f"camera.resolution {list(self.resolution)}: two positive pixel counts")
        return self


class PlanConfig(_Model):
    """How the flight is planned before take-off (mission/plans/planner.py)."""

    planner: Literal["auto", "aacc", "survey", "crosshatch"] = "auto"   # auto: the fastest of AACC and lane
    #                                              plans, by simulation; aacc: the controller alone; or a survey
    spacing: float | None = Field(None, gt=0)      # a survey's lane spacing, m (default 2 sigma)
    target: float = Field(0.1, gt=0, lt=1)         # ... to J <= target * J0
    exact: int = Field(2, ge=1, le=50)             # lane plans flown exactly after the screening
    execution: Literal["offboard", "mission"] = "offboard"   # a flight's lane plan: the bridge's setpoints, or
    #                                              each vehicle's lanes uploaded as a mission its autopilot flies


class Mission(_Model):
    name: str = "mission"
    field: FieldConfig = FieldConfig()
    fleet: FleetConfig
    sensing: SensingConfig = SensingConfig()
    controller: ControllerConfig = ControllerConfig()
    plan: PlanConfig = PlanConfig()
    virtual_field: VirtualFieldConfig = VirtualFieldConfig()
    grid: GridConfig = GridConfig()
    importance: ImportanceConfig = ImportanceConfig()
    run: RunConfig = RunConfig()
    flight: FlightConfig = FlightConfig()
    mqtt: MqttConfig | None = None
    share: ShareConfig | None = None
    camera: CameraConfig | None = None      # photos and their coverage quality when set

    @model_validator(mode="after")
    def _consistent(self) -> Mission:
        dt = self.run.dt
        # Discrete-time forward invariance of the box and collision barriers at the tick rate.
        if self.controller.box_gain * dt > 1:
            raise ValueError(f"controller.box_gain * run.dt = {self.controller.box_gain * dt:g} must be <= 1")
        if 2 * self.controller.collision_gain * dt > 1:
            raise ValueError(
                f"2 * controller.collision_gain * run.dt = {2 * self.controller.collision_gain * dt:g} must be <= 1")
        if self.virtual_field.target_z >= self.fleet.z_c:
            raise ValueError("virtual_field.target_z must lie below fleet.z_c")
        return self

    @property
    def flight_margin(self) -> float:
        """Margin around the field the drones may use; 'auto' = the viewpoint reach."""
        if self.field.flight_margin != "auto":
            return float(self.field.flight_margin)
        vf = self.virtual_field
        lowest = math.radians(vf.elevation_top_deg - (vf.elevation_bins - 0.5) * vf.elevation_step_deg)
        return (self.fleet.z_c - vf.target_z) / math.tan(lowest)


def _format(err: ValidationError, source: str) -> str:
    lines = [f"{source}: {err.error_count()} bad value(s)"]
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"]) or "(mission)"
        given = e.get("input")
        if isinstance(given, dict):
            given = "{...}"
        lines.append(f"  {key} = {given!r}: {e['msg']}")
    return "\n".join(lines)


def parse_mission(data: dict, source: str = "mission") -> Mission:
    try:
        return Mission.model_validate(data)
    except ValidationError as err:
        raise MissionError(_format(err, source)) from None


MAX_MISSION_BYTES = 1 << 20     # a mission file is a page of settings, not data


class _NoAliasLoader(yaml.SafeLoader):
    """YAML without anchors and aliases: a mission needs none, and they make "billion laughs" files possible."""

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            raise yaml.YAMLError(f"aliases (*name) are not allowed in mission files, {self.peek_event().start_mark}")
        return super().compose_node(parent, index)


def read_mission_file(path: str | Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise MissionError(f"{path}: mission file not found")
    if path.stat().st_size > MAX_MISSION_BYTES:
        raise MissionError(f"{path}: {path.stat().st_size} bytes; a mission file is at most {MAX_MISSION_BYTES}")
    try:
        text = path.read_text()
    except UnicodeDecodeError:
        raise MissionError(f"{path}: not a text file") from None
    try:
        if path.suffix.lower() == ".toml":
            return tomllib.loads(text)
        if path.suffix.lower() in (".yaml", ".yml"):
            data = yaml.load(text, Loader=_NoAliasLoader)
            if not isinstance(data, dict):
                raise MissionError(f"{path}: expected a mapping at the top level")
            return data
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as err:
        raise MissionError(f"{path}: not valid {path.suffix[1:].upper()}: {err}") from None
    raise MissionError(f"{path}: mission files are .toml, .yaml or .yml")


def preset_names() -> list[str]:
    return sorted(p.name[:-5] for p in resources.files("mission.presets").iterdir() if p.name.endswith(".toml"))


def load_preset(name: str) -> dict:
    res = resources.files("mission.presets").joinpath(f"{name}.toml")
    if not res.is_file():
        raise MissionError(f"preset {name!r} not found; available: {', '.join(preset_names())}")
    data = tomllib.loads(res.read_text())
    base = data.pop("preset", None)          # a preset may extend another
    return merge(load_preset(base), data) if base else data


def merge(base: dict, override: dict) -> dict:
    """Deep-merge ``override`` into ``base`` (mission files may extend a preset)."""
    out = dict(base)
    for k, v in override.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_mission(path: str | Path | None = None, preset: str | None = None,
                 overrides: dict | None = None) -> Mission:
    """A mission from a file (which may name ``preset = "..."`` to extend) or a preset."""
    data: dict = {}
    source = f"preset {preset}" if preset else "mission"
    if preset:
        data = load_preset(preset)
    if path:
        own = read_mission_file(path)
        base = own.pop("preset", None)
        data = merge(load_preset(base) if base else data, own)
        source = str(path)
    if overrides:
        data = merge(data, overrides)
    if not data:
        data = load_preset("ifac2022")
    data.pop("preset", None)
    return parse_mission(data, source)


def dump_mission(m: Mission) -> str:
    return tomli_w.dumps(m.model_dump(mode="json", exclude_none=True))
