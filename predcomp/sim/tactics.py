"""Tactical decisions in traffic: the safe following speed, and lane choice.

`safe_following_speed_mps` is the ego's speed cap behind a leader (Krauss model), and
`following_accel_mps2` the acceleration demand that adopts it within one control period,
as SUMO's own Krauss drivers do. `leaders_to_follow` says which vehicles count as
leaders: the same-lane leader, and — where the ego's planned path (scripted manoeuvre,
lane change, the lane-centre path leaving an ending lane) puts its body into an adjacent
lane within the look-ahead — that lane's leader, and its rear vehicle when the gap
behind is not safe (the ego then yields: it falls in behind it; gap acceptance).
Lane choice is a pure decision on SUMO's view of the ego's surroundings (`EgoObservation`): change
left when the leader is markedly slower than the ego's cruise speed and close, and
both gaps in the left lane are safe; change back right once the right lane is free
of slow traffic and its gaps are safe. The decision is turned into a smooth lane
change reference by the driver (`predcomp.road.course.Course.with_lane_change`).

A scripted manoeuvre (lane change, DLC) that enters a lane waits, unless the scenario
marks it forced, until `entry_gaps_ok`: MOBIL's safe-braking criterion with Krauss
drivers at the predicted entry (the driver postpones it, `predcomp.sim.driver.EgoDriver`).

Overtaking gap acceptance follows the usual time-gap form (e.g. the safe-gap criterion of
Gipps 1986 and MOBIL, Kesting et al. 2007, in its simplest deterministic reading):
a gap is safe when it exceeds a standstill distance, a time headway at the rear
vehicle's speed and the distance closed during a reaction/merge time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from predcomp.sim.interaction import B_SAFE_MPS2

LEFT, STAY, RIGHT = 1, 0, -1
# SUMO's passenger-car defaults (vType decel, minGap, tau), assumed for the ego and leaders.
DEFAULT_DECEL_MPS2 = 4.5
DEFAULT_MIN_GAP_M = 2.5
DEFAULT_REACTION_S = 1.0
# The ego stops yielding to a vehicle in the lane its path enters this long before the entry, s.
YIELD_COMMIT_S = 2.0


def safe_following_speed_mps(gap_m: float, leader_speed_mps: float, *,
                             decel_mps2: float = DEFAULT_DECEL_MPS2,
                             leader_decel_mps2: float = DEFAULT_DECEL_MPS2,
                             reaction_s: float = DEFAULT_REACTION_S,
                             min_gap_m: float = DEFAULT_MIN_GAP_M) -> float:
    """Highest speed from which the ego can still stop behind a braking leader, m/s.

    Krauss's safe speed (S. Krauss, Microscopic modeling of traffic flow, 1998;
    SUMO's Krauss model): driving ``v τ`` during the reaction time and braking at
    ``b`` must fit into the gap plus the leader's own braking distance,
    ``v τ + v²/(2b) <= g + v_l²/(2 b_l)``, so
    ``v_safe = −τ b + sqrt((τ b)² + 2 b g + b v_l² / b_l)`` with g the bumper gap less
    the standstill gap. A target, not a one-step cap (SUMO's ``getFollowSpeed`` moves
    at most one step of braking from the current speed, too slow as a plant target).
    """
    g = max(0.0, gap_m - min_gap_m)
    b, tau = decel_mps2, reaction_s
    return -tau * b + math.sqrt((tau * b) ** 2 + 2.0 * b * g + b * leader_speed_mps**2 / leader_decel_mps2)


def following_accel_mps2(gap_m: float, speed_mps: float, leader_speed_mps: float, dt_s: float, *,
                         leader_decel_mps2: float = DEFAULT_DECEL_MPS2,
                         decel_mps2: float = DEFAULT_DECEL_MPS2,
                         reaction_s: float = DEFAULT_REACTION_S,
                         min_gap_m: float = DEFAULT_MIN_GAP_M) -> float:
    """Acceleration demand that reaches Krauss's safe speed within one control period, m/s^2.

    SUMO's Krauss update is ``v(t + dt) = min(v + a dt, v_safe, ...)`` (Krauss 1998; SUMO
    MSCFModel_Krauss): a driver adopts the safe speed in one step. The ego's plant cannot
    jump, so the demand ``(v_safe - v) / dt`` goes to its speed controller as an upper
    bound on the acceleration (`predcomp.vehicle.plant.Plant.step` ``accel_limit_mps2``), bounded
    there by the vehicle's brakes. A speed *target* tracked by the PI controller
    (1/s gain) braked at only ``v - v_safe`` m/s^2 and lagged the safe speed by ~1 s,
    the whole reaction time Krauss's formula budgets for.

    Parameters
    ----------
    gap_m
        Bumper gap to the leader, m (negative: the leader is not yet ahead, g = 0).
    speed_mps, leader_speed_mps
        Ego and leader speed, m/s.
    dt_s
        Control period, s.
    leader_decel_mps2, decel_mps2, reaction_s, min_gap_m
        As in `safe_following_speed_mps`; the leader's decel from its SUMO vType.
    """
    if not dt_s > 0:
        raise ValueError(f"dt_s must be > 0, got {dt_s}")
    v_safe = safe_following_speed_mps(gap_m, leader_speed_mps, decel_mps2=decel_mps2,
                                      leader_decel_mps2=leader_decel_mps2, reaction_s=reaction_s,
                                      min_gap_m=min_gap_m)
    return (v_safe - speed_mps) / dt_s


def lane_entries_m(ahead_m: np.ndarray, shift_m: np.ndarray, lane_width_m: float,
                   half_width_m: float) -> tuple[float, float]:
    """Where a planned lateral path first puts the ego's body into the left / right lane, m.

    Parameters
    ----------
    ahead_m
        Distances ahead along the path, m (increasing, first 0).
    shift_m
        Planned lateral position of the ego's centre at ``ahead_m``, relative to the
        centre of the lane it is on now, m (left positive).
    lane_width_m
        Width of that lane, m.
    half_width_m
        Half the ego's width, m.

    Returns
    -------
    (left_m, right_m)
        Distance ahead where the body crosses that lane line (|shift| > w/2 - half
        width); inf where it does not within ``ahead_m``.
    """
    edge = 0.5 * lane_width_m - half_width_m
    ahead = np.asarray(ahead_m, dtype=float)
    shift = np.asarray(shift_m, dtype=float)
    out = []
    for inside in (shift > edge, shift < -edge):
        k = np.flatnonzero(inside)
        out.append(float(ahead[k[0]]) if k.size else math.inf)
    return out[0], out[1]


def lane_entries_now_m(shift_m: float, lane_width_m: float, half_width_m: float) -> tuple[float, float]:
    """`lane_entries_m` of the current station alone (``ahead_m = [0]``), without arrays:
    the loop's lane-keeping case on every step. (0 where the body is over that lane line
    already, else inf), m."""
    edge = 0.5 * lane_width_m - half_width_m
    return (0.0 if shift_m > edge else math.inf), (0.0 if shift_m < -edge else math.inf)


def leaders_to_follow(obs, speed_mps: float, left_entry_m: float, right_entry_m: float,
                      ego_length_m: float, policy: OvertakePolicy | None = None,
                      commit_s: float = YIELD_COMMIT_S, *, yield_left_entry_m: float = math.inf,
                      yield_right_entry_m: float = math.inf) -> list:
    """The vehicles the ego must keep a safe following distance to, as `Neighbour` s.

    SUMO's same-lane leader always counts. For an adjacent lane the planned path enters
    (`lane_entries_m`): its leader counts. Where the entry is a forced one the ego may
    yield for (``yield_*_entry_m``: an ending lane's blend into the next), that lane's
    rear vehicle counts too when the gap behind the ego is not safe (`gap_is_safe`) and
    the entry is still more than ``commit_s`` at the ego's speed ahead: it is given a negative gap (the ego's front is behind its rear
    only after it passed: g = 0 in Krauss's formula), so the ego slows below its speed and
    lets it pass before moving over (yield / gap acceptance). Closer to the entry the
    path is committed (its lateral course is fixed in space): braking then would only
    slow the ego down in front of that vehicle.

    Parameters
    ----------
    obs
        SUMO's view of the ego (`predcomp.sim.sumo_bridge.EgoObservation`).
    speed_mps
        Ego speed, m/s.
    left_entry_m, right_entry_m
        From `lane_entries_m` (inf: the path does not enter that lane).
    yield_left_entry_m, yield_right_entry_m
        The same for the part of the path the ego yields for (inf: none). Not for a
        scripted manoeuvre (fixed in space and time: slowing down does not let anyone
        pass before it, and it made SUMO's cooperative followers slow down with the ego)
        nor an overtaking (its gaps were accepted when it started).
    ego_length_m
        Ego length, m.
    policy
        Gap acceptance thresholds (default `OvertakePolicy()`).
    commit_s
        Time before the entry after which the ego no longer yields, s.
    """
    from predcomp.sim.sumo_bridge import Neighbour

    policy = policy if policy is not None else OvertakePolicy()
    out = [obs.leader] if obs.leader.present else []
    for entry, forced, lead, rear in (
            (left_entry_m, yield_left_entry_m, obs.left_leader, obs.left_follower),
            (right_entry_m, yield_right_entry_m, obs.right_leader, obs.right_follower)):
        if lead.present and min(entry, forced) < math.inf:
            out.append(lead)
        if (rear.present and math.inf > forced > max(speed_mps, 0.0) * commit_s
                and not gap_is_safe(rear.gap_m, rear.speed_mps, speed_mps, policy)):
            out.append(Neighbour(rear.vehicle_id, -(max(rear.gap_m, 0.0) + ego_length_m), rear.speed_mps))
    return out


@dataclass(frozen=True)
class OvertakePolicy:
    """Thresholds of the overtaking decision (SI units).

    Attributes
    ----------
    speed_gain_mps
        Overtake only a leader at least this much slower than the cruise speed.
    trigger_headway_s
        ... and closer than this time gap at the ego's speed (plus the standstill gap).
    safe_headway_s
        Time headway a gap must offer at the rear vehicle's speed.
    closing_time_s
        Time over which a closing speed must not eat up the gap.
    standstill_gap_m
        Minimum bumper-to-bumper distance of any accepted gap.
    lane_change_duration_s, min_lane_change_length_m
        The lane change manoeuvre: length = max(min length, speed × duration).
    pass_time_s
        Time in the left lane an overtaking is planned for (the left lane must go on along
        the route for both lane changes and this time at the ego's speed).
    """

    speed_gain_mps: float = 2.0
    trigger_headway_s: float = 3.0
    safe_headway_s: float = 1.0
    closing_time_s: float = 3.0
    standstill_gap_m: float = 5.0
    lane_change_duration_s: float = 4.0
    min_lane_change_length_m: float = 40.0
    pass_time_s: float = 10.0

    def lane_change_length_m(self, speed_mps: float) -> float:
        return max(self.min_lane_change_length_m, speed_mps * self.lane_change_duration_s)

    def overtake_room_m(self, speed_mps: float) -> float:
        """Road the whole overtaking needs in the left lane, m: the change over, the pass
        (``pass_time_s`` at the ego's speed), the change back."""
        return 2.0 * self.lane_change_length_m(speed_mps) + speed_mps * self.pass_time_s


def gap_is_safe(gap_m: float, rear_speed_mps: float, front_speed_mps: float,
                policy: OvertakePolicy) -> bool:
    """True if a gap of ``gap_m`` between a rear and a front vehicle may be entered.

    ``gap_m`` is inf when there is no vehicle (always safe); a missing speed counts
    as the other vehicle's.
    """
    if gap_m == float("inf"):
        return True
    if rear_speed_mps != rear_speed_mps:  # NaN: the slot is empty on that side
        rear_speed_mps = front_speed_mps
    if front_speed_mps != front_speed_mps:
        front_speed_mps = rear_speed_mps
    closing = max(0.0, rear_speed_mps - front_speed_mps)
    needed = (policy.standstill_gap_m + policy.safe_headway_s * rear_speed_mps
              + closing * policy.closing_time_s)
    return gap_m >= needed


def entry_gaps_ok(leader, follower, speed_mps: float, entry_time_s: float, *,
                  b_safe_mps2: float = B_SAFE_MPS2, min_gap_m: float = DEFAULT_MIN_GAP_M) -> bool:
    """MOBIL's safety criterion (Kesting, Treiber, Helbing 2007: the new follower must not
    have to brake harder than b_safe) for a scripted manoeuvre entering a lane, with
    SUMO's Krauss car following as the drivers' model: true if, at the predicted entry
    ``entry_time_s`` from now (all speeds held), the lane's follower is at least
    ``min_gap_m`` plus its reaction time's travel behind the ego (Krauss's and Gipps's
    safe distance at equal speeds) and reaches its Krauss safe speed behind it
    (`safe_following_speed_mps`) within its reaction time braking at most
    ``b_safe_mps2``; and so is the ego behind the lane's leader.

    ``leader`` / ``follower`` are that lane's neighbours (`predcomp.sim.sumo_bridge.Neighbour`;
    an empty slot is always safe). Gaps are bumper to bumper, m; speeds m/s.
    """
    for nb, rear_is_ego in ((leader, True), (follower, False)):
        if not nb.present or not math.isfinite(nb.gap_m):
            continue
        other = nb.speed_mps if math.isfinite(nb.speed_mps) else speed_mps
        rear, front = (speed_mps, other) if rear_is_ego else (other, speed_mps)
        gap = nb.gap_m + (front - rear) * max(entry_time_s, 0.0)
        if gap < min_gap_m + DEFAULT_REACTION_S * rear:
            return False
        v_safe = safe_following_speed_mps(gap, front, min_gap_m=min_gap_m)
        if (rear - v_safe) / DEFAULT_REACTION_S > b_safe_mps2:
            return False
    return True


def room_ahead_m(s_m: np.ndarray, lanes_left: np.ndarray, from_s_m: float, lanes_needed: int) -> float:
    """Distance from ``from_s_m`` to where the route has fewer than ``lanes_needed`` lanes
    left of the lane-centre path, m (inf if it never has).

    Parameters
    ----------
    s_m
        Arc length of the lane-centre path samples, m (increasing).
    lanes_left
        Lanes left of the path's lane at each sample (lanes of the edge - 1 - its index).
    from_s_m
        Where to look from, m.
    lanes_needed
        Lanes the ego needs left of the lane-centre path (1: overtaking in the next lane).
    """
    ahead = np.flatnonzero((s_m >= from_s_m) & (lanes_left < lanes_needed))
    return float(s_m[ahead[0]] - from_s_m) if ahead.size else math.inf


def decide(obs, speed_mps: float, cruise_speed_mps: float, home_lane: int,
           policy: OvertakePolicy, *, left_room_m: float = math.inf,
           must_return: bool = False) -> int:
    """Lane change wanted now: `LEFT`, `RIGHT` or `STAY`.

    Parameters
    ----------
    obs
        SUMO's view of the ego (`predcomp.sim.sumo_bridge.EgoObservation`).
    speed_mps, cruise_speed_mps
        The ego's speed and its free-flow speed target, m/s.
    home_lane
        Lane index the ego returns to after overtaking (its start lane).
    policy
        Thresholds.
    left_room_m
        How far the lane left of the ego goes on along its route, m: no overtaking that
        would not fit (`OvertakePolicy.overtake_room_m`) — e.g. a lane that leaves the
        route at an exit, or ends.
    must_return
        The ego's lane ends (or leaves the route) soon: change right as soon as the gaps
        are safe, slow leader or not.
    """
    if not obs.on_road or obs.lane_index < 0:
        return STAY
    if must_return and obs.lane_index > home_lane:
        ahead, behind = obs.right_leader, obs.right_follower
        if (gap_is_safe(ahead.gap_m, speed_mps, ahead.speed_mps, policy)
                and gap_is_safe(behind.gap_m, behind.speed_mps, speed_mps, policy)):
            return RIGHT
        return STAY
    lead = obs.leader
    slow_leader = (lead.present and lead.speed_mps < cruise_speed_mps - policy.speed_gain_mps
                   and lead.gap_m < policy.standstill_gap_m + policy.trigger_headway_s * speed_mps)
    if (slow_leader and obs.lane_index + 1 < obs.lane_count
            and left_room_m >= policy.overtake_room_m(speed_mps)):
        ahead, behind = obs.left_leader, obs.left_follower
        if (gap_is_safe(ahead.gap_m, speed_mps, ahead.speed_mps, policy)
                and gap_is_safe(behind.gap_m, behind.speed_mps, speed_mps, policy)
                and not (ahead.present and ahead.speed_mps < cruise_speed_mps - policy.speed_gain_mps
                         and ahead.gap_m < lead.gap_m + 20.0)):
            return LEFT
        return STAY
    if obs.lane_index > home_lane and not slow_leader:
        ahead, behind = obs.right_leader, obs.right_follower
        right_is_slow = (ahead.present and ahead.speed_mps < cruise_speed_mps - policy.speed_gain_mps
                         and ahead.gap_m < 2.0 * policy.trigger_headway_s * speed_mps)
        if (not right_is_slow and gap_is_safe(ahead.gap_m, speed_mps, ahead.speed_mps, policy)
                and gap_is_safe(behind.gap_m, behind.speed_mps, speed_mps, policy)):
            return RIGHT
    return STAY
