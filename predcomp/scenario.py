"""Scenario files: one TOML file per experiment condition, validated into frozen objects.

`load_scenario` reads a file with `tomllib`, checks every key (type, range, unknown
keys with a "did you mean" hint), resolves the net path (relative to the file, then
to the repository) and the ego's vehicle (a preset, or a vehicle file read by
`predcomp.vehicle.vehicle_file`, its problems reported as the scenario's), and checks the ego's
route against the built SUMO net — all before SUMO starts. Every problem of every file is collected and raised together as
one `ScenarioError`, one line each: ``"scenarios/x.toml: ego.speed_mps: must be > 0,
got -3"``. The file format is documented in README.md ("Scenario files").
"""

from __future__ import annotations

import copy
import json
import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from predcomp.control.compensator import (
    DEFAULT_INJECTION_GAIN,
    DEFAULT_LIMIT_RAD,
    ESTIMATE_FLOOR_SCALE,
    CompensatorSpec,
)
from predcomp.control.mpc import MpcConfig
from predcomp.control.qp import QP_SOLVERS
from predcomp.control.settings import NO_SETTINGS, ControllerSettings, default_settings, load_settings
from predcomp.errors import ScenarioError, UsageError
from predcomp.tomlcheck import REQUIRED as _REQUIRED
from predcomp.tomlcheck import Table, candidate_paths, did_you_mean, read_toml_file
from predcomp.vehicle.bicycle import ModelMismatch
from predcomp.vehicle.vehicle_file import resolve_vehicle
from predcomp.vehicle.vehicles import DEFAULT_PRESET, VehicleParams, preset

ROAD_TYPES = (
    "motorway_straight", "motorway_curve", "rural_sbend", "motorway_onramp",
    "exit_loop_ramp", "constant_radius", "other",
)
MANEUVERS = ("lane_centre", "lane_change", "double_lane_change")
# Peak road friction per surface; typical values (Wong, Theory of Ground Vehicles,
# 4th ed., Table 1.4: dry asphalt 0.8-0.9, wet 0.5-0.7, snow 0.2, ice 0.1), with dry
# set to the Magic Formula's customary D = 1.0.
SURFACE_MU = {"dry": 1.0, "wet": 0.7, "snow": 0.3, "ice": 0.1}
FEATURE_SETS = ("paper", "invariant")
COMPENSATORS = ("p", "pid", "model")
TRAFFIC_CONTEXTS = ("none", "density", "events")
EVENT_KINDS = ("lead_brake", "cut_in")
EVENT_AFTER = ("hold", "resume")
#: ``[reference] gap_acceptance`` of a scripted manoeuvre in traffic.
GAP_ACCEPTANCE = ("wait", "forced")
# Keys of [[traffic.events]] that only one kind uses.
_EVENT_ONLY_KEYS = {"decel_mps2": "lead_brake", "after": "lead_brake", "side": "cut_in",
                    "speed_delta_mps": "cut_in"}
MPC_MODELS = ("lag", "paper")
MPC_FRAMES = ("path", "global")
DISCRETISATIONS = ("euler", "zoh")
DLC_FINAL_OFFSET_M = -1.65
_HALF_CAR_WIDTH_M = 1.0  # generous: the widest preset plus a margin (wider custom vehicles: their own)
_NAME_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclass(frozen=True)
class EgoSpec:
    """The ego: a new vehicle on ``route``, or (plugin mode) ``take_over`` an existing one.

    ``vehicle`` is what the file named, for records: a preset name, or the absolute path
    of a vehicle file; ``vehicle_params`` is that vehicle, resolved when the scenario was
    loaded (what the plant drives and the MPC's model is derived from).
    """

    vehicle: str
    vehicle_params: VehicleParams
    speed_mps: float
    route: tuple[str, ...]
    start_lane: int
    start_pos_m: float
    take_over: str | None = None
    overtake: bool = False

    @property
    def vehicle_file(self) -> Path | None:
        """The vehicle file the ego's parameters come from (None: a preset)."""
        path = Path(self.vehicle)
        return path if path.is_absolute() else None


@dataclass(frozen=True)
class ReferenceSpec:
    """Reference manoeuvre; distances are arc length from the ego's start position."""

    maneuver: str
    start_s_m: float
    length_m: float
    direction: str
    amplitude_scale: float
    station_x_m: float | None
    # in traffic: "wait" postpones the manoeuvre until the gaps of the lane it enters are
    # safe (predcomp.sim.tactics.entry_gaps_ok); "forced" goes ahead (conflicts are recorded)
    gap_acceptance: str = "wait"
    # start the manoeuvre when the time to collision with the leader drops to this, s
    # (an evasive manoeuvre), instead of at start_s_m; None: at start_s_m
    trigger_ttc_s: float | None = None


@dataclass(frozen=True)
class EstimatorSpec:
    """The learned estimator a compensated controller uses (the controller name picks
    its kind; `predcomp train` chooses its size)."""

    model_file: Path | None
    #: the feature set the scenario asks for; None: the model's own
    features: str | None


@dataclass(frozen=True)
class TrafficEvent:
    """One scripted traffic event (see predcomp.sim.events for what each kind does).

    ``duration_s`` is the braking time (lead_brake) or the lateral manoeuvre time
    (cut_in); ``decel_mps2`` and ``after`` apply to lead_brake, ``side`` and
    ``speed_delta_mps`` to cut_in.
    """

    kind: str
    onset_s: float
    gap_m: float
    decel_mps2: float
    duration_s: float
    side: str
    speed_delta_mps: float = 3.0
    after: str = "hold"


@dataclass(frozen=True)
class TrafficSpec:
    """``flow_speed_ratio``: the background flow's mean desired speed in the ego's lane
    over the ego's cruise speed (None: the lane limits; see predcomp.sim.demand.FlowSpeeds)."""

    context: str
    density_vphpl: float
    events: tuple[TrafficEvent, ...]
    flow_speed_ratio: float | None = None


@dataclass(frozen=True)
class SumoSpec:
    lateral_resolution_m: float | None  # None: sublane model off


@dataclass(frozen=True)
class Scenario:
    """A validated experiment condition (SI units, paths absolute)."""

    source: Path
    name: str
    description: str
    road_type: str
    net_file: Path
    sumocfg: Path | None
    duration_s: float
    control_period_s: float
    seed: int
    mu: float
    ego: EgoSpec
    reference: ReferenceSpec
    mpc: MpcConfig
    mismatch: ModelMismatch
    estimator: EstimatorSpec
    compensator: CompensatorSpec
    traffic: TrafficSpec
    sumo: SumoSpec = field(default_factory=lambda: SumoSpec(0.5))
    # [sweep]: (dotted key, values) pairs a batch expands into runs (predcomp.experiments.batch)
    sweep: tuple[tuple[str, tuple], ...] = ()
    # the controller settings file in force (`predcomp.control.settings`; None: the built-in
    # defaults) and the dotted [mpc] / [compensator] keys the file sets itself, which win over it
    settings: ControllerSettings | None = None
    explicit: frozenset[str] = frozenset()

    @property
    def steps(self) -> int:
        """Number of control steps in the run."""
        return round(self.duration_s / self.control_period_s)


def _resolve_file(raw: str, source: Path) -> tuple[Path | None, list[Path]]:
    """Find ``raw`` relative to the scenario file, then to the repository root."""
    path = Path(raw)
    if path.is_absolute():
        return (path if path.is_file() else None), [path]
    tried = candidate_paths(path, source.parent)
    for candidate in tried:
        if candidate.is_file():
            return candidate.resolve(), tried
    return None, tried


def _not_found(tried: list[Path]) -> str:
    """The problem text for a file `_resolve_file` did not find (a folder is named as one)."""
    folders = [p for p in tried if p.is_dir()]
    if folders:
        return f"is a directory, expected a file: {folders[0]}"
    return "file not found; tried " + ", ".join(str(p) for p in tried)


def read_sumocfg(path: Path) -> tuple[Path | None, tuple[Path, ...]]:
    """Net file and route files named by a SUMO configuration (paths resolved).

    Raises
    ------
    ValueError
        If the file is not a readable SUMO configuration.
    """
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise ValueError(f"not a readable SUMO configuration: {exc}") from None

    def values(option: str) -> list[Path]:
        found = root.find(f".//{option}")
        raw = found.get("value", "") if found is not None else ""
        return [(path.parent / p.strip()).resolve() for p in raw.split(",") if p.strip()]

    nets = values("net-file")
    return (nets[0] if nets else None), tuple(values("route-files"))


def _defines_vehicle(route_files: tuple[Path, ...], vehicle_id: str) -> bool:
    """True if a vehicle/trip of that id, or a flow whose instances it names, is defined."""
    for file in route_files:
        try:
            root = ET.parse(file).getroot()
        except (ET.ParseError, OSError):
            continue
        for el in root.iter():
            if el.tag in ("vehicle", "trip") and el.get("id") == vehicle_id:
                return True
            if el.tag == "flow" and vehicle_id.startswith(f"{el.get('id')}."):
                return True
    return False


def _read_reference(t: Table) -> ReferenceSpec:
    maneuver = t.choice("maneuver", MANEUVERS, "lane_centre")
    spec = ReferenceSpec(
        maneuver=maneuver,
        start_s_m=t.number("start_s_m", 50.0, ge=0.0),
        length_m=t.number("length_m", 80.0, gt=0.0),
        direction=t.choice("direction", ("left", "right"), "left"),
        amplitude_scale=t.number("amplitude_scale", 1.0, gt=0.0, le=2.0),
        station_x_m=t.number("station_x_m", 80.0 if maneuver == "double_lane_change" else None,
                             gt=0.0, optional=True),
        gap_acceptance=t.choice("gap_acceptance", GAP_ACCEPTANCE, "wait"),
        trigger_ttc_s=t.number("trigger_ttc_s", None, gt=0.0, le=10.0, optional=True),
    )
    if spec.trigger_ttc_s is not None and maneuver == "lane_centre":
        t.problem("needs a lane_change or double_lane_change manoeuvre to trigger", "trigger_ttc_s")
    if maneuver == "lane_change" and spec.length_m < 20.0:
        t.problem(f"a lane change shorter than 20 m is not drivable, got {spec.length_m:g}", "length_m")
    t.finish()
    return spec


#: ``[mpc] envelope_limit``: a slip angle (``envelope_slip_deg``) or the
#: linear tyre's ``μ F_z / C`` of the MPC's own model (`predcomp.control.mpc.MpcConfig`).
ENVELOPE_LIMITS = ("slip_angle", "linear_tyre")


def _read_mpc(t: Table, control_period_s: float, road_mu: float = 1.0) -> tuple[MpcConfig | None, ModelMismatch]:
    """The [mpc] table; defaults are `MpcConfig`'s own, so they live in one place
    (except ``friction_mu``, the envelope's friction: the road's by default)."""
    d = MpcConfig()
    m = t.table("mismatch")
    mismatch = ModelMismatch(
        cg_shift_m=m.number("cg_shift_m", 0.0, gt=-1.5, lt=1.5),
        cornering_stiffness_scale=m.number("cornering_stiffness_scale", 1.0, gt=0.0, le=5.0),
        mass_scale=m.number("mass_scale", 1.0, gt=0.0, le=5.0),
        yaw_inertia_scale=m.number("yaw_inertia_scale", 1.0, gt=0.0, le=5.0),
    )
    m.finish()
    before = len(t.problems)
    fields = dict(
        horizon_steps=t.integer("horizon_steps", d.horizon_steps, ge=2, le=200),
        control_horizon_steps=t.integer("control_horizon_steps", d.control_horizon_steps, ge=1, le=200),
        model=t.choice("model", MPC_MODELS, d.model),
        frame=t.choice("frame", MPC_FRAMES, d.frame),
        discretisation=t.choice("discretisation", DISCRETISATIONS, d.discretisation),
        q_lateral=t.number("q_lateral", d.q_lateral, ge=0.0),
        q_heading=t.number("q_heading", d.q_heading, ge=0.0),
        r_steer_rate=t.number("r_steer_rate", d.r_steer_rate, gt=0.0),
        steer_max_rad=math.radians(t.number("steer_max_deg", math.degrees(d.steer_max_rad),
                                            gt=0.0, lt=90.0)),
        steer_rate_max_radps=math.radians(t.number(
            "steer_rate_max_degps", math.degrees(d.steer_rate_max_radps), gt=0.0, le=2000.0)),
        slip_envelope=t.boolean("slip_envelope", d.slip_envelope),
        friction_mu=t.number("friction_mu", road_mu, gt=0.0, le=1.5),
        envelope_slip_deg=t.number("envelope_slip_deg", d.envelope_slip_deg, gt=0.0, lt=30.0),
        qp_solver=t.choice("qp_solver", QP_SOLVERS, d.qp_solver),
    )
    if t.choice("envelope_limit", ENVELOPE_LIMITS, "slip_angle") == "linear_tyre":
        fields["envelope_slip_deg"] = None
    nc, np_ = fields["control_horizon_steps"], fields["horizon_steps"]
    if nc > np_ > 0:
        t.problem(f"must be <= horizon_steps ({np_}), got {nc}", "control_horizon_steps")
    t.finish()
    if len(t.problems) > before or not math.isfinite(control_period_s):
        return None, mismatch
    return MpcConfig(dt_s=control_period_s, **fields), mismatch


def _read_estimator(t: Table, source: Path) -> EstimatorSpec:
    raw_file = t.string("model_file", None, optional=True)
    # no default: a model (model_file or --model) is fed the features it was trained on,
    # and a feature set given here must match it (the same check for both)
    features = t.string("features", None, optional=True)
    if features is not None and features not in FEATURE_SETS:
        features = t.choice("features", FEATURE_SETS) or None  # says what is allowed
    model_file = None
    if raw_file:
        model_file = (source.parent / raw_file).resolve()
        if model_file.is_dir():
            t.problem(f"is a directory, expected a model file: {model_file}", "model_file")
        elif not model_file.is_file():
            t.problem(f"file not found: {model_file}", "model_file")
        else:
            # the model must be readable and of the feature set the scenario feeds it,
            # here rather than when the first compensated run starts
            from predcomp.learning.estimators import load_model

            try:
                load_model(model_file, features)
            except UsageError as exc:
                t.problem(str(exc).replace(f"{model_file}: ", "", 1), "model_file")
    spec = EstimatorSpec(model_file=model_file, features=features)
    t.finish()
    return spec


def _read_compensator(t: Table) -> CompensatorSpec:
    spec = CompensatorSpec(
        kind=t.choice("kind", COMPENSATORS, "p"),
        kp=t.number("kp", None, optional=True),
        ki=t.number("ki", 0.0),
        kd=t.number("kd", 0.0),
        limit_rad=t.number("limit_rad", DEFAULT_LIMIT_RAD, gt=0.0, lt=math.pi / 2),
        injection_gain=t.number("injection_gain", DEFAULT_INJECTION_GAIN, ge=0.0, le=1.0),
        kp_scale=t.number("kp_scale", 1.0, ge=-5.0, le=5.0),
        gate_onset=t.number("gate_onset", None, ge=0.0, le=3.0, optional=True),
        injection_gate_onset=t.number("injection_gate_onset", None, ge=0.0, le=3.0, optional=True),
        estimate_floor_scale=t.number("estimate_floor_scale", ESTIMATE_FLOOR_SCALE, ge=0.0, le=10.0),
    )
    t.finish()
    return spec


def _read_traffic(t: Table, duration_s: float) -> TrafficSpec:
    context = t.choice("context", TRAFFIC_CONTEXTS, "none")
    density = t.number("density_vphpl", 0.0, ge=0.0, le=3000.0)
    ratio = t.number("flow_speed_ratio", None, gt=0.0, le=3.0, optional=True)
    events = []
    for e in t.tables("events"):
        event = TrafficEvent(
            kind=e.choice("kind", EVENT_KINDS),
            onset_s=e.number("onset_s", 2.0, ge=0.0),
            gap_m=e.number("gap_m", 30.0, gt=0.0, le=500.0),
            decel_mps2=e.number("decel_mps2", 6.0, gt=0.0, le=12.0),
            duration_s=e.number("duration_s", 3.0, gt=0.0, le=60.0),
            side=e.choice("side", ("left", "right"), "left"),
            speed_delta_mps=e.number("speed_delta_mps", 3.0, gt=0.0, le=20.0),
            after=e.choice("after", EVENT_AFTER, "hold"),
        )
        if event.onset_s >= duration_s:
            e.problem(f"must be < duration_s ({duration_s:g}), got {event.onset_s:g}", "onset_s")
        for key, kind in _EVENT_ONLY_KEYS.items():
            if event.kind and event.kind != kind and e.has(key):
                e.problem(f"applies to kind '{kind}' only, not '{event.kind}'", key)
        # The cut-in vehicle starts overlapping the ego's width about half-way through
        # its lateral manoeuvre, while the gap still grows at speed_delta_mps: it must
        # be ahead by then (2 m margin), i.e. gap_m - speed_delta_mps * duration_s / 2 >= 2.
        overlap_gap = event.gap_m - 0.5 * event.speed_delta_mps * event.duration_s
        if event.kind == "cut_in" and overlap_gap < 2.0:
            e.problem(f"a cut-in ending {event.gap_m:g} m ahead at speed_delta_mps = "
                      f"{event.speed_delta_mps:g} over duration_s = {event.duration_s:g} would "
                      f"sideswipe the ego (gap {overlap_gap:.1f} m half-way); need gap_m >= "
                      f"{2.0 + 0.5 * event.speed_delta_mps * event.duration_s:g}", "gap_m")
        e.finish()
        events.append(event)
    if context == "density" and not density > 0:
        t.problem("context 'density' needs density_vphpl > 0", "density_vphpl")
    if context == "events" and not events:
        t.problem("context 'events' needs at least one [[traffic.events]] entry", "events")
    if context == "events" and density > 0:
        t.problem("context 'events' has no background traffic; for events in traffic use "
                  "context = 'density' with [[traffic.events]]", "density_vphpl")
    if ratio is not None and context != "density":
        t.problem("applies to context 'density' only (the background flow's speed)", "flow_speed_ratio")
    if context == "none" and (events or density > 0):
        t.problem("context 'none' contradicts the density/events given; set context", "context")
    t.finish()
    return TrafficSpec(context=context, density_vphpl=density, events=tuple(events),
                       flow_speed_ratio=ratio)


# The vehicle class the ego is added with (`SumoBridge.add_ego`'s default).
EGO_VCLASS = "passenger"


def _travel_m(sc: Scenario, sumo_net, problems: list[str]) -> float | None:
    """How far the ego drives in ``duration_s`` at its cruise speed capped by the road's
    curvature speed profile (`predcomp.road.course.speed_profile`, as the run slows), m.

    Capped at the route's end (more than the route's length means it is too short).
    None, with a problem added, when no lane-centre path can be built.
    """
    from predcomp.road.course import CURVE_DECEL_MPS2, GRAVITY_MPS2, LAT_ACCEL_FRICTION_SHARE, speed_profile
    from predcomp.road.road import lane_centre_path

    try:
        path = lane_centre_path(sumo_net, list(sc.ego.route), sc.ego.start_lane)
    except UsageError as exc:
        problems.append(f"ego.route: no lane-centre path along it: {exc}")
        return None
    v_mps = np.minimum(speed_profile(path, LAT_ACCEL_FRICTION_SHARE * sc.mu * GRAVITY_MPS2,
                                     CURVE_DECEL_MPS2), sc.ego.speed_mps)
    v_mps = np.maximum(v_mps, 0.1)  # a (numerically) sharp corner still gets driven
    ds = np.diff(path.s_m)
    t_s = np.concatenate([[0.0], np.cumsum(ds / (0.5 * (v_mps[1:] + v_mps[:-1])))])
    s0 = min(max(sc.ego.start_pos_m, 0.0), float(path.s_m[-1]))
    t0 = float(np.interp(s0, path.s_m, t_s))
    if t0 + sc.duration_s > t_s[-1]:  # runs out of route: what speed x time would ask for more
        return float(path.s_m[-1] - s0) + sc.ego.speed_mps * (t0 + sc.duration_s - t_s[-1])
    return float(np.interp(t0 + sc.duration_s, t_s, path.s_m)) - s0


def model_feature_problems(sc: Scenario, models: dict[str, object]) -> list[str]:
    """Problems of models given by path (``--model``) against ``[estimator] features``,
    in the words `load_model` uses for ``model_file``.

    ``models`` maps each given path to its loaded model (a dynamics residual, feature set None, fits any).
    """
    wanted = sc.estimator.features
    return [f"{sc.source}: --model {path}: model was trained on feature set '{m.feature_set}', "
            f"the scenario asks for '{wanted}' ([estimator] features)"
            for path, m in models.items() if wanted is not None and m.feature_set not in (None, wanted)]


def _check_against_net(sc: Scenario, problems: list[str]) -> None:
    """Route, lane and manoeuvre checks against the built net (sumolib, no SUMO)."""
    from predcomp.road.reference import DoubleLaneChange
    from predcomp.road.road import edge_info, read_net

    try:
        sumo_net = read_net(sc.net_file)
        net = edge_info(sumo_net)
    except Exception as exc:  # sumolib raises plain xml/parse errors for a bad file
        problems.append(f"net: cannot read {sc.net_file}: {exc}")
        return
    if sc.ego.take_over:
        return  # the route comes from SUMO when the vehicle departs
    route = sc.ego.route
    for i, edge_id in enumerate(route):
        if not net.has_edge(edge_id):
            problems.append(f"ego.route[{i}]: no edge '{edge_id}' in {sc.net_file.name}"
                            f"{did_you_mean(edge_id, list(net.edges))}")
            return
    for i, (a, b) in enumerate(zip(route, route[1:])):
        if b not in net.edges[a].successors:
            problems.append(f"ego.route[{i + 1}]: edge '{b}' does not follow '{a}' "
                            f"(route not connected)")
            return
    if not route:
        return
    first = net.edges[route[0]]
    n_lanes = first.lane_count
    if not 0 <= sc.ego.start_lane < n_lanes:
        problems.append(f"ego.start_lane: edge '{first.id}' has lanes 0..{n_lanes - 1}, "
                        f"got {sc.ego.start_lane}")
        return
    lane = sumo_net.getEdge(first.id).getLane(sc.ego.start_lane)
    if not lane.allows(EGO_VCLASS):
        allowed = sorted(lane.getPermissions())
        problems.append(f"ego.start_lane: lane '{lane.getID()}' does not allow the ego's class "
                        f"'{EGO_VCLASS}' (it allows: {', '.join(allowed) or 'nothing'}); pick a "
                        f"lane that allows {EGO_VCLASS}")
        return
    lane_length_m = first.lane_lengths_m[sc.ego.start_lane]
    if sc.ego.start_pos_m > lane_length_m:
        problems.append(f"ego.start_pos_m: {sc.ego.start_pos_m:g} m is beyond the end of lane "
                        f"'{first.id}_{sc.ego.start_lane}' ({lane_length_m:.1f} m)")
        return
    ahead_m = sum(net.edges[e].lane_lengths_m[0] for e in route) - sc.ego.start_pos_m
    travel_m = _travel_m(sc, sumo_net, problems)
    if travel_m is None:
        return
    if travel_m > ahead_m:
        problems.append(f"duration_s: at ego.speed_mps = {sc.ego.speed_mps:g}, slowing for curves, "
                        f"the ego travels {travel_m:.0f} m in {sc.duration_s:g} s but the route has "
                        f"only {ahead_m:.0f} m ahead of the start")
    for i, event in enumerate(sc.traffic.events):
        if event.kind == "cut_in":
            src = sc.ego.start_lane + (1 if event.side == "left" else -1)
            if not 0 <= src < n_lanes:
                problems.append(f"traffic.events[{i}].side: a cut-in from the {event.side} needs a "
                                f"lane {event.side} of start lane {sc.ego.start_lane} on "
                                f"'{first.id}' ({n_lanes} lanes)")
    ref = sc.reference
    if ref.maneuver != "lane_centre":
        end_m = (ref.start_s_m + ref.length_m if ref.maneuver == "lane_change"
                 else DoubleLaneChange(ref.start_s_m, ref.amplitude_scale).end_s_m)
        if end_m > min(ahead_m, travel_m):
            problems.append(f"reference.start_s_m: the {ref.maneuver} ends {end_m:.0f} m after the "
                            f"start, beyond the {min(ahead_m, travel_m):.0f} m the ego drives "
                            f"(route or duration too short)")
    needs_left = (ref.maneuver == "lane_change" and ref.direction == "left") or (
        ref.maneuver == "double_lane_change")
    needs_right = (ref.maneuver == "lane_change" and ref.direction == "right") or (
        ref.maneuver == "double_lane_change"
        and -DLC_FINAL_OFFSET_M * ref.amplitude_scale
        > 0.5 * first.lane_widths_m[sc.ego.start_lane]
        - max(_HALF_CAR_WIDTH_M, 0.5 * sc.ego.vehicle_params.width_m))
    if needs_left and sc.ego.start_lane + 1 >= n_lanes:
        problems.append(f"reference.maneuver: {ref.maneuver} needs a lane left of start lane "
                        f"{sc.ego.start_lane} on '{first.id}' ({n_lanes} lanes)")
    if needs_right and sc.ego.start_lane == 0:
        problems.append(f"reference.maneuver: {ref.maneuver} needs a lane right of start lane 0 "
                        f"on '{first.id}'")


def _parse(source: Path, data: dict, problems: list[str]) -> Scenario | None:
    if "base" in data and "road_type" not in data:  # a vehicle file given as a scenario: one clear line
        problems.append("(top level): this is a vehicle file (it has base, no road_type), not a "
                        "scenario: name it in a scenario's ego.vehicle; `predcomp vehicle show FILE` "
                        "checks it")
        return None
    top = Table(data, "", problems)
    name = top.string("name", source.stem)
    if name and not _NAME_RE.match(name):
        top.problem(f"must use only letters, digits, '_', '.', '-', got '{name}'", "name")
    description = top.string("description", "(no description)")
    road_type = top.choice("road_type", ROAD_TYPES)
    raw_cfg = top.string("sumocfg", None, optional=True)
    raw_net = top.string("net", None if raw_cfg else _REQUIRED, optional=bool(raw_cfg))
    net_file = sumocfg = None
    cfg_routes: tuple[Path, ...] = ()
    if raw_cfg:
        sumocfg, tried = _resolve_file(raw_cfg, source)
        if sumocfg is None:
            top.problem(_not_found(tried), "sumocfg")
        else:
            try:
                cfg_net, cfg_routes = read_sumocfg(sumocfg)
            except ValueError as exc:
                top.problem(str(exc), "sumocfg")
            else:
                if not raw_net:
                    net_file = cfg_net
                    if net_file is None:
                        top.problem(f"{sumocfg.name} names no net-file; give net", "sumocfg")
    if raw_net:
        net_file, tried = _resolve_file(raw_net, source)
        if net_file is None:
            top.problem(_not_found(tried), "net")
    duration_s = top.number("duration_s", 20.0, gt=0.0, le=3600.0)
    control_period_s = top.number("control_period_s", 0.05, ge=0.001, le=1.0)
    if math.isfinite(duration_s) and math.isfinite(control_period_s):
        steps = duration_s / control_period_s
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps):
            top.problem(f"must divide duration_s ({duration_s:g} s) into whole steps, got "
                        f"{control_period_s:g} s", "control_period_s")
    seed = top.integer("seed", 1, ge=0, le=2**31 - 1)

    ego_t = top.table("ego")
    vehicle, vehicle_params = DEFAULT_PRESET, None
    raw_vehicle = ego_t.string("vehicle", DEFAULT_PRESET)
    if raw_vehicle:
        vehicle, vehicle_params, vehicle_problems = resolve_vehicle(raw_vehicle, source)
        for p in vehicle_problems:
            ego_t.problem(p, "vehicle")
    take_over = ego_t.string("take_over", None, optional=True)
    if take_over and not raw_cfg:
        ego_t.problem("taking over a vehicle needs the SUMO configuration that defines it "
                      "(sumocfg)", "take_over")
    if take_over and ego_t.has("route"):
        ego_t.problem("give either route (a new ego) or take_over (an existing vehicle), "
                      "not both", "route")
    ego = EgoSpec(
        vehicle=vehicle,
        # on problems a placeholder: the scenario is not returned then
        vehicle_params=vehicle_params if vehicle_params is not None else preset(DEFAULT_PRESET),
        speed_mps=ego_t.number("speed_mps", 20.0, gt=0.0, le=70.0),
        route=ego_t.strings("route", () if take_over else _REQUIRED, non_empty=not take_over),
        start_lane=ego_t.integer("start_lane", 0, ge=0),
        start_pos_m=ego_t.number("start_pos_m", 10.0, ge=0.0),
        take_over=take_over,
        overtake=ego_t.boolean("overtake", False),
    )
    if take_over and sumocfg is not None and not _defines_vehicle(cfg_routes, take_over):
        ego_t.problem(f"no vehicle '{take_over}' in the route files of {sumocfg.name}",
                      "take_over")
    ego_t.finish()

    road_t = top.table("road")
    surface = road_t.choice("surface", tuple(SURFACE_MU), "dry")
    mu = road_t.number("mu", SURFACE_MU.get(surface, 1.0), gt=0.0, le=1.5)
    road_t.finish()

    reference = _read_reference(top.table("reference"))
    mpc, mismatch = _read_mpc(top.table("mpc"), control_period_s, mu)
    estimator = _read_estimator(top.table("estimator"), source)
    compensator = _read_compensator(top.table("compensator"))
    traffic = _read_traffic(top.table("traffic"), duration_s)
    sumo_t = top.table("sumo")
    resolution = sumo_t.number("lateral_resolution_m", 0.5, ge=0.0, le=10.0)
    sumo_t.finish()
    sweep = _read_sweep(top, source, data)
    settings = _read_settings(top, source)
    top.finish()
    if problems or net_file is None or mpc is None:
        return None
    return Scenario(
        source=source, name=name, description=description, road_type=road_type,
        net_file=net_file, sumocfg=sumocfg, duration_s=duration_s, control_period_s=control_period_s,
        seed=seed, mu=mu, ego=ego, reference=reference, mpc=mpc, mismatch=mismatch,
        estimator=estimator,
        compensator=compensator, traffic=traffic,
        sumo=SumoSpec(resolution if resolution > 0 else None), sweep=sweep,
        settings=settings, explicit=explicit_keys(data),
    )


def explicit_keys(data: dict) -> frozenset[str]:
    """The dotted ``[mpc]`` / ``[compensator]`` keys a scenario's TOML ``data`` sets (they win
    over the settings file)."""
    keys = set()
    for table in ("mpc", "compensator"):
        raw = data.get(table)
        if isinstance(raw, dict):
            keys |= {f"{table}.{k}" for k, v in raw.items() if not isinstance(v, dict)}
    return frozenset(keys)


def _read_settings(top: Table, source: Path) -> ControllerSettings | None:
    """The top-level ``settings`` key: a settings file (relative to the scenario file, then to
    the repository root), ``"none"`` for the built-in defaults; without it the shipped file."""
    raw = top.string("settings", None, optional=True)
    if raw is None:
        return default_settings()
    if raw == NO_SETTINGS:
        return None
    path, tried = _resolve_file(raw, source)
    if path is None:
        top.problem(_not_found(tried), "settings")
        return None
    try:
        return load_settings(path)
    except ScenarioError as exc:
        for p in exc.problems:
            top.problem(p, "settings")
        return None


def with_settings(sc: Scenario, path: str | Path | None) -> Scenario:
    """``sc`` with the settings file ``path`` in force (``--settings``; ``"none"``: the built-in
    defaults); ``path`` None keeps the scenario's.

    Raises
    ------
    ScenarioError
        If the file does not load.
    """
    if path is None:
        return sc
    if str(path) == NO_SETTINGS:
        return replace(sc, settings=None)
    return replace(sc, settings=load_settings(path))


# Keys a [sweep] may not vary: the run's name, and the seed (a batch's --seeds axis).
_SWEEP_EXCLUDED = ("name", "seed", "sweep")


def set_dotted_key(data: dict, key: str, value: object) -> dict:
    """A deep copy of TOML ``data`` with the dotted ``key`` set to ``value``.

    Missing tables on the way are created. Raises ``ValueError`` naming the part of the
    key that is not a table (e.g. an array of tables such as ``traffic.events``).
    """
    out = copy.deepcopy(data)
    node = out
    parts = key.split(".")
    for i, part in enumerate(parts[:-1]):
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ValueError(f"'{'.'.join(parts[:i + 1])}' is not a table")
        node = nxt
    node[parts[-1]] = copy.deepcopy(value)
    return out


def _flatten(raw: dict, prefix: str = "") -> list[tuple[str, object]]:
    items: list[tuple[str, object]] = []
    for k, v in raw.items():
        key = f"{prefix}.{k}" if prefix else k
        items.extend(_flatten(v, key) if isinstance(v, dict) else [(key, v)])
    return items


def _read_sweep(top: Table, source: Path, data: dict) -> tuple[tuple[str, tuple], ...]:
    """The [sweep] table: dotted key -> non-empty array of values, each value validated.

    Each value is checked by reading the scenario with only that key changed (the other
    swept keys at their base values), against the net too; problems it adds to the
    base scenario's are reported as ``sweep.<key>[i] = value: <problem>``.
    """
    raw = data.get("sweep")
    top.table("sweep")  # marks the key used; reports a non-table
    if not isinstance(raw, dict):
        return ()
    base = {k: v for k, v in data.items() if k != "sweep"}
    base_problems: list[str] | None = None
    out: list[tuple[str, tuple]] = []
    for key, values in _flatten(raw):
        where = f"sweep.{key}"
        if key.split(".")[0] in _SWEEP_EXCLUDED:
            top.problems.append(f"{where}: '{key}' cannot be swept (seeds come from the batch's "
                                f"--seeds, the name identifies the scenario)")
            continue
        if not isinstance(values, list) or not values:
            top.problems.append(f"{where}: must be a non-empty array of the values to run, "
                                f"got {values!r}")
            continue
        if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
            top.problems.append(f"{where}: values must be distinct, got {values!r}")
            continue
        if base_problems is None:
            base_problems = []
            sc = _parse(source, base, base_problems)
            if sc is not None:
                _check_against_net(sc, base_problems)
        for i, value in enumerate(values):
            try:
                variant = set_dotted_key(base, key, value)
            except ValueError as exc:
                top.problems.append(f"{where}: {exc}; only keys of tables can be swept")
                break
            sub: list[str] = []
            sc = _parse(source, variant, sub)
            if sc is not None:
                _check_against_net(sc, sub)
            for p in sub:
                if p not in base_problems:
                    top.problems.append(f"{where}[{i}] = {value!r}: {p}")
        out.append((key, tuple(values)))
    return tuple(out)


def scenario_problems(source: Path, data: dict) -> tuple[Scenario | None, list[str]]:
    """Validate already-parsed TOML ``data`` as if read from ``source`` (net checks too).

    Returns the scenario (None on any problem) and the problems, each prefixed by
    ``source``. Used by `predcomp.experiments.batch_plan` to validate sweep points and traffic contexts.
    """
    problems: list[str] = []
    scenario = _parse(Path(source), data, problems)
    if scenario is not None:
        _check_against_net(scenario, problems)
    return (None if problems else scenario), [f"{source}: {p}" for p in problems]


def _problems_of(source: Path) -> tuple[Scenario | None, list[str]]:
    data, problems = read_toml_file(source, str(source), "a .toml scenario file")
    if data is None:
        return None, problems
    scenario = _parse(source, data, problems)
    if scenario is not None:
        _check_against_net(scenario, problems)
    return (None if problems else scenario), [f"{source}: {p}" for p in problems]


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate one scenario file.

    Raises
    ------
    ScenarioError
        With one line per problem found in the file.
    """
    scenario, problems = _problems_of(Path(path))
    if problems or scenario is None:
        raise ScenarioError(problems)
    return scenario


#: Folders named so hold vehicle files (`predcomp.vehicle.vehicle_file`), not scenarios: expanding
#: a folder skips them.
VEHICLE_FOLDER = "vehicles"


def scenario_files(paths: list[str | Path]) -> tuple[list[Path], list[str]]:
    """Expand files and folders (recursively, ``*.toml``) into a sorted file list.

    Inside a folder, ``vehicles/`` sub-folders (vehicle files) are skipped.
    """
    files: list[Path] = []
    problems: list[str] = []
    for raw in paths:
        path = Path(raw)
        try:  # the OS may refuse the path itself (a name too long, a loop of links, ...)
            if path.is_dir():
                found = sorted(p for p in path.rglob("*.toml")
                               if VEHICLE_FOLDER not in p.relative_to(path).parts[:-1])
                if not found:
                    problems.append(f"{path}: no .toml scenario files in this folder")
                files.extend(found)
            elif path.exists():
                files.append(path)
            else:
                problems.append(f"{path}: file not found")
        except OSError as exc:
            problems.append(f"{path}: cannot read: {exc.strerror or exc}")
    return files, problems


def load_scenarios(paths: list[str | Path]) -> list[Scenario]:
    """Load every scenario in ``paths`` (files or folders), reporting all problems at once.

    Raises
    ------
    ScenarioError
        Listing every problem of every file, one per line.
    """
    files, problems = scenario_files(paths)
    scenarios = []
    for file in files:
        scenario, file_problems = _problems_of(file)
        problems.extend(file_problems)
        if scenario is not None:
            scenarios.append(scenario)
    names: dict[str, Path] = {}
    for sc in scenarios:
        if sc.name in names:
            problems.append(f"{sc.source}: name: '{sc.name}' is also used by {names[sc.name]}")
        names[sc.name] = sc.source
    if problems:
        raise ScenarioError(problems)
    return scenarios
