"""How the ego and the traffic around it touch: footprint gaps, time to collision,
the deceleration the ego forces on the vehicles behind it, and gap-rule conflicts.

Pure geometry and book-keeping on plain numbers (no SUMO import): the loop's SUMO
session (`predcomp.sim.session`) feeds it SUMO's nearby vehicles
(`predcomp.sim.sumo_bridge.NearbyVehicle` has the same fields as `Box` plus speed and
acceleration) once per step and writes the results into the trace;
`predcomp.sim.metrics` reduces the trace.

The loop computes the gaps, times to collision and along-track offsets of all nearby
vehicles in one call of `nearby_contacts` (numba); `box_gap` and `time_to_collision_s`
are its specification in plain Python, and a test holds the two equal bit for bit.

Footprints are rectangles (centre, yaw, length, width). The gap between two is the
Euclidean distance between them (0 when they overlap); the time to collision is that
gap over the speed at which it closes, the relative velocity projected on the line
between the two closest points (constant velocities, no yaw rate: a first-order TTC).

A conflict is a lane entry that breaks MOBIL's safe-braking criterion (Kesting,
Treiber, Helbing 2007, "General lane-changing model MOBIL", b_safe = 4 m/s^2): a
vehicle that becomes the ego's follower because the ego's footprint entered its lane
either brakes harder than ``B_SAFE_MPS2`` (SUMO's acceleration of the step), needs
more than that to stay behind the ego (kinematic demand (v_f - v_ego)^2 / (2 gap)), or
touches the ego. Each such (vehicle, lane entry) pair counts once, however long it lasts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

#: MOBIL's safe-braking limit for the new follower after a lane change, m/s^2
#: (Kesting et al. 2007, Table 1: b_safe = 4 m/s^2).
B_SAFE_MPS2 = 4.0


@dataclass(frozen=True)
class Box:
    """A vehicle footprint: centre (m), yaw (rad CCW from +x), length and width (m)."""

    x_m: float
    y_m: float
    yaw_rad: float
    length_m: float
    width_m: float

    def corners(self) -> list[tuple[float, float]]:
        """The four corners, counter-clockwise from front left."""
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        hl, hw = 0.5 * self.length_m, 0.5 * self.width_m
        return [(self.x_m + c * a - s * b, self.y_m + s * a + c * b)
                for a, b in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw))]


def box_from_front_bumper(x_m: float, y_m: float, yaw_rad: float, length_m: float, width_m: float) -> Box:
    """The footprint of a vehicle whose front-bumper centre (SUMO's position) is (x_m, y_m)."""
    h = 0.5 * length_m
    return Box(x_m - h * math.cos(yaw_rad), y_m - h * math.sin(yaw_rad), yaw_rad, length_m, width_m)


def _separated(a: list[tuple[float, float]], b: list[tuple[float, float]]) -> bool:
    """Separating-axis test for two convex quadrilaterals (True: they do not overlap)."""
    for poly in (a, b):
        for i in range(4):
            x0, y0 = poly[i]
            x1, y1 = poly[(i + 1) % 4]
            nx, ny = y1 - y0, x0 - x1  # edge normal
            pa = [nx * x + ny * y for x, y in a]
            pb = [nx * x + ny * y for x, y in b]
            if max(pa) < min(pb) or max(pb) < min(pa):
                return True
    return False


def _point_segment(px: float, py: float, x0: float, y0: float, x1: float, y1: float
                   ) -> tuple[float, float, float]:
    """Squared distance from a point to a segment and the nearest point on it."""
    dx, dy = x1 - x0, y1 - y0
    den = dx * dx + dy * dy
    t = 0.0 if den <= 0.0 else max(0.0, min(1.0, ((px - x0) * dx + (py - y0) * dy) / den))
    qx, qy = x0 + t * dx, y0 + t * dy
    ex, ey = px - qx, py - qy
    # products, not ``** 2``: CPython's float power calls C pow(), which can differ from
    # x * x in the last bit; the numba kernel multiplies, and the two must agree exactly
    return ex * ex + ey * ey, qx, qy


def box_gap(a: Box, b: Box) -> tuple[float, tuple[float, float], tuple[float, float]]:
    """Distance between two footprints (0 when they overlap), m, and the closest points.

    Returns ``(gap_m, point_on_a, point_on_b)``; for overlapping boxes both points are
    the centre of ``b`` and of ``a`` (no direction: the TTC of an overlap is not defined).
    """
    ca, cb = a.corners(), b.corners()
    if not _separated(ca, cb):
        return 0.0, (a.x_m, a.y_m), (b.x_m, b.y_m)
    best = (math.inf, (0.0, 0.0), (0.0, 0.0))
    # for two disjoint convex polygons the closest pair has a vertex of one of them
    for p_poly, q_poly, p_is_a in ((ca, cb, True), (cb, ca, False)):
        for px, py in p_poly:
            for i in range(4):
                x0, y0 = q_poly[i]
                x1, y1 = q_poly[(i + 1) % 4]
                d2, qx, qy = _point_segment(px, py, x0, y0, x1, y1)
                if d2 < best[0]:
                    best = (d2, (px, py), (qx, qy)) if p_is_a else (d2, (qx, qy), (px, py))
    return math.sqrt(best[0]), best[1], best[2]


def time_to_collision_s(gap_m: float, p_a: tuple[float, float], p_b: tuple[float, float],
                        v_a: tuple[float, float], v_b: tuple[float, float]) -> float:
    """Gap over its closing speed (relative velocity along the closest-point line), s.

    inf when the gap does not close (or is 0: an overlap is a collision, not a TTC).
    """
    if gap_m <= 0.0:
        return math.inf
    ux, uy = (p_b[0] - p_a[0]) / gap_m, (p_b[1] - p_a[1]) / gap_m  # from a towards b
    closing = (v_a[0] - v_b[0]) * ux + (v_a[1] - v_b[1]) * uy
    return gap_m / closing if closing > 1e-3 else math.inf


# Columns of the `nearby_contacts` input, one row per nearby vehicle.
NB_X, NB_Y, NB_COS, NB_SIN, NB_LENGTH, NB_WIDTH, NB_SPEED = range(7)


@njit(cache=True)
def _corners_into(x, y, c, s, length, width, out):
    """`Box.corners` of a box with yaw cosine c and sine s, written into out (4 x 2)."""
    hl, hw = 0.5 * length, 0.5 * width
    for k in range(4):
        a = hl if k == 0 or k == 3 else -hl
        b = hw if k < 2 else -hw
        out[k, 0] = x + c * a - s * b
        out[k, 1] = y + s * a + c * b


@njit(cache=True)
def _axis_separates(poly, ca, cb):
    """True if an edge normal of ``poly`` separates ca and cb (`_separated`'s inner loop)."""
    for i in range(4):
        j = (i + 1) % 4
        nx, ny = poly[j, 1] - poly[i, 1], poly[i, 0] - poly[j, 0]
        amax = bmax = -np.inf
        amin = bmin = np.inf
        for k in range(4):
            pa = nx * ca[k, 0] + ny * ca[k, 1]
            pb = nx * cb[k, 0] + ny * cb[k, 1]
            amax, amin = max(amax, pa), min(amin, pa)
            bmax, bmin = max(bmax, pb), min(bmin, pb)
        if amax < bmin or bmax < amin:
            return True
    return False


@njit(cache=True)
def _gap_of(ca, cb, ax, ay, bx, by):
    """`box_gap` on corner arrays: (gap, closest point on a x, y, on b x, y)."""
    if not (_axis_separates(ca, ca, cb) or _axis_separates(cb, ca, cb)):
        return 0.0, ax, ay, bx, by
    best, pax, pay, pbx, pby = np.inf, 0.0, 0.0, 0.0, 0.0
    for side in range(2):  # vertices of a against b's edges, then of b against a's
        p_poly, q_poly = (ca, cb) if side == 0 else (cb, ca)
        for v in range(4):
            px, py = p_poly[v, 0], p_poly[v, 1]
            for i in range(4):
                j = (i + 1) % 4
                x0, y0, x1, y1 = q_poly[i, 0], q_poly[i, 1], q_poly[j, 0], q_poly[j, 1]
                dx, dy = x1 - x0, y1 - y0
                den = dx * dx + dy * dy
                t = 0.0 if den <= 0.0 else max(0.0, min(1.0, ((px - x0) * dx + (py - y0) * dy) / den))
                qx, qy = x0 + t * dx, y0 + t * dy
                d2 = (px - qx) * (px - qx) + (py - qy) * (py - qy)
                if d2 < best:
                    best = d2
                    if side == 0:
                        pax, pay, pbx, pby = px, py, qx, qy
                    else:
                        pax, pay, pbx, pby = qx, qy, px, py
    return math.sqrt(best), pax, pay, pbx, pby


@njit(cache=True)
def nearby_contacts(ego_x_m, ego_y_m, ego_cos, ego_sin, ego_length_m, ego_width_m, ego_vx_mps, ego_vy_mps, nb):
    """Footprint gap (`box_gap`), time to collision (`time_to_collision_s`) and the centre's
    offset along the ego's heading of every nearby vehicle, in one call.

    Parameters
    ----------
    ego_x_m, ego_y_m, ego_cos, ego_sin, ego_length_m, ego_width_m
        The ego's footprint: centre, m, cosine and sine of its yaw, length and width, m.
    ego_vx_mps, ego_vy_mps
        The ego's velocity, world frame, m/s.
    nb
        One row per vehicle: front-bumper x, y (m), cosine and sine of its yaw, length,
        width (m), speed (m/s) (columns `NB_X` ... `NB_SPEED`).

    Returns
    -------
    ndarray (n, 3)
        Per vehicle: gap (m), time to collision (s, inf when not closing) and the offset
        of its centre ahead of the ego's centre along the ego's heading (m).
    """
    n = nb.shape[0]
    out = np.empty((n, 3))
    ca, cb = np.empty((4, 2)), np.empty((4, 2))
    _corners_into(ego_x_m, ego_y_m, ego_cos, ego_sin, ego_length_m, ego_width_m, ca)
    for i in range(n):
        c, s, length = nb[i, NB_COS], nb[i, NB_SIN], nb[i, NB_LENGTH]
        h = 0.5 * length  # `box_from_front_bumper`
        bx, by = nb[i, NB_X] - h * c, nb[i, NB_Y] - h * s
        _corners_into(bx, by, c, s, length, nb[i, NB_WIDTH], cb)
        gap, pax, pay, pbx, pby = _gap_of(ca, cb, ego_x_m, ego_y_m, bx, by)
        ttc = np.inf
        if gap > 0.0:  # `time_to_collision_s`
            ux, uy = (pbx - pax) / gap, (pby - pay) / gap
            closing = (ego_vx_mps - nb[i, NB_SPEED] * c) * ux + (ego_vy_mps - nb[i, NB_SPEED] * s) * uy
            if closing > 1e-3:
                ttc = gap / closing
        out[i, 0], out[i, 1] = gap, ttc
        out[i, 2] = (bx - ego_x_m) * ego_cos + (by - ego_y_m) * ego_sin
    return out


@dataclass(frozen=True)
class Follower:
    """A vehicle directly behind the ego in a lane the ego's footprint overlaps."""

    vehicle_id: str
    lane_offset: int  # its lane relative to the ego's SUMO lane (+1 = left)
    gap_m: float  # footprint gap to the ego, m
    speed_mps: float
    accel_mps2: float  # SUMO's acceleration of the last step (negative = braking)


def braking_demand_mps2(gap_m: float, follower_speed_mps: float, ego_speed_mps: float) -> float:
    """Constant deceleration the follower needs to match the ego's speed within the gap, m/s^2.

    (v_f - v_ego)^2 / (2 gap) when closing (kinematics, ego at constant speed); 0 when
    not closing; inf when the gap is gone.
    """
    closing = follower_speed_mps - ego_speed_mps
    if closing <= 0.0:
        return 0.0
    if gap_m <= 0.0:
        return math.inf
    return closing * closing / (2.0 * gap_m)


def footprint_lanes(lat_offset_m: float, half_span_m: float, lane_width_m: float) -> frozenset[int]:
    """Lanes (relative to the ego's lane, +1 = left) a lateral span overlaps.

    ``lat_offset_m`` is the span's centre from the ego lane's centre line (left > 0),
    ``half_span_m`` its half width; lanes are ``lane_width_m`` wide, so lane d covers
    ``[(d - 1/2) w, (d + 1/2) w]``.
    """
    if lane_width_m <= 0.0:
        return frozenset({0})
    lo = math.ceil((lat_offset_m - half_span_m) / lane_width_m - 0.5)
    hi = math.floor((lat_offset_m + half_span_m) / lane_width_m + 0.5)
    return frozenset(range(lo, hi + 1)) | {0}


@dataclass
class ConflictTracker:
    """Counts lane entries that break the safe-braking rule, once per (vehicle, entry).

    Feed it every step with the ego's footprint lanes (`footprint_lanes`, relative to
    its SUMO lane), SUMO's lane index of the ego, its edge and speed, and its followers.
    A follower is *cut in on* when it is behind the ego in a lane the footprint newly
    overlaps (that lane was not overlapped a step ago, the lanes compared on the same
    edge after the ego's own lane index change); it stays so while it remains behind in
    an overlapped lane. A conflict is counted the first step a cut-in-on follower
    brakes harder than ``b_safe_mps2``, needs more than that (`braking_demand_mps2`) or
    touches the ego.
    """

    b_safe_mps2: float = B_SAFE_MPS2
    _prev: tuple[str, int, frozenset[int]] | None = None
    _cut_in_on: dict[str, bool] = field(default_factory=dict)  # vehicle id -> conflict counted

    def step(self, edge_id: str, lane_index: int, lanes: frozenset[int], ego_speed_mps: float,
             followers: list[Follower]) -> int:
        """Conflicts that start at this step (0 or more)."""
        entered: frozenset[int] = frozenset()
        if self._prev is not None and self._prev[0] == edge_id:
            # the previous step's lanes, relative to the ego's lane now
            before = {d + self._prev[1] - lane_index for d in self._prev[2]}
            entered = frozenset(lanes - before)
        self._prev = (edge_id, lane_index, lanes)
        behind = {f.vehicle_id: f for f in followers if f.lane_offset in lanes}
        self._cut_in_on = {vid: done for vid, done in self._cut_in_on.items() if vid in behind}
        for f in behind.values():
            if f.lane_offset in entered and f.vehicle_id not in self._cut_in_on:
                self._cut_in_on[f.vehicle_id] = False
        started = 0
        for vid, done in self._cut_in_on.items():
            if done:
                continue
            f = behind[vid]
            decel = -f.accel_mps2 if math.isfinite(f.accel_mps2) else 0.0
            demand = braking_demand_mps2(f.gap_m, f.speed_mps, ego_speed_mps)
            if decel > self.b_safe_mps2 or demand > self.b_safe_mps2 or f.gap_m <= 0.0:
                self._cut_in_on[vid] = True
                started += 1
        return started
