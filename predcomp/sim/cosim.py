"""The co-simulation loop: SUMO traffic and the external ego plant advance together.

`run_scenario` starts SUMO with the scenario's traffic, adds the ego (or takes over the
scenario's vehicle once it departs), and per step reads the ego's surroundings, drives it
one step (`predcomp.sim.session.EgoSession`: the driver, the pose pushed into SUMO) and
steps SUMO, until the duration is over or an outcome ends the run early (collision, off
road, plant divergence, repeated QP failure, SUMO error); then it computes the run's
metrics. The loop only produces records; `predcomp.experiments.results` writes them.
"""

from __future__ import annotations

import math
import subprocess
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from predcomp.control.controller_spec import controller_label
from predcomp.errors import SumoError
from predcomp.scenario import Scenario
from predcomp.sim.driver import EgoDriver, make_driver
from predcomp.sim.metrics import interaction_metrics, maneuver_window_metrics, tracking_metrics
from predcomp.sim.records import COMPLETED, TRACE_COLUMNS, Outcome, ego_trace_sha256
from predcomp.sim.session import EGO_ID, STALL_TIME_S, EgoSession, taken_over_driver
from predcomp.sim.watch import Watcher


@dataclass
class RunResult:
    """What `run_scenario` returns: the trace (one row per step) and the metrics.

    Watched in sumo-gui, also the `Watcher` (frames, screenshots) and, when its window was
    left open, the sumo-gui process (``window``: wait for the user to close it, or kill it).
    """

    trace: pd.DataFrame
    metrics: dict
    outcome: Outcome
    sumo_command: list[str] = field(default_factory=list)
    watcher: Watcher | None = None
    window: subprocess.Popen | None = None


def _wait_for_take_over(sim, scenario: Scenario, controller: Any,
                        estimators: dict | None = None) -> EgoDriver:
    """Adopt the scenario's vehicle and step SUMO until it can be driven (<= duration_s)."""
    vehicle = scenario.ego.vehicle_params
    sim.adopt_ego(scenario.ego.take_over, length_m=vehicle.length_m, width_m=vehicle.width_m)
    for _ in range(scenario.steps):
        driver = taken_over_driver(sim, scenario, controller, estimators)
        if driver is not None:
            return driver
        sim.step()
    raise _NoEgo(f"vehicle '{scenario.ego.take_over}' did not appear on the road within "
                 f"{scenario.duration_s:g} s")


def maneuver_end_m(scenario: Scenario) -> float | None:
    """The scripted manoeuvre's length (X at its end, from its start), m; None: lane keeping."""
    from predcomp.road.reference import DoubleLaneChange

    ref = scenario.reference
    if ref.maneuver == "double_lane_change":
        return DoubleLaneChange(0.0, ref.amplitude_scale).end_s_m
    return ref.length_m if ref.maneuver == "lane_change" else None


def run_scenario(scenario: Scenario, controller: Any = "mpc", *, seed: int | None = None,
                 gui: bool = False, backend: str | None = None,
                 estimators: dict | None = None, stall_time_s: float = STALL_TIME_S,
                 watch: Watcher | None = None) -> RunResult:
    """Run one scenario with one controller stack in SUMO.

    Parameters
    ----------
    scenario
        A validated scenario (a new ego on its route, or plugin mode: a vehicle of a
        foreign ``.sumocfg`` taken over when it departs; the duration counts from then).
    controller
        A controller stack name (`predcomp.control.controllers.CONTROLLERS`), a user's
        controller as ``"module:factory(k=v)"`` (`predcomp.control.controller_spec`), a
        factory called with the scenario's `predcomp.control.external.ControllerSetup`, or an
        object with ``step(state, ref, time_s)``
        (`predcomp.control.external.SteeringController`).
    seed
        SUMO seed; the scenario's when None.
    gui
        Watch the run in sumo-gui (TraCI backend), as the default `Watcher` shows it
        (real time, window left open at the end) unless ``watch`` is given.
    backend
        ``"libsumo"`` or ``"traci"``; libsumo unless ``gui``.
    estimators
        Estimators by kind (``"elm"``, ``"bp"``, ``"linear"``) for the compensated stacks:
        predcomp models (`predcomp.learning.estimators.EstimatorModel`) or objects of the
        `predcomp.control.external.Estimator` protocol; else the scenario's ``[estimator]
        model_file``.
    stall_time_s
        How long the ego may stand still outside a queue before the run ends
        ``stalled``, s (`STALL_TIME_S`).
    watch
        How to show the run in sumo-gui (`predcomp.sim.watch.Watcher`); given, implies ``gui``.

    Returns
    -------
    RunResult
        Trace and metrics; expected failures (collision, off road, divergence,
        repeated QP failure, SUMO errors) end the run early with their outcome.
    """
    from predcomp.sim.sumo_bridge import SumoBridge, SumoOptions
    from predcomp.sim.traffic import plan_traffic

    seed = scenario.seed if seed is None else seed
    driver = None if scenario.ego.take_over else make_driver(scenario, controller,
                                                             estimators=estimators)
    gui = gui or watch is not None
    if gui and watch is None:
        watch = Watcher()
    options = SumoOptions(step_length_s=scenario.control_period_s, seed=seed,
                          lateral_resolution_m=scenario.sumo.lateral_resolution_m, gui=gui,
                          gui_quit_on_end=watch.settings.quit_at_end if watch is not None else True,
                          extra_args=watch.settings.sumo_args() if watch is not None else ())
    outcome = Outcome(COMPLETED, f"ran the full {scenario.duration_s:g} s")
    command: list[str] = []
    session: EgoSession | None = None
    sumo_s = observe_s = 0.0
    loop_s = math.nan  # wall time of the stepping loop alone (no start-up), s
    wall0 = time.perf_counter()
    sim = None
    workdir = tempfile.TemporaryDirectory(prefix="predcomp-run-")
    try:
        plan = plan_traffic(scenario, Path(workdir.name), seed)
        sim = SumoBridge.start(scenario.net_file, options, route_files=plan.route_files,
                               additional_files=plan.additional_files, sumocfg=scenario.sumocfg,
                               backend=backend)
        command = sim.command_line()
        if driver is None:
            driver = _wait_for_take_over(sim, scenario, controller, estimators)
        else:
            ego = scenario.ego
            sim.add_ego(EGO_ID, list(ego.route), ego.start_lane, ego.start_pos_m, ego.speed_mps,
                        driver.vehicle.length_m, driver.vehicle.width_m)
        sim.push_ego(*driver.front_bumper_pose())
        sim.step()
        plan.on_start(sim)
        session = EgoSession(sim, driver, scenario.ego.take_over or EGO_ID, stall_time_s=stall_time_s)
        if watch is not None:
            watch.begin(sim, session.ego_id, scenario.ego.speed_mps * scenario.mpc.horizon_steps
                        * scenario.control_period_s)
        loop0 = time.perf_counter()
        for _ in range(scenario.steps):
            t0 = time.perf_counter()
            obs = sim.ego_observation()
            observe_s += time.perf_counter() - t0
            plan.on_step(sim, obs)
            ended = session.drive(obs)
            if ended is None:
                if watch is not None:
                    watch.show(sim, session.driver.controller, session.driver.front_bumper_pose()[:2])
                t0 = time.perf_counter()
                report = sim.step()
                sumo_s += time.perf_counter() - t0
                ended = session.check(report)
                if watch is not None:
                    watch.pace(sim)
            if ended is not None:
                outcome = ended
                break
        loop_s = time.perf_counter() - loop0
    except SumoError as exc:
        if sim is not None and sim.gui_closed():  # the user closed the window: not SUMO's failure
            outcome = Outcome("gui_closed", f"sumo-gui's window was closed at t = {sim.time_s():.2f} s; "
                                            "the run stopped there")
        else:
            outcome = Outcome("sumo_error", str(exc))
    except _NoEgo as exc:
        outcome = Outcome("no_ego", str(exc))
    finally:
        if sim is not None:
            sim.close()
            if session is not None:
                # after close: SUMO flushes its message log (the warnings) when it ends
                session.attribute_emergency_brakes(sim.emergency_brakes())
        workdir.cleanup()
    wall_s = time.perf_counter() - wall0
    trace = session.trace() if session is not None else pd.DataFrame(columns=list(TRACE_COLUMNS))
    counters = session.counters if session is not None else {
        "ego_collisions": 0, "teleports": 0, "sumo_collisions": 0, "sumo_unplaced_steps": 0}
    steps = max(len(trace), 1)
    maneuver = session.driver.maneuver_outcome() if session is not None else (None, math.nan)
    settings = getattr(session.driver, "settings_record", None) if session is not None else None
    metrics = {
        "status": outcome.status, "reason": outcome.reason, "scenario": scenario.name,
        "road_type": scenario.road_type, "controller": controller_label(controller), "seed": seed,
        **tracking_metrics(trace, scenario.control_period_s, scenario.reference.station_x_m),
        **maneuver_window_metrics(trace, scenario.control_period_s, maneuver_end_m(scenario)),
        **interaction_metrics(trace),
        "ego_trace_sha256": ego_trace_sha256(trace),
        # the controller settings file in force and the values it gave (`predcomp.control.settings`)
        **(settings or {"settings_file": "none", "settings_values": ""}),
        # the scripted manoeuvre in traffic: started how long after its schedule, s (NaN:
        # none or never), and whether it started at all (None: the scenario has none)
        "maneuver_wait_s": maneuver[1],
        "maneuver_started": maneuver[0],
        "wall_s": wall_s,
        "realtime_factor": (len(trace) * scenario.control_period_s / wall_s) if wall_s > 0 else math.nan,
        "loop_realtime_factor": len(trace) * scenario.control_period_s / loop_s if loop_s > 0 else math.nan,
        **counters,
        # steps on which the compensation was faded (features outside the training envelope)
        "comp_gated_steps": int((trace["comp_gate"].to_numpy(dtype=float) < 1.0).sum()),
        "sumo_step_ms": 1e3 * sumo_s / steps,
        # reading SUMO's view of the ego and pushing its pose back (SUMO's moveToXY mapping)
        "observe_step_ms": 1e3 * observe_s / steps,
        "push_step_ms": 1e3 * (session.push_s if session is not None else 0.0) / steps,
        "ego_step_ms": 1e3 * (session.ego_s if session is not None else 0.0) / steps,
        **{f"{part}_step_ms": 1e3 * cost / steps
           for part, cost in (driver.cost_s.items() if driver is not None else ())},
    }
    return RunResult(trace=trace, metrics=metrics, outcome=outcome, sumo_command=command,
                     watcher=watch, window=sim.window if sim is not None else None)


class _NoEgo(Exception):
    """The vehicle to take over never appeared (a run outcome, not an error)."""
