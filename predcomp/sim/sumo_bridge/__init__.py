"""The bridge to SUMO: the only code in predcomp that touches libsumo or TraCI.

It starts SUMO with deliberately chosen, recorded options, adds or adopts the externally
driven ego vehicle, pushes the plant's pose into SUMO every step (`moveToXY` on the front
bumper + `setSpeed`), and reads back SUMO's view of the ego and its surroundings (leader,
followers and neighbours in the adjacent lanes) through subscriptions. Every backend
exception and every invalid value SUMO returns is turned into
:class:`predcomp.errors.SumoError` with a readable reason; the frame and unit conventions
(SUMO world frame, yaw in rad counter-clockwise from +x vs. SUMO's navigational degrees)
are converted in this package and nowhere else. libsumo and traci are imported lazily
inside functions, so the package (and the numerical core) imports without SUMO.

This file is the documented place of the public names; import them from here. The
submodules, each with one responsibility:

- ``bridge``: `SumoBridge`, its life cycle (start, attach, close) and stepping;
- ``ego``, ``observation``, ``other_vehicles``, ``gui``: the parts (mixins) `SumoBridge`
  combines: the ego's two-way link; SUMO's view of the ego; the traffic vehicles; sumo-gui's
  view (following a vehicle, drawn paths, screenshots);
- ``base``: the state and the error translation those parts share;
- ``records``: `SumoOptions` and the value types the bridge hands out;
- ``conventions``: TraCI ids, SUMO's "no value" markers and the frame conversions;
- ``neighbours``: sorting the context subscription into neighbour slots and footprints;
- ``messages``: SUMO's message log (emergency-braking warnings);
- ``launch``: the ``sumo`` executable and a free TraCI port.
"""

from predcomp.sim.sumo_bridge.bridge import SumoBridge
from predcomp.sim.sumo_bridge.conventions import (
    INVALID_DOUBLE_VALUE,
    cg_from_front_bumper,
    front_bumper_from_cg,
    nav_deg_to_yaw,
    yaw_to_nav_deg,
)
from predcomp.sim.sumo_bridge.launch import sumo_binary
from predcomp.sim.sumo_bridge.neighbours import classify_neighbours
from predcomp.sim.sumo_bridge.records import (
    NO_NEIGHBOUR,
    CollisionRecord,
    EgoObservation,
    InvalidEgoState,
    NearbyVehicle,
    Neighbour,
    StepReport,
    SumoOptions,
    VehicleSnapshot,
)

__all__ = [
    "INVALID_DOUBLE_VALUE",
    "NO_NEIGHBOUR",
    "CollisionRecord",
    "EgoObservation",
    "InvalidEgoState",
    "NearbyVehicle",
    "Neighbour",
    "StepReport",
    "SumoBridge",
    "SumoOptions",
    "VehicleSnapshot",
    "cg_from_front_bumper",
    "classify_neighbours",
    "front_bumper_from_cg",
    "nav_deg_to_yaw",
    "sumo_binary",
    "yaw_to_nav_deg",
]
