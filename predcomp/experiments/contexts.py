"""Named traffic contexts: the same road-type scenario evaluated in different traffic.

This module owns the catalogue of contexts a batch applies to any scenario (`CONTEXTS`:
``free``, ``light``, ``dense``, ``lead_brake``, ``cut_in``, ``overtake``, ``merge``, and
``scenario`` = the file's own ``[traffic]``) and how one becomes a scenario: a context is
an overlay on the scenario file's TOML data (its ``[traffic]`` table and, for
``overtake``, ``ego.overtake``), so the result goes through the same validation as a
hand-written file. Contexts compose with ``+`` (``dense+lead_brake``: background traffic
and a braking leader). Event times are jittered from the run seed (an explicit
``numpy.random.Generator``), so seeds differ even on an otherwise empty road. A context
that cannot be built on a road (a cut-in without a lane beside the ego, a merge off the
ramp net) raises `ContextNotApplicable`; the batch records it and goes on. What each
context does in SUMO is `predcomp.sim.traffic`'s business.
"""

from __future__ import annotations

import copy
import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from predcomp.errors import UsageError
from predcomp.scenario import Scenario
from predcomp.tomlcheck import did_you_mean


class ContextNotApplicable(Exception):
    """The context cannot be built on this scenario's road (an expected outcome)."""


@dataclass(frozen=True)
class EventTemplate:
    """A scripted event of a context, before it is fitted to a scenario.

    Parameters
    ----------
    kind
        ``"lead_brake"`` or ``"cut_in"`` (see `predcomp.sim.events`).
    onset_s
        Nominal onset, s; capped at half the scenario's duration.
    gap_m
        Leader gap (lead_brake) or final gap of the cut-in vehicle, m.
    decel_mps2
        Braking deceleration, m/s^2 (lead_brake); ``None`` with ``speed_drop_fraction``.
    duration_s
        Braking time (lead_brake) or lateral manoeuvre time (cut_in), s.
    speed_delta_mps
        How much faster the cut-in vehicle is, m/s (cut_in).
    after
        ``"hold"`` or ``"resume"`` after braking (lead_brake).
    speed_drop_fraction
        Instead of a fixed deceleration: the leader loses this fraction of the ego's
        speed over ``duration_s`` (a slow leader for ``overtake``).
    onset_jitter_s
        Half-width of the uniform seeded jitter on the onset, s.
    brake_to_fraction
        lead_brake: brake at ``decel_mps2`` down to this fraction of the ego's cruise
        speed (the braking time follows from it; ``duration_s`` is then ignored).
    before_feature
        Place the onset (before jitter) so that the leader's braking ends when the ego,
        at its cruise speed, would reach the road's characteristic part
        (`feature_start_m`); ``onset_s`` is used on roads without one.
    """

    kind: str
    onset_s: float
    gap_m: float
    duration_s: float
    decel_mps2: float | None = None
    speed_delta_mps: float = 3.0
    after: str = "hold"
    speed_drop_fraction: float | None = None
    onset_jitter_s: float = 0.5
    brake_to_fraction: float | None = None
    before_feature: bool = False


@dataclass(frozen=True)
class Context:
    """One named traffic context.

    Parameters
    ----------
    name
        Context name (used in run ids, metrics.csv and the report).
    description
        One line for humans.
    density_vphpl
        Background traffic, vehicles per hour per lane (0: none).
    events
        Scripted events.
    overtake
        Sets ``ego.overtake = true`` (the ego's overtaking decision layer).
    road_types
        Road types the context applies to; ``None``: any.
    keep_scenario
        Keep the scenario file's own ``[traffic]`` table (the ``scenario`` context).
    flow_speed_ratio
        With background traffic: its mean desired speed in the ego's lane over the
        ego's cruise speed (`predcomp.sim.demand.FlowSpeeds`); None: the lane limits.
    evasive_ttc_s
        Evasive manoeuvre: the scenario's lane change or DLC (a lane change into a
        neighbouring lane on a lane-keeping road) starts, forced, when the time to
        collision with the leader drops to this, s (``reference.trigger_ttc_s``).
    """

    name: str
    description: str
    density_vphpl: float = 0.0
    events: tuple[EventTemplate, ...] = ()
    overtake: bool = False
    road_types: tuple[str, ...] | None = None
    keep_scenario: bool = False
    flow_speed_ratio: float | None = None
    evasive_ttc_s: float | None = None


# Densities per lane. HCM 6th ed. (basic freeway segments) bounds the level of service by
# density: A <= 7, B <= 11, C <= 16, D <= 22 pc/km/ln. At ~100 km/h, 600 veh/h/ln is
# ~6 veh/km/ln (LOS A, "light") and 1500 veh/h/ln ~15 veh/km/ln (LOS C, D once speeds
# drop: "dense").
LIGHT_VPHPL = 600.0
DENSE_VPHPL = 1500.0
MERGE_VPHPL = 1000.0
# How fast the background flow in the ego's lane wants to go, over the ego's cruise
# speed. The shipped roads set the ego's cruise below the limit (20.8 m/s on a 36.1 m/s
# motorway), so flows at the limit left it alone. Assumed values: dense traffic runs a
# little below the ego (the ego catches up and follows for a large part of the run);
# light traffic 5 % below the ego on average (at 1.0, 12 of 32 light runs of the default
# evaluation never met a slower leader and equalled their free run; at 0.95 none of 12
# runs on those roads did, measured with benchmarks/traffic_interaction.py); merging
# traffic at the ego's speed, so the ramp's gaps are not all behind it.
LIGHT_FLOW_SPEED_RATIO = 0.95
DENSE_FLOW_SPEED_RATIO = 0.9
MERGE_FLOW_SPEED_RATIO = 1.0
# The evasive swerve: started at a time to collision of 2.5 s (assumed: between a forward
# collision warning's ~2.6 s and the last point to steer around a stopped car at motorway
# speed, ~1.5 s), over a lane change of 2 s at the ego's speed (a quintic over 2 s asks
# 5.8 d / T^2 = 5.1 m/s^2 for a 3.5 m lane: an emergency swerve, not a comfortable one).
EVASIVE_TTC_S = 2.5
EVASIVE_LANE_CHANGE_S = 2.0

CONTEXTS: dict[str, Context] = {c.name: c for c in (
    Context("scenario", "the scenario file's own [traffic] table", keep_scenario=True),
    Context("free", "free flow: no other vehicles"),
    Context("light", f"light traffic, {LIGHT_VPHPL:g} veh/h/lane, car/truck/coach mix, "
            f"{LIGHT_FLOW_SPEED_RATIO:g} x the ego's speed", density_vphpl=LIGHT_VPHPL,
            flow_speed_ratio=LIGHT_FLOW_SPEED_RATIO),
    Context("dense", f"dense traffic, {DENSE_VPHPL:g} veh/h/lane, car/truck/coach mix, "
            f"{DENSE_FLOW_SPEED_RATIO:g} x the ego's speed", density_vphpl=DENSE_VPHPL,
            flow_speed_ratio=DENSE_FLOW_SPEED_RATIO),
    # Euro NCAP AEB car-to-car rear braking (CCRb): 40 m headway, leader brakes at 6 m/s^2.
    # Unlike CCRb it does not brake to a stop and stay there (that parked the ego before the
    # curve): it brakes to 30 % of the ego's cruise speed and accelerates back to it at
    # its vType's accel, a stop-and-go slow-down (30 % is assumed: a real slow-down that
    # keeps the ego rolling, 22-32 km/h from 75-108 km/h). Its braking ends where the ego
    # would reach the curve / ramp / manoeuvre, so that part is driven while the ego
    # follows it back up.
    Context("lead_brake", "a leader 40 m ahead brakes at 6 m/s^2 to 30 % of the ego's speed "
            "just before the road's curve or manoeuvre, then accelerates back",
            events=(EventTemplate("lead_brake", onset_s=3.0, gap_m=40.0, decel_mps2=6.0,
                                  duration_s=3.0, after="resume", brake_to_fraction=0.3,
                                  before_feature=True),)),
    Context("cut_in", "a car 4 m/s faster cuts in from the adjacent lane, ending 12 m ahead, then "
            "brakes at 2 m/s^2 to 4 m/s below the ego's speed",
            events=(EventTemplate("cut_in", onset_s=4.0, gap_m=12.0, duration_s=3.0,
                                  speed_delta_mps=4.0),)),
    Context("overtake", "the ego overtakes a leader that slows to 70 % of its speed, in "
            f"light traffic ({LIGHT_VPHPL:g} veh/h/lane)", density_vphpl=LIGHT_VPHPL,
            flow_speed_ratio=LIGHT_FLOW_SPEED_RATIO,
            events=(EventTemplate("lead_brake", onset_s=2.0, gap_m=40.0, duration_s=3.0,
                                  speed_drop_fraction=0.3),),
            overtake=True),
    # ISO 3888-2's situation: an obstacle ahead, avoided by steering, here with traffic
    # beside it. The leader brakes at 6 m/s^2 to a standstill just before the road's
    # characteristic part; the ego swerves (forced) at a TTC of 2.5 s.
    Context("evasive", f"a leader 60 m ahead brakes to a stop; the ego swerves into the next lane at a "
            f"time to collision of {EVASIVE_TTC_S:g} s, in light traffic ({LIGHT_VPHPL:g} veh/h/lane)",
            density_vphpl=LIGHT_VPHPL, flow_speed_ratio=LIGHT_FLOW_SPEED_RATIO,
            events=(EventTemplate("lead_brake", onset_s=3.0, gap_m=60.0, decel_mps2=6.0, duration_s=3.0,
                                  brake_to_fraction=0.0, before_feature=True),),
            evasive_ttc_s=EVASIVE_TTC_S),
    Context("merge", f"merging from the on-ramp into motorway traffic ({MERGE_VPHPL:g} "
            "veh/h/lane)", density_vphpl=MERGE_VPHPL, road_types=("motorway_onramp",),
            flow_speed_ratio=MERGE_FLOW_SPEED_RATIO),
)}
#: The contexts of the default evaluation (every built-in one but ``scenario``).
DEFAULT_CONTEXTS = ("free", "light", "dense", "lead_brake", "cut_in", "overtake", "evasive", "merge")


def parse_context(name: str) -> tuple[Context, ...]:
    """The contexts of a (possibly composed, ``a+b``) context name.

    Raises
    ------
    UsageError
        Unknown name (with a hint), a repeated part, or ``scenario`` composed with others.
    """
    parts = [p.strip() for p in name.split("+")]
    problems = []
    for p in parts:
        if p not in CONTEXTS:
            problems.append(f"--contexts: unknown context '{p}'{did_you_mean(p, list(CONTEXTS))}; "
                            f"choose from {', '.join(CONTEXTS)} (compose with '+')")
    if len(set(parts)) != len(parts):
        problems.append(f"--contexts: '{name}' repeats a context")
    if "scenario" in parts and len(parts) > 1:
        problems.append(f"--contexts: 'scenario' (the file's own traffic) cannot be composed, got '{name}'")
    densities = {CONTEXTS[p].density_vphpl for p in parts if p in CONTEXTS and CONTEXTS[p].density_vphpl > 0}
    if len(densities) > 1:
        problems.append(f"--contexts: '{name}' sets two traffic densities "
                        f"({', '.join(f'{d:g}' for d in sorted(densities))} veh/h/lane)")
    if problems:
        raise UsageError("\n".join(problems))
    return tuple(CONTEXTS[p] for p in parts)


def _lanes_of_first_edge(scenario: Scenario) -> int:
    from predcomp.road.road import read_net

    return len(read_net(scenario.net_file).getEdge(scenario.ego.route[0]).getLanes())


#: A lane-centre road's characteristic part starts where |curvature| first reaches this,
#: 1/m (radius 5 km: the straights of the shipped nets have exactly 0, every curve more).
FEATURE_CURVATURE_1PM = 2e-4
#: Earliest nominal onset of a feature-placed event, s (the leader is inserted and
#: settled at the ego's speed first).
MIN_FEATURE_ONSET_S = 1.0


def feature_start_m(scenario: Scenario) -> float:
    """Distance from the ego's start to the road's characteristic part, m (inf: none).

    The scripted manoeuvre's start (lane change, DLC) where there is one, else the first
    point of the lane-centre path ahead of the ego whose curvature reaches
    `FEATURE_CURVATURE_1PM` (the curve, the loop ramp, the S-bend, the on-ramp's bend).
    """
    if scenario.reference.maneuver != "lane_centre":
        return float(scenario.reference.start_s_m)
    from predcomp.sim.driver import course_for

    course, start = course_for(scenario, scenario.ego.vehicle_params)
    path = course.lane_path
    ahead = (path.s_m >= start) & (np.abs(path.curvature_1pm) >= FEATURE_CURVATURE_1PM)
    return float(path.s_m[np.argmax(ahead)] - start) if ahead.any() else math.inf


def _braking_s(t: EventTemplate, scenario: Scenario) -> float:
    """How long the template's leader brakes, s."""
    if t.brake_to_fraction is None or t.decel_mps2 is None:
        return t.duration_s
    return (1.0 - t.brake_to_fraction) * scenario.ego.speed_mps / t.decel_mps2


def _nominal_onset_s(t: EventTemplate, scenario: Scenario, braking_s: float) -> float:
    """The template's onset before jitter, s: feature-placed or ``onset_s``; <= half the run."""
    onset = t.onset_s
    if t.before_feature:
        at_feature_s = feature_start_m(scenario) / scenario.ego.speed_mps
        if math.isfinite(at_feature_s):
            onset = max(at_feature_s - braking_s, MIN_FEATURE_ONSET_S)
    return min(onset, 0.5 * scenario.duration_s)


def _event_table(t: EventTemplate, scenario: Scenario, rng: np.random.Generator) -> dict:
    dt = scenario.control_period_s
    jitter = float(rng.uniform(-t.onset_jitter_s, t.onset_jitter_s)) if t.onset_jitter_s > 0 else 0.0
    braking_s = _braking_s(t, scenario)
    onset = _nominal_onset_s(t, scenario, braking_s) + jitter
    onset = max(dt * round(max(onset, 0.0) / dt), 0.0)  # on a control step
    table: dict = {"kind": t.kind, "onset_s": onset, "gap_m": t.gap_m, "duration_s": t.duration_s}
    if t.kind == "lead_brake":
        if t.brake_to_fraction is not None:
            table["duration_s"] = round(braking_s, 3)
        if t.speed_drop_fraction is not None:
            # brake by a fraction of the ego's cruise speed over duration_s: v -> (1 - f) v
            decel = t.speed_drop_fraction * scenario.ego.speed_mps / t.duration_s
            table["decel_mps2"] = round(min(decel, 12.0), 3)
        else:
            table["decel_mps2"] = t.decel_mps2
        table["after"] = t.after
        return table
    lanes = _lanes_of_first_edge(scenario)
    lane = scenario.ego.start_lane
    if lane + 1 >= lanes and lane <= 0:
        raise ContextNotApplicable(f"a cut-in needs a lane beside the ego's start lane {lane} on "
                                   f"'{scenario.ego.route[0]}' ({lanes} lane(s))")
    # The cut-in vehicle drives in the adjacent lane from the start until its cut-in ends:
    # a side whose lane the ego's scripted manoeuvre enters meanwhile would put the ego
    # into it (the DLC swerved into the passing car: side collisions, not a cut-in).
    entered = _manoeuvre_sides(scenario, onset + t.duration_s + 1.0)
    sides = [side for side, ok in (("left", lane + 1 < lanes), ("right", lane > 0))
             if ok and side not in entered]
    if not sides:
        raise ContextNotApplicable(
            f"a cut-in needs a lane beside the ego that its scripted {scenario.reference.maneuver} "
            f"does not enter before the cut-in ends (t = {onset + t.duration_s:.1f} s); it enters "
            f"the {' and '.join(sorted(entered))} lane(s)")
    table.update(side=sides[0], speed_delta_mps=t.speed_delta_mps)
    return table


def _manoeuvre_sides(scenario: Scenario, until_s: float) -> set[str]:
    """Sides ("left", "right") whose lane the ego's body enters on its scripted manoeuvre
    before ``until_s`` (at its cruise speed)."""
    if scenario.reference.maneuver == "lane_centre":
        return set()
    from predcomp.road.reference import OffsetSum
    from predcomp.sim.driver import course_for
    from predcomp.sim.tactics import lane_entries_m

    vehicle = scenario.ego.vehicle_params
    course, start = course_for(scenario, vehicle)
    ahead = np.linspace(0.0, scenario.ego.speed_mps * until_s, 400)
    d = OffsetSum(course.offsets).value(start + ahead)
    left, right = lane_entries_m(ahead, d, course.lane_width_at(start), 0.5 * vehicle.width_m)
    return {side for side, at in (("left", left), ("right", right)) if at < np.inf}


def apply_context(data: dict, scenario: Scenario, contexts: Sequence[Context], seed: int) -> dict:
    """The scenario file's TOML ``data`` with the traffic of ``contexts``.

    Parameters
    ----------
    data
        The scenario file as parsed by ``tomllib`` (not modified).
    scenario
        The same file validated (road type, lanes, ego speed and duration).
    contexts
        From `parse_context`; their traffic replaces the file's ``[traffic]`` table.
    seed
        Run seed; event onsets are jittered with ``numpy.random.default_rng``
        seeded by it and the context's name.

    Returns
    -------
    dict
        New TOML data (validate it with `predcomp.scenario.scenario_problems`).

    Raises
    ------
    ContextNotApplicable
        The road type is not one the context applies to, or the road lacks a lane
        the context needs (cut-in beside the ego, overtaking to the left).
    """
    out = copy.deepcopy(data)
    if len(contexts) == 1 and contexts[0].keep_scenario:
        return out
    name = "+".join(c.name for c in contexts)
    rng = np.random.default_rng([seed, zlib.crc32(name.encode())])
    for c in contexts:
        if c.road_types is not None and scenario.road_type not in c.road_types:
            raise ContextNotApplicable(f"context '{c.name}' applies to road type "
                                       f"{', '.join(c.road_types)} only, not {scenario.road_type}")
        if c.overtake:
            lanes = _lanes_of_first_edge(scenario)
            if scenario.ego.start_lane + 1 >= lanes:
                raise ContextNotApplicable(
                    f"overtaking needs a lane left of the ego's start lane {scenario.ego.start_lane} "
                    f"on '{scenario.ego.route[0]}' ({lanes} lane(s))")
    density = max((c.density_vphpl for c in contexts), default=0.0)
    events = [_event_table(t, scenario, rng) for c in contexts for t in c.events]
    traffic: dict = {"context": "density" if density > 0 else ("events" if events else "none")}
    if density > 0:
        traffic["density_vphpl"] = density
        ratio = next(c.flow_speed_ratio for c in contexts if c.density_vphpl == density)
        if ratio is not None:
            traffic["flow_speed_ratio"] = ratio
    if events:
        traffic["events"] = events
    out["traffic"] = traffic
    if any(c.overtake for c in contexts):
        out.setdefault("ego", {})
        out["ego"] = {**out["ego"], "overtake": True}
    ttc = next((c.evasive_ttc_s for c in contexts if c.evasive_ttc_s is not None), None)
    if ttc is not None:
        out["reference"] = {**out.get("reference", {}), **_evasive_reference(scenario), "trigger_ttc_s": ttc,
                            "gap_acceptance": "forced"}
    return out


def _evasive_reference(scenario: Scenario) -> dict:
    """The swerve of the evasive context: the scenario's DLC at full amplitude (its 4.05 m
    side step clears a car in the ego's lane; a half DLC's 2 m does not), its lane change
    over the swerve's length, else such a lane change into the lane left of the ego
    (right if there is none)."""
    length = {"length_m": round(max(20.0, EVASIVE_LANE_CHANGE_S * scenario.ego.speed_mps), 1)}
    ref = scenario.reference
    if ref.maneuver == "double_lane_change" and ref.amplitude_scale >= 1.0:
        return {}
    if ref.maneuver == "lane_change":
        return length
    lanes = _lanes_of_first_edge(scenario)
    lane = scenario.ego.start_lane
    if lane + 1 < lanes:
        direction = "left"
    elif lane > 0:
        direction = "right"
    else:
        raise ContextNotApplicable(f"an evasive lane change needs a lane beside the ego's start lane {lane} "
                                   f"on '{scenario.ego.route[0]}' ({lanes} lane(s))")
    return {"maneuver": "lane_change", "direction": direction, **length}
