"""sumo-gui's view of a run: following a vehicle, drawn paths and screenshots (a `SumoBridge` part).

`_GuiView` talks to sumo-gui's main view (`VIEW`) over TraCI: it follows a vehicle at a
chosen visible width and gives it its colour, draws and moves named polylines (SUMO
polygons, ids ``predcomp.<name>``) such as the reference ahead and the MPC's predicted
path, reads back what is shown (the tracked vehicle, the visible area, a drawn shape)
and asks for screenshots, which sumo-gui writes at the next simulation step. Every
method needs a bridge started with ``gui=True`` (sumo-gui over TraCI).
"""

from __future__ import annotations

import logging
import math
import subprocess
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from predcomp.errors import SumoError, UsageError
from predcomp.sim.sumo_bridge.base import _BridgeBase

logger = logging.getLogger(__name__)

#: sumo-gui's main view
VIEW = "View #0"
#: prefix of the ids of the polygons the bridge draws
PATH_PREFIX = "predcomp."
#: lowest drawing layer of the paths (above roads and vehicles)
PATH_LAYER = 100


class _GuiView(_BridgeBase):
    """sumo-gui's view: follow a vehicle, draw paths, screenshots (part of `SumoBridge`)."""

    def _require_gui(self, what: str) -> None:
        self._check_open()
        if not self._options.gui:
            raise UsageError(f"{what} needs a bridge started with SumoOptions(gui=True) (sumo-gui)")

    def gui_follow(self, vehicle_id: str, view_span_m: float, color: Sequence[int] | None = None) -> None:
        """Follow a vehicle in the view, zoomed so that its shorter side spans ``view_span_m``.

        Parameters
        ----------
        vehicle_id
            SUMO id of a vehicle in the simulation.
        view_span_m
            Visible extent of the view's shorter side (the height of a wide window), m.
        color
            RGBA (0-255) to paint the vehicle; None keeps its colour.
        """
        self._require_gui("gui_follow")
        if not (isinstance(view_span_m, (int, float)) and math.isfinite(view_span_m) and view_span_m > 0):
            raise UsageError(f"view_span_m must be a number > 0, got {view_span_m!r}")
        api = self._api
        with self._translate(f"follow {vehicle_id!r} in sumo-gui"):
            if color is not None:
                api.vehicle.setColor(vehicle_id, tuple(int(c) for c in color))
            api.gui.trackVehicle(VIEW, vehicle_id)
            # centre the view on it now: tracking moves the view only when sumo-gui next draws
            x, y = api.vehicle.getPosition(vehicle_id)
            api.gui.setOffset(VIEW, float(x), float(y))
            # sumo-gui's zoom is relative to the net's extent: scale it by the visible extent
            (x0, y0), (x1, y1) = api.gui.getBoundary(VIEW)
            span = min(x1 - x0, y1 - y0)
            zoom = float(api.gui.getZoom(VIEW))
            if span > 0 and zoom > 0:
                api.gui.setZoom(VIEW, zoom * span / float(view_span_m))

    def gui_closed(self) -> bool:
        """True when sumo-gui's process has ended (its window was closed) while the bridge
        still drove it, as seen within half a second; then every further call fails. For
        the failure path: it may wait that long."""
        if not self._options.gui or self._process is None:
            return False
        try:
            self._process.wait(timeout=0.5)
        except subprocess.TimeoutExpired:
            return False
        return True

    def gui_tracked_vehicle(self) -> str:
        """Id of the vehicle the view follows ("" when none)."""
        self._require_gui("gui_tracked_vehicle")
        with self._translate("read sumo-gui's tracked vehicle"):
            return str(self._api.gui.getTrackedVehicle(VIEW))

    def gui_boundary(self) -> tuple[float, float, float, float]:
        """The visible area of the view, world frame, m: (x_min, y_min, x_max, y_max)."""
        self._require_gui("gui_boundary")
        with self._translate("read sumo-gui's view"):
            (x0, y0), (x1, y1) = self._api.gui.getBoundary(VIEW)
        return float(x0), float(y0), float(x1), float(y1)

    def draw_path(self, name: str, xy_m: np.ndarray, color: Sequence[int], line_width_m: float,
                  layer: int = 0) -> None:
        """Draw the polyline ``name`` through ``xy_m``, or move it there if drawn already.

        Parameters
        ----------
        name
            Name of the path (polygon id ``predcomp.<name>``).
        xy_m
            (n, 2) points, world frame, m; n >= 2 and finite.
        color
            RGBA, 0-255 each.
        line_width_m
            Line width, m.
        layer
            Drawing order among the paths (higher on top), added to `PATH_LAYER`.
        """
        self._require_gui("draw_path")
        pts = np.asarray(xy_m, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 2 or pts.shape[0] < 2 or not np.all(np.isfinite(pts)):
            raise UsageError(f"draw_path {name!r}: need (n >= 2, 2) finite points, got shape {pts.shape}")
        shape = [(float(x), float(y)) for x, y in pts]
        pid = PATH_PREFIX + name
        drawn = self._drawn_paths
        with self._translate(f"draw the path {name!r} in sumo-gui"):
            if pid in drawn:
                self._api.polygon.setShape(pid, shape)
            else:
                self._api.polygon.add(pid, shape, tuple(int(c) for c in color), fill=False,
                                      polygonType="predcomp", layer=PATH_LAYER + int(layer), lineWidth=float(line_width_m))
                drawn.add(pid)

    def remove_path(self, name: str) -> None:
        """Remove the drawn path ``name`` (nothing when it is not drawn)."""
        self._require_gui("remove_path")
        pid = PATH_PREFIX + name
        drawn = self._drawn_paths
        if pid in drawn:
            with self._translate(f"remove the path {name!r} from sumo-gui"):
                self._api.polygon.remove(pid)
            drawn.discard(pid)

    def path_shape(self, name: str) -> np.ndarray:
        """The shape SUMO holds for the drawn path ``name``, (n, 2) m.

        Raises
        ------
        SumoError
            SUMO has no such polygon.
        """
        self._require_gui("path_shape")
        pid = PATH_PREFIX + name
        with self._translate("list SUMO's polygons"):
            if pid not in self._api.polygon.getIDList():
                raise SumoError(f"SUMO has no drawn path {name!r} (polygon {pid!r})")
            return np.asarray(self._api.polygon.getShape(pid), dtype=float)

    def gui_screenshot(self, path: Path | str) -> None:
        """Ask sumo-gui for a screenshot of the view; it writes ``path`` (PNG by its suffix)
        at the next simulation step."""
        self._require_gui("gui_screenshot")
        with self._translate(f"take a sumo-gui screenshot to {path}"):
            self._api.gui.screenshot(VIEW, str(path))
