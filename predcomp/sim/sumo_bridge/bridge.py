"""`SumoBridge`: one running SUMO simulation, its life cycle (start, attach, close) and stepping.

The class combines its responsibility mixins (the ego, the observation, the traffic
vehicles; see the package docstring) and adds what owns the simulation itself: starting
SUMO with the recorded options (libsumo in-process, or a TraCI subprocess), attaching to a
simulation a caller runs, closing without leaving SUMO behind, and reading each step's
collisions, teleports, departures and arrivals. libsumo and traci are imported here, lazily.
"""

from __future__ import annotations

import contextlib
import io
import logging
import shutil
import subprocess
import tempfile
import weakref
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from predcomp.errors import SumoError, UsageError
from predcomp.sim.sumo_bridge.base import _START_TOKEN, _describe
from predcomp.sim.sumo_bridge.conventions import (
    _SIM_VARS,
    _VAR_ARRIVED_VEHICLES_IDS,
    _VAR_COLLIDING_VEHICLES_NUMBER,
    _VAR_DEPARTED_VEHICLES_IDS,
    _VAR_TELEPORT_STARTING_VEHICLES_NUMBER,
    _VAR_TIME,
    _finite,
)
from predcomp.sim.sumo_bridge.ego import _EgoControl
from predcomp.sim.sumo_bridge.gui import _GuiView
from predcomp.sim.sumo_bridge.launch import _free_port, sumo_binary
from predcomp.sim.sumo_bridge.messages import LOG_FORWARD_STEPS
from predcomp.sim.sumo_bridge.observation import _Observation
from predcomp.sim.sumo_bridge.other_vehicles import _OtherVehicles
from predcomp.sim.sumo_bridge.records import CollisionRecord, StepReport, SumoOptions

logger = logging.getLogger(__name__)

_BACKENDS = ("libsumo", "traci")
# sumo-gui's view settings unless the caller gives its own: vehicles drawn as their shapes
# (car, lorry, ...) at their true size, not as triangles
GUI_SETTINGS = """<viewsettings>
    <scheme name="predcomp">
        <vehicles vehicleQuality="2" vehicle_minSize="1" vehicle_exaggeration="1"/>
    </scheme>
</viewsettings>
"""

# The one live libsumo bridge of this process (libsumo holds one simulation per process;
# a second libsumo.start silently replaces the first). A weak reference, so a bridge that
# was dropped without close() does not block the process forever.
_libsumo_owner: weakref.ReferenceType[SumoBridge] | None = None


class SumoBridge(_EgoControl, _Observation, _OtherVehicles, _GuiView):
    """One running SUMO simulation with one externally driven ego vehicle.

    This class holds the life cycle and the stepping; the ego, observation and
    traffic-vehicle methods come from its parts in ``ego``, ``observation`` and
    ``other_vehicles``, sumo-gui's view from ``gui`` (same package), the shared state
    from ``base``.

    Create with :meth:`start`; use as a context manager or call :meth:`close`
    (idempotent). With the ``libsumo`` backend only one bridge may be live per process.

    Typical loop::

        with SumoBridge.start(net, SumoOptions()) as sim:
            sim.add_ego("ego", ["e0", "e1"], 1, 50.0, 20.0, 4.6, 1.8)
            sim.push_ego(x_fb, y_fb, yaw, v)   # place it exactly before it departs
            while ...:
                rep = sim.step()
                obs = sim.ego_observation()
                ... controller, plant ...
                sim.push_ego(x_fb, y_fb, yaw, v)
    """

    # ---- lifecycle -------------------------------------------------------------------

    @classmethod
    def start(
        cls,
        net_file: Path | str | None,
        options: SumoOptions | None = None,
        route_files: Sequence[Path | str] = (),
        additional_files: Sequence[Path | str] = (),
        sumocfg: Path | str | None = None,
        backend: str | None = None,
    ) -> SumoBridge:
        """Start SUMO.

        Parameters
        ----------
        net_file
            SUMO network (``.net.xml``); may be ``None`` when ``sumocfg`` names one.
        options
            Start options; defaults to ``SumoOptions()``.
        route_files, additional_files
            Demand and additional files (``-r``, ``-a``).
        sumocfg
            A SUMO configuration to load (``-c``); the files above are added to it.
        backend
            ``"libsumo"`` (fast, in-process, one per process) or ``"traci"`` (a SUMO
            subprocess over a socket; needed for ``gui``). ``None``: traci when
            ``options.gui`` else libsumo.

        Returns
        -------
        SumoBridge
            The running simulation at time 0.

        Raises
        ------
        SumoError
            A file is missing, SUMO refused to start, or a libsumo bridge is already live.
        UsageError
            Inconsistent arguments (no net and no config, gui with libsumo).
        """
        options = SumoOptions() if options is None else options
        if not isinstance(options, SumoOptions):
            raise UsageError(f"options must be a SumoOptions, got {type(options).__name__}")
        if backend is None:
            backend = "traci" if options.gui else "libsumo"
        if backend not in _BACKENDS:
            raise UsageError(f"backend must be one of {_BACKENDS}, got {backend!r}")
        if options.gui and backend == "libsumo":
            raise UsageError("gui=True needs backend='traci' (libsumo cannot drive sumo-gui)")
        if net_file is None and sumocfg is None:
            raise UsageError("give a net file or a .sumocfg")

        inputs: list[str] = []
        missing: list[str] = []

        def _check(p: Path | str, what: str) -> str:
            path = Path(p)
            if not path.is_file():
                missing.append(f"{what} not found: {path}")
            return str(path.resolve())

        if sumocfg is not None:
            inputs += ["-c", _check(sumocfg, "SUMO configuration")]
        if net_file is not None:
            inputs += ["-n", _check(net_file, "net file")]
        if route_files:
            inputs += ["-r", ",".join(_check(p, "route file") for p in route_files)]
        if additional_files:
            inputs += ["-a", ",".join(_check(p, "additional file") for p in additional_files)]
        if missing:
            raise SumoError("cannot start SUMO: " + "; ".join(missing))

        global _libsumo_owner
        if backend == "libsumo":
            owner = _libsumo_owner() if _libsumo_owner is not None else None
            if owner is not None and not owner._closed:
                raise SumoError(
                    "a libsumo simulation is already running in this process (libsumo holds one per "
                    "process): close it first, or use backend='traci' / separate processes"
                )

        tmpdir = Path(tempfile.mkdtemp(prefix="predcomp_sumo_"))
        user_logs = any(a in ("--error-log", "-l", "--log", "--message-log") for a in options.extra_args)
        log_args = [] if user_logs else ["--error-log", str(tmpdir / "sumo_messages.log")]
        view_args = []
        if options.gui and "--gui-settings-file" not in options.extra_args:
            (tmpdir / "gui-settings.xml").write_text(GUI_SETTINGS, encoding="utf-8")
            view_args = ["--gui-settings-file", str(tmpdir / "gui-settings.xml")]
        binary = sumo_binary(gui=options.gui)
        cmd = [str(binary), *inputs, *options.sumo_args(), *log_args, *view_args]
        try:
            if backend == "libsumo":
                bridge = cls._start_libsumo(cmd, options)
            else:
                bridge = cls._start_traci(cmd, options)
        except BaseException:
            shutil.rmtree(tmpdir, ignore_errors=True)
            raise
        bridge._tmpdir = tmpdir
        if log_args:
            with contextlib.suppress(OSError):
                bridge._log_fh = open(log_args[1], encoding="utf-8", errors="replace")  # noqa: SIM115
        bridge._forward_sumo_messages()
        try:
            with bridge._translate("subscribe to simulation variables"):
                bridge._api.simulation.subscribe(list(_SIM_VARS))
        except BaseException:
            bridge.close()
            raise
        logger.info("SUMO started (%s): %s", backend, " ".join(cmd))
        return bridge

    @classmethod
    def attach(cls, api: Any, options: SumoOptions | None = None) -> SumoBridge:
        """Wrap a simulation that the caller started and steps (plugin use in a user's loop).

        Parameters
        ----------
        api
            The running connection: the ``libsumo`` or ``traci`` module (after its
            ``start``), or a ``traci.Connection``.
        options
            Only ``context_range_m`` matters here; the step length is read from SUMO.

        Returns
        -------
        SumoBridge
            A bridge whose :meth:`after_step` must be called after each of the caller's
            ``simulationStep()``; :meth:`step` is refused and :meth:`close` leaves SUMO running.
        """
        backend = "libsumo" if getattr(api, "__name__", "") == "libsumo" else "traci"
        errors = cls._backend_errors(api)
        try:
            step_s = float(api.simulation.getDeltaT())
            options = options or SumoOptions(step_length_s=step_s)
            bridge = cls(api, backend, [], options, _token=_START_TOKEN)
            bridge._errors = errors
            bridge._attached = True
            api.simulation.subscribe(list(_SIM_VARS))
        except errors as exc:
            raise SumoError(f"cannot attach to the running simulation: {_describe(exc)}") from None
        return bridge

    @classmethod
    def _start_libsumo(cls, cmd: list[str], options: SumoOptions) -> SumoBridge:
        global _libsumo_owner
        try:
            import libsumo
        except ImportError as exc:
            raise SumoError(f"libsumo is not installed ({exc}); pip install libsumo") from exc
        errors = cls._backend_errors(libsumo)
        with contextlib.suppress(*errors):
            if libsumo.simulation.isLoaded():
                raise SumoError(
                    "a libsumo simulation is already loaded in this process (started outside predcomp, "
                    "or by a bridge that was never closed); close it first"
                )
        try:
            libsumo.start(cmd)
        except errors as exc:
            with contextlib.suppress(*errors):
                libsumo.close()
            raise SumoError(f"SUMO (libsumo) failed to start: {_describe(exc)}") from None
        bridge = cls(libsumo, "libsumo", cmd, options, _token=_START_TOKEN)
        bridge._errors = errors
        _libsumo_owner = weakref.ref(bridge)
        return bridge

    @classmethod
    def _start_traci(cls, cmd: list[str], options: SumoOptions) -> SumoBridge:
        try:
            import traci
        except ImportError as exc:
            raise SumoError(f"traci is not installed ({exc}); pip install traci") from exc
        errors = cls._backend_errors(traci)
        port = _free_port()
        full = [*cmd, "--remote-port", str(port)]
        try:
            proc = subprocess.Popen(full, stdout=subprocess.DEVNULL)  # noqa: S603 - our own argv
        except OSError as exc:
            raise SumoError(f"cannot run {cmd[0]}: {exc}") from None
        chatter = io.StringIO()
        try:
            with contextlib.redirect_stdout(chatter):  # traci.connect prints its retries
                conn = traci.connect(port, numRetries=200, proc=proc, waitBetweenRetries=0.05)
        except errors as exc:
            if proc.poll() is None:
                proc.kill()
            rc = proc.wait()
            raise SumoError(
                f"SUMO (traci) failed to start (exit code {rc}): {_describe(exc)}; see SUMO's message above"
            ) from None
        logger.debug("traci connect: %s", chatter.getvalue().strip())
        bridge = cls(conn, "traci", cmd, options, _token=_START_TOKEN)
        bridge._errors = errors
        bridge._process = proc
        return bridge

    @staticmethod
    def _backend_errors(module: Any) -> tuple[type[BaseException], ...]:
        errs: list[type[BaseException]] = []
        for name in ("TraCIException", "FatalTraCIError"):
            cls_ = getattr(module, name, None) or getattr(getattr(module, "exceptions", None), name, None)
            if isinstance(cls_, type) and issubclass(cls_, BaseException):
                errs.append(cls_)
        try:  # traci's own classes (libsumo's import replaces traci.exceptions.TraCIException)
            import traci.exceptions as te

            errs += [te.TraCIException, te.FatalTraCIError]
        except ImportError:
            pass
        errs.append(OSError)  # socket failures (traci)
        return tuple(dict.fromkeys(errs))

    def close(self) -> None:
        """Close the simulation (idempotent). Leaves no SUMO running.

        An attached bridge (`attach`) only lets go of the simulation: the caller owns it.
        """
        if self._closed:
            return
        self._closed = True
        if self._attached:
            return
        global _libsumo_owner
        try:
            if self._backend == "libsumo":
                try:
                    self._api.close()
                except self._errors as exc:
                    logger.warning("libsumo close reported: %s", _describe(exc))
            else:
                try:
                    self._api.close(wait=False)
                except self._errors as exc:
                    logger.warning("traci close reported: %s", _describe(exc))
                if (self._process is not None and self._options.gui and not self._options.gui_quit_on_end
                        and self._process.poll() is None):
                    self._window, self._process = self._process, None  # left open for the user
                elif self._process is not None:
                    try:
                        self._process.wait(timeout=10)
                    except subprocess.TimeoutExpired:
                        logger.warning("SUMO did not exit after close; killing pid %d", self._process.pid)
                        self._process.kill()
                        self._process.wait()
        finally:
            if self._backend == "libsumo" and _libsumo_owner is not None and _libsumo_owner() is self:
                _libsumo_owner = None
            self._forward_sumo_messages()
            if self._log_fh is not None:
                self._log_fh.close()
                self._log_fh = None
            if self._tmpdir is not None:
                shutil.rmtree(self._tmpdir, ignore_errors=True)
                self._tmpdir = None
            logger.info("SUMO closed (%s)", self._backend)

    @property
    def window(self) -> subprocess.Popen[bytes] | None:
        """The sumo-gui process `close` left running for the user to watch to its end
        (``SumoOptions.gui_quit_on_end=False``), else None. Wait for it, or kill it."""
        return self._window

    def __enter__(self) -> SumoBridge:
        return self

    def __del__(self) -> None:
        # A bridge dropped without close() must not leave SUMO running (or libsumo loaded).
        if not getattr(self, "_closed", True):
            with contextlib.suppress(Exception):
                self.close()

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ---- small queries ---------------------------------------------------------------

    @property
    def backend(self) -> str:
        """``"libsumo"`` or ``"traci"``."""
        return self._backend

    @property
    def options(self) -> SumoOptions:
        """The options SUMO was started with."""
        return self._options

    @property
    def raw_api(self) -> Any:
        """The backend itself (the ``libsumo`` module or a ``traci`` connection).

        An escape hatch for a user's own TraCI-style calls next to the bridge (plugin
        mode, benchmarks). Calls made through it bypass the bridge's checks and error
        translation; do not move the ego through it.
        """
        self._check_open()
        return self._api

    @property
    def closed(self) -> bool:
        """True after :meth:`close`."""
        return self._closed

    @property
    def ego_id(self) -> str | None:
        """Id of the ego (added or adopted), or None."""
        return None if self._ego is None else self._ego.ego_id

    @property
    def ego_present(self) -> bool:
        """True while the ego is in the simulation under our control."""
        return self._ego is not None and self._ego.present

    @property
    def teleports_total(self) -> int:
        """Teleports started since the start."""
        return self._teleports_total

    @property
    def collisions_total(self) -> int:
        """Collision records SUMO reported since the start (all vehicles)."""
        return self._collisions_total

    @property
    def ego_collision_partners(self) -> frozenset[str]:
        """Ids of the vehicles the ego has collided with so far."""
        return frozenset() if self._ego is None else frozenset(self._ego.collided_with)

    def command_line(self) -> list[str]:
        """The exact SUMO command line used (binary first), for recording in results.

        Returns
        -------
        list of str
            A copy of the argument vector (traci adds ``--remote-port`` on top).
        """
        return list(self._cmd)

    def time_s(self) -> float:
        """Current simulation time, s."""
        self._check_open()
        return self._time_s

    def vehicle_count(self) -> int:
        """Number of vehicles currently in the simulation (ego included)."""
        self._check_open()
        with self._translate("count vehicles"):
            return int(self._api.vehicle.getIDCount())

    # ---- stepping --------------------------------------------------------------------

    def step(self) -> StepReport:
        """Advance SUMO by one step.

        Returns
        -------
        StepReport
            Time, collisions (with and without the ego), teleports, departures and arrivals.

        Raises
        ------
        SumoError
            SUMO failed (the simulation should then be closed).
        """
        self._check_open()
        if self._attached:
            raise UsageError("an attached bridge does not step SUMO: call after_step() after yours")
        try:
            self._api.simulationStep()
        except self._errors as exc:
            raise self._failure("advance the simulation", exc) from exc
        return self.after_step()

    def after_step(self) -> StepReport:
        """Read what happened in the step SUMO just made (called by :meth:`step`, or by the
        caller's loop after its own ``simulationStep()`` for an attached bridge)."""
        self._check_open()
        try:
            sim = self._api.simulation.getSubscriptionResults()
        except self._errors as exc:
            raise self._failure("advance the simulation", exc) from exc
        self._steps_since_log += 1
        if self._steps_since_log >= LOG_FORWARD_STEPS:  # a read is a syscall: not every step
            self._forward_sumo_messages()
        self._obs_cache = None
        time_s = sim.get(_VAR_TIME)
        if not _finite(time_s):
            raise SumoError(f"SUMO returned an invalid simulation time {time_s!r}")
        self._time_s = float(time_s)
        departed = tuple(sim.get(_VAR_DEPARTED_VEHICLES_IDS, ()))
        arrived = tuple(sim.get(_VAR_ARRIVED_VEHICLES_IDS, ()))
        teleports = int(sim.get(_VAR_TELEPORT_STARTING_VEHICLES_NUMBER, 0))
        n_colliding = int(sim.get(_VAR_COLLIDING_VEHICLES_NUMBER, 0))
        self._teleports_total += teleports
        if teleports:
            logger.warning("t=%.2f s: %d vehicle(s) started a teleport", self._time_s, teleports)

        ego = self._ego
        ego_arrived = False
        if ego is not None:
            if not ego.present and ego.ego_id in departed:
                self._take_over()
            elif ego.present and ego.ego_id in arrived:
                ego.present = False
                ego.subscribed = False
                ego_arrived = True
                logger.info("t=%.2f s: the ego %r left the simulation", self._time_s, ego.ego_id)

        collisions: tuple[CollisionRecord, ...] = ()
        ego_collision = new_ego_collision = False
        if n_colliding:
            collisions = self._read_collisions()
            self._collisions_total += len(collisions)
            for c in collisions:
                if c.involves_ego and ego is not None:
                    ego_collision = True
                    other = c.victim_id if c.collider_id == ego.ego_id else c.collider_id
                    if other not in ego.collided_with:
                        ego.collided_with.add(other)
                        new_ego_collision = True
                        logger.warning(
                            "t=%.2f s: ego collision with %r (%s) on %s at %.1f m",
                            self._time_s, other, c.kind, c.lane_id, c.pos_m,
                        )  # fmt: skip
        return StepReport(
            time_s=self._time_s,
            collisions=collisions,
            ego_collision=ego_collision,
            new_ego_collision=new_ego_collision,
            teleports=teleports,
            departed_ids=departed,
            arrived_ids=arrived,
            ego_present=ego is not None and ego.present,
            ego_arrived=ego_arrived,
        )

    def _read_collisions(self) -> tuple[CollisionRecord, ...]:
        ego_id = None if self._ego is None else self._ego.ego_id
        with self._translate("read collisions"):
            raw = self._api.simulation.getCollisions()
        out = []
        for c in raw:
            collider, victim = str(c.collider), str(c.victim)
            out.append(
                CollisionRecord(
                    collider_id=collider,
                    victim_id=victim,
                    kind=str(c.type),
                    lane_id=str(c.lane),
                    pos_m=float(c.pos),
                    involves_ego=ego_id is not None and ego_id in (collider, victim),
                )
            )
        return tuple(out)
