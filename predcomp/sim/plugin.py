"""Hand one vehicle of your own TraCI / libsumo script to predcomp.

Your loop keeps control of the simulation; predcomp takes over one vehicle when it
departs and replaces SUMO's driver model for it with the nonlinear plant and the
controller stack. Call `TakeOver.step` once after every ``simulationStep()``::

    import libsumo as traci          # or: import traci
    from predcomp.sim.plugin import TakeOver

    traci.start(["sumo", "-c", "my.sumocfg", "--step-length", "0.05"])
    ego = TakeOver(traci, "veh0", "my_takeover.toml")
    while traci.simulation.getMinExpectedNumber() > 0 and not ego.outcome:
        traci.simulationStep()
        ego.step()
    ego.trace()                      # the trace.csv columns as a DataFrame

The scenario file gives the ego's vehicle (preset or vehicle file), speed, controller
settings and model mismatch exactly as for `predcomp run`, and names the running
simulation's net (``net`` or ``sumocfg``: the reference path is built from it); its route and
duration only bound the wait for the vehicle (the route is the vehicle's own, the loop
is yours). The outcomes are the CLI's: ``route_end`` when the vehicle reaches the end of
its route, ``no_ego`` when it does not appear within ``duration_s`` (or the simulation
has no vehicles left to insert); times in reasons are the trace's clock (0 at the take-over).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd

from predcomp.errors import SumoError, UsageError
from predcomp.scenario import Scenario, load_scenario
from predcomp.sim.records import TRACE_COLUMNS, Outcome
from predcomp.sim.session import EgoSession, taken_over_driver


class TakeOver:
    """predcomp driving one vehicle of a simulation that the caller owns.

    Parameters
    ----------
    api
        The running ``libsumo`` or ``traci`` module (or a ``traci.Connection``).
    vehicle_id
        The vehicle to drive; taken over when it departs.
    scenario
        A scenario file or a loaded `Scenario` with the ego's settings.
    controller
        A controller stack name, ``"module:factory(k=v)"``, a factory or an object with
        ``step(state, ref, time_s)``, as for `predcomp.sim.cosim.run_scenario`.
    estimators
        Estimators by kind for the compensated stacks (as for `run_scenario`).
    """

    def __init__(self, api: Any, vehicle_id: str, scenario: str | Path | Scenario,
                 controller: Any = "mpc", estimators: dict | None = None):
        from predcomp.sim.sumo_bridge import SumoBridge

        self.scenario = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
        self.controller = controller
        self.estimators = estimators
        self.sim = SumoBridge.attach(api)
        step_s = self.sim.options.step_length_s
        period_s = self.scenario.control_period_s
        if abs(step_s - period_s) > 1e-9:
            # SUMO's default step is 1 s; the plant and controller run at the control period
            raise UsageError(
                f"the simulation steps {step_s:g} s but predcomp drives at the scenario's "
                f"control_period_s {period_s:g} s: start SUMO with "
                f'"--step-length", "{period_s:g}" (or <step-length value="{period_s:g}"/> '
                f"in the .sumocfg's <time> section)")
        vehicle = self.scenario.ego.vehicle_params
        self.sim.adopt_ego(vehicle_id, length_m=vehicle.length_m, width_m=vehicle.width_m)
        self.vehicle_id = vehicle_id
        self.session: EgoSession | None = None
        self.outcome: Outcome | None = None
        self._api = api
        self._waited_steps = 0  # SUMO steps seen before the take-over

    def step(self) -> Outcome | None:
        """Account for the step SUMO just made and drive the vehicle through the next one.

        Returns
        -------
        Outcome or None
            Set once the vehicle's run ended (collision, off road, divergence, ...);
            after that predcomp no longer moves the vehicle.
        """
        if self.outcome is not None:
            return self.outcome
        try:
            report = self.sim.after_step()
            if self.session is None:
                self._try_take_over()
                if self.session is None:
                    ended = self._never_appeared()
                    if ended is None:
                        return None
                    self.outcome = ended
                    self.sim.close()
                    return ended
                return None
            ended = self.session.check(report) or self.session.drive(self.sim.ego_observation())
        except SumoError as exc:
            ended = self._arrived_unreported() or Outcome("sumo_error", str(exc))
        if ended is not None:
            self.outcome = ended
            self.sim.close()  # lets go of the simulation, does not close it
        return ended

    def _try_take_over(self) -> None:
        driver = taken_over_driver(self.sim, self.scenario, self.controller, self.estimators)
        if driver is not None:
            self.sim.push_ego(*driver.front_bumper_pose())
            self.session = EgoSession(self.sim, driver, self.vehicle_id)

    def _arrived_unreported(self) -> Outcome | None:
        """`route_end` when SUMO fails on the vehicle while the plant is at its route's end:
        SUMO removed it without listing it as arrived, or still lists it with invalid values
        (-2^30) while it leaves (both seen after an earlier simulation in the same process)."""
        session = self.session
        if session is None:
            return None
        from predcomp.vehicle import plant

        if session._at_route_end(float(session.driver.state[plant.IVX])):
            return Outcome("route_end", f"the ego reached the end of its route at "
                                        f"t = {session.driver.time_s:.2f} s")
        return None

    def _never_appeared(self) -> Outcome | None:
        """`no_ego` once the vehicle cannot appear any more (as `predcomp run` says it)."""
        self._waited_steps += 1
        vid = self.vehicle_id
        if self._waited_steps >= self.scenario.steps:
            return Outcome("no_ego", f"vehicle '{vid}' did not appear on the road within "
                                     f"{self.scenario.duration_s:g} s")
        with self.sim._translate("count the vehicles still expected"):  # SumoError on failure
            expected = int(self._api.simulation.getMinExpectedNumber())
        if expected == 0:
            return Outcome("no_ego", f"vehicle '{vid}' did not appear: the simulation has no "
                                     f"vehicles left to insert (SUMO time {self.sim.time_s():g} s)")
        return None

    def trace(self) -> pd.DataFrame:
        """One row per step driven so far (the trace.csv columns; none before the take-over)."""
        if self.session is None:
            return pd.DataFrame(columns=list(TRACE_COLUMNS))
        return self.session.trace()
