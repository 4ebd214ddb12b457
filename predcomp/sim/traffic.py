"""The traffic context of a scenario as one plan.

`plan_traffic` turns the ``[traffic]`` table into a `TrafficPlan`: a ``traffic.rou.xml``
in the run's work directory (vehicle types and the background demand of
`predcomp.sim.demand`, randomised from the run seed with
``numpy.random.default_rng(seed)``), and the event hooks the co-simulation loop calls
once after the ego departed (`TrafficPlan.on_start`) and every step before SUMO
advances (`TrafficPlan.on_step`), which drive the scripted events of
`predcomp.sim.events`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from predcomp.errors import UsageError
from predcomp.road.road import edge_info, read_net
from predcomp.scenario import Scenario
from predcomp.sim.demand import DEFAULT_MIX, Demand, density_demand, write_routes
from predcomp.sim.events import _EVENT_CLASSES, _Event, event_vtype

if TYPE_CHECKING:
    from predcomp.sim.sumo_bridge import EgoObservation, SumoBridge

logger = logging.getLogger(__name__)

ROUTE_FILE_NAME = "traffic.rou.xml"


@dataclass
class TrafficPlan:
    """Demand files for SUMO's start and the hooks of the scripted events.

    Parameters
    ----------
    route_files, additional_files
        Files to pass to `SumoBridge.start` (all inside the work directory).
    events
        The scripted events (`LeadBrake`, `CutIn`), in scenario order.
    demand
        The background traffic that was written, or None.
    """

    route_files: tuple[Path, ...] = ()
    additional_files: tuple[Path, ...] = ()
    events: list[_Event] = field(default_factory=list)
    demand: Demand | None = None

    def on_start(self, sim: SumoBridge) -> None:
        """Called once after the ego is in the simulation: inserts the event vehicles."""
        if not self.events:
            return
        obs = sim.ego_observation()
        for event in self.events:
            event.step(sim, obs)

    def on_step(self, sim: SumoBridge, obs: EgoObservation) -> None:
        """Called every step before SUMO advances: runs the events' schedules."""
        for event in self.events:
            event.step(sim, obs)

    def summary(self) -> dict[str, float | str]:
        """Flat facts about the traffic of the run (for metrics): ``event<i>_<kind>_<fact>``."""
        out: dict[str, float | str] = {}
        if self.demand is not None:
            out["traffic_prefilled"] = self.demand.prefilled
            out["traffic_planned_vehicles"] = len(self.demand.vehicles)
        for ev in self.events:
            prefix = f"event{ev.index}_{ev.spec.kind}_"
            for key, value in ev.record.items():
                if key not in ("kind", "vehicle_id"):
                    out[prefix + key] = value
        return out


def plan_traffic(scenario: Scenario, workdir: Path, seed: int) -> TrafficPlan:
    """The traffic plan of ``scenario``; files are written into ``workdir`` only.

    Contexts: ``"none"`` (an empty plan), ``"density"`` (background traffic at
    ``density_vphpl``, plus any ``[[traffic.events]]`` on top) and ``"events"`` (the
    scripted event vehicles on an otherwise empty road).

    Parameters
    ----------
    scenario
        A validated scenario.
    workdir
        Existing or new directory for the demand file (``traffic.rou.xml``).
    seed
        Run seed: the Python-side randomness uses ``numpy.random.default_rng(seed)``.

    Returns
    -------
    TrafficPlan
        Files and event hooks for `predcomp.sim.cosim.run_scenario`.

    Raises
    ------
    UsageError
        The context cannot be built on this net (e.g. a cut-in without a lane beside the ego).
    """
    spec = scenario.traffic
    if spec.context == "none" and not spec.events:
        return TrafficPlan()
    if spec.context not in ("density", "events"):
        raise UsageError(f"unknown traffic context {spec.context!r}")
    net = edge_info(read_net(scenario.net_file))
    ego = scenario.ego
    route = tuple(ego.route)
    for i, ev in enumerate(spec.events):
        if ev.kind == "cut_in":
            src = ego.start_lane + (1 if ev.side == "left" else -1)
            if not 0 <= src < net.edges[route[0]].lane_count:
                raise UsageError(f"{scenario.source}: traffic.events[{i}].side: no lane {ev.side} of "
                                 f"the ego's start lane {ego.start_lane} on '{route[0]}'")
    demand = None
    if spec.context == "density":
        rng = np.random.default_rng(seed)
        demand = density_demand(net, route, ego.start_lane, ego.start_pos_m, ego.speed_mps,
                                ego.vehicle_params.length_m, spec.density_vphpl,
                                scenario.duration_s, rng, flow_speed_ratio=spec.flow_speed_ratio)
    vtypes = [*DEFAULT_MIX] if demand is not None else []
    vtypes += [event_vtype(i, ev) for i, ev in enumerate(spec.events)]
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    path = write_routes(workdir / ROUTE_FILE_NAME, vtypes, demand)
    events = [_EVENT_CLASSES[ev.kind](i, ev, net, route) for i, ev in enumerate(spec.events)]
    if demand is not None:
        logger.info("traffic: %d vehicles on the road at t=0 (expected %.1f), %d in total, %s",
                    demand.prefilled, demand.expected_prefilled, len(demand.vehicles), path)
    return TrafficPlan(route_files=(path,), events=events, demand=demand)
