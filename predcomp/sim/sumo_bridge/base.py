"""The state and the shared machinery of a `SumoBridge`, below its responsibility mixins.

`_BridgeBase` creates the bridge's state (the backend, the ego's book-keeping, caches and
counters) and holds what every part of the bridge uses: the open and ego-present checks,
the translation of backend exceptions into `SumoError`, and the forwarding of SUMO's
message log. The mixins (`ego`, `other_vehicles`, `observation`) derive from it, and
`SumoBridge` (predcomp.sim.sumo_bridge.bridge) combines them; a `_BridgeBase` alone is
never created.
"""

from __future__ import annotations

import contextlib
import io
import logging
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from predcomp.errors import SumoError, UsageError
from predcomp.sim.sumo_bridge.messages import parse_emergency_braking
from predcomp.sim.sumo_bridge.records import EgoObservation, SumoOptions, _EgoState

logger = logging.getLogger(__name__)

# Only SumoBridge.start / attach pass it: creating a bridge directly is refused.
_START_TOKEN = object()


def _describe(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0] if text.count("\n") > 5 else text


class _BridgeBase:
    """The state of a `SumoBridge` and the helpers all its parts share (not used on its own)."""

    def __init__(self, api: Any, backend: str, cmd: list[str], options: SumoOptions, *, _token: object) -> None:
        if _token is not _START_TOKEN:
            raise UsageError("create a SumoBridge with SumoBridge.start(...)")
        self._api = api
        self._backend = backend
        self._cmd = list(cmd)
        self._options = options
        self._drawn_polygons: set[str] = set()  # ids `show_path` added
        self._closed = False
        self._process: subprocess.Popen[bytes] | None = None
        self._tmpdir: Path | None = None
        self._log_fh: io.TextIOWrapper | None = None
        # (time_s, vehicle_id, decel_mps2) of SUMO's emergency-braking warnings read so far
        self._emergency_brakes: list[tuple[float, str, float]] = []
        self._steps_since_log = 0
        self._errors: tuple[type[BaseException], ...] = ()
        self._ego: _EgoState | None = None
        self._time_s = 0.0
        self._lane_widths: dict[str, float] = {}
        self._lane_counts: dict[str, int] = {}
        self._decel_cache: dict[str, float] = {}  # vehicle id -> vType decel, m/s^2
        self._teleports_total = 0
        self._collisions_total = 0
        self._obs_cache: EgoObservation | None = None
        self._attached = False  # True: the caller owns and steps the simulation (attach)
        self._drawn_paths: set[str] = set()  # polygon ids drawn in sumo-gui (gui.py)
        self._window: subprocess.Popen[bytes] | None = None  # sumo-gui left open after close

    # ---- checks and error translation ------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise SumoError("the SUMO simulation is closed")

    def _require_ego_present(self) -> _EgoState:
        self._check_open()
        if self._ego is None:
            raise SumoError("there is no ego: call add_ego or adopt_ego first")
        if not self._ego.present:
            raise SumoError(
                f"the ego {self._ego.ego_id!r} is not in the simulation at t={self._time_s:.2f} s "
                "(not departed yet, or it arrived / was removed)"
            )
        return self._ego

    @contextlib.contextmanager
    def _translate(self, what: str) -> Iterator[None]:
        """Turn backend exceptions into SumoError naming what we were doing."""
        try:
            yield
        except SumoError:
            raise
        except self._errors as exc:
            raise self._failure(what, exc) from exc

    def _failure(self, what: str, exc: BaseException) -> SumoError:
        """The SumoError for a backend exception raised while doing `what`."""
        self._forward_sumo_messages()
        return SumoError(f"SUMO ({self._backend}) failed to {what}: {_describe(exc)}")

    def _forward_sumo_messages(self) -> None:
        """Forward new lines of SUMO's message log (warnings, errors) to logging (every
        `LOG_FORWARD_STEPS` steps, on a failure and on close)."""
        self._steps_since_log = 0
        if self._log_fh is None:
            return
        try:
            text = self._log_fh.read()
        except (OSError, ValueError):
            return
        if not text:
            return
        self._emergency_brakes.extend(parse_emergency_braking(text))
        for line in text.splitlines():
            line = line.strip()
            if not line:
                continue
            if line.startswith("Error"):
                logger.error("SUMO: %s", line)
            elif line.startswith("Warning"):
                logger.warning("SUMO: %s", line)
            else:
                logger.info("SUMO: %s", line)
