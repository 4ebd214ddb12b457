"""SUMO's message log: how often the bridge reads it, and the emergency-braking warnings in it.

The reading and forwarding to logging is `_BridgeBase._forward_sumo_messages`
(predcomp.sim.sumo_bridge.base); this module holds the pure parsing.
"""

from __future__ import annotations

import re

#: SUMO steps between two reads of its message log (forwarded to logging; also on failure / close).
LOG_FORWARD_STEPS = 20

#: SUMO's warning when a vehicle brakes at its emergency deceleration (MSVehicle.cpp, 1.28):
#: "Vehicle 'v' performs emergency braking on lane 'l' with decel=7.00, wished=4.00,
#: severity=1.00, time=3.30."
_EMERGENCY_BRAKING = re.compile(
    r"Vehicle '(?P<id>[^']+)' performs emergency braking[^\n]*?decel=(?P<decel>-?\d+(?:\.\d+)?)"
    r"[^\n]*?time=(?P<time>-?\d+(?:\.\d+)?)"
)


def parse_emergency_braking(text: str) -> list[tuple[float, str, float]]:
    """SUMO's emergency-braking warnings in a message-log text: ``(time_s, vehicle_id, decel_mps2)``."""
    out = []
    for m in _EMERGENCY_BRAKING.finditer(text):
        try:
            out.append((float(m.group("time")), m.group("id"), float(m.group("decel"))))
        except ValueError:
            continue  # a malformed number: not a warning we can use
    return out
