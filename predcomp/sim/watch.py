"""Watching a run in sumo-gui: playback speed, the view on the ego, the controller's paths, frames.

`WatchSettings` says how a run is shown; `Watcher` shows it, one call per SUMO step of
the loop (`predcomp.sim.cosim.run_scenario`). It follows the ego at a width that shows its
lane, draws the controller's paths of the step (`predcomp.control.controllers.PLAN_PATHS`:
the reference ahead over the MPC's horizon, the MPC's predicted path and, for a compensated
stack, the path of the learned correction) as SUMO polygons and moves them every step,
saves screenshots through sumo-gui, and paces the loop to the chosen multiple of real time.
It also counts the frames in which the ego and the whole predicted path lay inside the
view, so that "visible in every frame" is measured, not assumed.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from predcomp.errors import UsageError

logger = logging.getLogger(__name__)

#: RGBA of the ego in sumo-gui (SUMO's traffic is yellow by default)
EGO_COLOR = (255, 0, 255, 255)
#: the default view's shorter side spans this many horizon lengths (the ego in its middle,
#: so the predicted path stays inside whichever way the road turns) ...
HORIZON_VIEW_SCALE = 2.5
#: ... and at least this, m
MIN_VIEW_SPAN_M = 30.0
#: RGBA, line width (m) and drawing layer (higher on top) of each drawn path
#: (`predcomp.control.controllers.PLAN_PATHS`): the reference as a wide translucent band,
#: the MPC's prediction as a line over it and the learned correction's path as a thinner
#: line on top (inside the prediction's line where the two agree)
PATH_STYLE = {
    "reference": ((40, 220, 40, 120), 0.9, 0),
    "prediction": ((0, 150, 255, 255), 0.3, 1),
    "uncorrected": ((255, 255, 255, 255), 0.1, 2),
    "compensated": ((255, 140, 0, 255), 0.1, 2),
}


@dataclass(frozen=True)
class WatchSettings:
    """How a run is shown in sumo-gui.

    Parameters
    ----------
    speed
        Playback speed, multiples of real time (1 = real time; ``math.inf`` = as fast as
        sumo-gui draws).
    quit_at_end
        Close sumo-gui when the run ends; False leaves its window open until the user
        closes it.
    screenshot_dir
        Folder for screenshots (``frame_<step>.png``); None: none.
    screenshot_period_s
        Simulated time between two screenshots (the first one this long after the start), s.
    view_span_m
        Visible extent of the view's shorter side around the ego, m; None:
        `HORIZON_VIEW_SCALE` times the length of the MPC's horizon at the cruise speed, at
        least `MIN_VIEW_SPAN_M`.
    window_px
        sumo-gui's window size, pixels (width, height).
    """

    speed: float = 1.0
    quit_at_end: bool = False
    screenshot_dir: Path | None = None
    screenshot_period_s: float = 1.0
    view_span_m: float | None = None
    window_px: tuple[int, int] = (960, 640)

    def __post_init__(self) -> None:
        problems = []
        if not (isinstance(self.speed, (int, float)) and not isinstance(self.speed, bool)
                and self.speed > 0 and not math.isnan(self.speed)):
            problems.append(f"speed: must be > 0 (multiples of real time), got {self.speed!r}")
        if not (isinstance(self.screenshot_period_s, (int, float)) and math.isfinite(self.screenshot_period_s)
                and self.screenshot_period_s > 0):
            problems.append(f"screenshot_period_s: must be > 0 s, got {self.screenshot_period_s!r}")
        if self.view_span_m is not None and not (
                isinstance(self.view_span_m, (int, float)) and math.isfinite(self.view_span_m)
                and self.view_span_m > 0):
            problems.append(f"view_span_m: must be > 0 m, got {self.view_span_m!r}")
        w = self.window_px
        if not (isinstance(w, tuple) and len(w) == 2 and all(isinstance(v, int) and 100 <= v <= 8000 for v in w)):
            problems.append(f"window_px: must be (width, height) in 100..8000 pixels, got {w!r}")
        if problems:
            raise UsageError("invalid watch settings: " + "; ".join(problems))

    def sumo_args(self) -> tuple[str, ...]:
        """sumo-gui options for these settings (its window size)."""
        return ("--window-size", f"{self.window_px[0]},{self.window_px[1]}")


def _inside(xy_m: np.ndarray, box: tuple[float, float, float, float]) -> bool:
    x0, y0, x1, y1 = box
    return bool(np.all((xy_m[:, 0] >= x0) & (xy_m[:, 0] <= x1) & (xy_m[:, 1] >= y0) & (xy_m[:, 1] <= y1)))


class Watcher:
    """Shows one run in sumo-gui (`WatchSettings`): `begin` once the ego is driven, then
    `show` every step before SUMO steps and `pace` after it, `summary` at the end."""

    def __init__(self, settings: WatchSettings | None = None):
        self.settings = settings if settings is not None else WatchSettings()
        self.frames = 0  # steps shown
        self.frames_in_view = 0  # ... with the ego and the whole predicted path inside the view
        self.out_of_view_s: list[float] = []  # simulated times of the other frames, s
        self.screenshots: list[Path] = []
        self.wall_s = 0.0  # wall time from `begin` to the last `pace`, s
        self.sim_s = 0.0  # simulated time over the same span, s
        self._ego_id = ""
        self._drawn: set[str] = set()
        self._wall0 = self._sim0 = 0.0
        self._next_shot_s = 0.0

    def begin(self, sim, ego_id: str, horizon_m: float) -> None:
        """Follow the ego (its colour, the view width) and start the clock.

        Parameters
        ----------
        sim
            The running `predcomp.sim.sumo_bridge.SumoBridge` (gui), the ego in it.
        ego_id
            The ego's SUMO id.
        horizon_m
            Length of the MPC's horizon at the cruise speed, m (sets the default view).
        """
        s = self.settings
        self._ego_id = ego_id
        span = s.view_span_m if s.view_span_m is not None else max(MIN_VIEW_SPAN_M, HORIZON_VIEW_SCALE * horizon_m)
        sim.gui_follow(ego_id, span, EGO_COLOR)
        if s.screenshot_dir is not None:
            Path(s.screenshot_dir).mkdir(parents=True, exist_ok=True)
        self._sim0 = sim.time_s()
        self._next_shot_s = self._sim0 + s.screenshot_period_s
        self._wall0 = time.perf_counter()

    def show(self, sim, controller, ego_xy_m: tuple[float, float]) -> None:
        """Draw the controller's paths of this step, check what the view shows and ask for
        a screenshot when one is due (sumo-gui writes it at the coming step).

        Parameters
        ----------
        sim
            The running `predcomp.sim.sumo_bridge.SumoBridge` (gui).
        controller
            The ego's controller stack (its ``plan_paths``; none: nothing drawn).
        ego_xy_m
            The ego's position this step, world frame, m.
        """
        plan_paths = getattr(controller, "plan_paths", None)
        paths = plan_paths() if plan_paths is not None else {}
        for name, xy in paths.items():
            color, width, layer = PATH_STYLE.get(name, ((255, 255, 255, 255), 0.2, 4))
            if len(xy) >= 2 and np.all(np.isfinite(xy)):
                sim.draw_path(name, xy, color, width, layer)
                self._drawn.add(name)
            elif name in self._drawn:
                sim.remove_path(name)
                self._drawn.discard(name)
        for name in self._drawn - set(paths):
            sim.remove_path(name)
        self._drawn &= set(paths)
        self.frames += 1
        box = sim.gui_boundary()
        prediction = paths.get("prediction")
        if (_inside(np.asarray([ego_xy_m], dtype=float), box) and prediction is not None
                and np.all(np.isfinite(prediction)) and _inside(prediction, box)):
            self.frames_in_view += 1
        else:
            self.out_of_view_s.append(sim.time_s())
        s = self.settings
        t = sim.time_s()
        if s.screenshot_dir is not None and t >= self._next_shot_s - 1e-9:
            path = Path(s.screenshot_dir) / f"frame_{round(t / sim.options.step_length_s):05d}.png"
            sim.gui_screenshot(path)
            self.screenshots.append(path)
            while self._next_shot_s <= t + 1e-9:
                self._next_shot_s += s.screenshot_period_s

    def pace(self, sim) -> None:
        """Wait until the wall clock has caught up with the simulated time at the chosen speed."""
        self.sim_s = sim.time_s() - self._sim0
        if math.isfinite(self.settings.speed):
            ahead_s = self._wall0 + self.sim_s / self.settings.speed - time.perf_counter()
            if ahead_s > 0:
                time.sleep(ahead_s)
        self.wall_s = time.perf_counter() - self._wall0

    def summary(self) -> str:
        """One line: frames, how many showed the ego and its predicted path, the wall time."""
        written = sum(p.is_file() for p in self.screenshots)  # the last one needs a step after it
        shots = f", {written} screenshot(s) in {self.settings.screenshot_dir}" if self.screenshots else ""
        out = self.out_of_view_s
        where = f" (not at t = {out[0]:.2f} .. {out[-1]:.2f} s)" if out else ""
        return (f"sumo-gui: {self.frames} frames, the ego and its predicted path in view in "
                f"{self.frames_in_view}{where}; {self.sim_s:.1f} s simulated in {self.wall_s:.1f} s{shots}")
