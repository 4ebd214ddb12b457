"""Controller settings files: the MPC's weights per controller family, the compensation per stack.

A settings file (TOML) holds what tuning chooses (`predcomp tune`,
`predcomp.experiments.tuning`): per controller *family* the MPC's weights and horizons
(``[families.mpc]`` for the mismatched MPC, every stack built on it and ``mpc-ideal``,
which share its weights; another family only where a file names one: `predcomp tune`
writes one for ``mpc+elm-dynamics`` and its ceiling ``mpc-true``), and per
compensated *stack* its gains and slip-gate onsets (``[stacks."mpc+elm"]``). This
module owns reading, writing and applying it: `load_settings` validates a file into a
frozen `ControllerSettings`, `dumps` writes one, and `resolve` gives the MPC
configuration and compensator a stack runs with. A key the scenario file sets
explicitly wins over the settings file. The repository ships the tuned file
(`DEFAULT_SETTINGS_FILE`); a scenario without a ``settings`` key uses it.

Which family a stack belongs to comes from its name alone (`family_of`), so a stack
added later needs no code here: a stack the file names in ``[families]`` has its own,
every other ``mpc*`` stack the mismatched MPC's, the geometric baselines none.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from predcomp.control.compensator import CompensatorSpec
from predcomp.control.mpc import MpcConfig
from predcomp.errors import ScenarioError
from predcomp.tomlcheck import Table, did_you_mean, read_toml_file

logger = logging.getLogger(__name__)

#: The shipped settings, written by `predcomp tune` on ``scenarios/training/``.
DEFAULT_SETTINGS_FILE = Path(__file__).resolve().parents[2] / "settings" / "tuned.toml"
#: The scenario value (``settings = "none"``) that runs the built-in defaults.
NO_SETTINGS = "none"
#: MPC keys a family table may set, with their bounds (as the scenario's ``[mpc]``).
MPC_KEYS: dict[str, dict] = {"r_steer_rate": {"gt": 0.0}, "q_lateral": {"ge": 0.0}, "q_heading": {"ge": 0.0},
                             "horizon_steps": {"ge": 2, "le": 200}, "control_horizon_steps": {"ge": 1, "le": 200}}
_INTEGER_KEYS = ("horizon_steps", "control_horizon_steps")
#: Compensator keys a stack table may set, with their bounds (as the scenario's ``[compensator]``).
COMPENSATOR_KEYS: dict[str, dict] = {"kp_scale": {"ge": -5.0, "le": 5.0}, "gate_onset": {"ge": 0.0, "le": 3.0},
                                     "injection_gain": {"ge": 0.0, "le": 1.0},
                                     "injection_gate_onset": {"ge": 0.0, "le": 3.0},
                                     "limit_rad": {"gt": 0.0, "lt": math.pi / 2},
                                     "estimate_floor_scale": {"ge": 0.0, "le": 10.0}}
#: The compensator keys each compensation mode acts on (`predcomp.control.controllers.COMPENSATED`).
MODE_KEYS = {"feedforward": ("kp_scale", "gate_onset", "limit_rad"),
             "injection": ("injection_gain", "injection_gate_onset")}
#: Stacks with no MPC (no family).
GEOMETRIC = ("pure-pursuit", "stanley")


@dataclass(frozen=True)
class ControllerSettings:
    """A validated settings file.

    Attributes
    ----------
    source
        The file read (None: built in code, e.g. by the tuning before it is written).
    families
        Family name -> ((MPC key, value), ...).
    stacks
        Stack name -> ((compensator key, value), ...).
    """

    source: Path | None
    families: tuple[tuple[str, tuple[tuple[str, float], ...]], ...]
    stacks: tuple[tuple[str, tuple[tuple[str, float], ...]], ...] = ()

    def family(self, name: str) -> dict[str, float]:
        """The MPC keys of family ``name`` ({} if the file has none)."""
        return dict(dict(self.families).get(name, ()))

    def stack(self, name: str) -> dict[str, float]:
        """The compensator keys of stack ``name`` ({} if the file has none)."""
        return dict(dict(self.stacks).get(name, ()))

    def family_of(self, controller: str) -> str | None:
        """The family whose MPC settings ``controller`` runs with (None: no MPC); a dithered
        stack (``+prbs``) runs with its stack's."""
        controller = controller.removesuffix("+prbs")
        if controller in GEOMETRIC:
            return None
        if controller in dict(self.families):
            return controller
        return "mpc" if controller.startswith("mpc") else None

    @classmethod
    def build(cls, families: Mapping[str, Mapping[str, float]],
              stacks: Mapping[str, Mapping[str, float]] = {}, source: Path | None = None) -> ControllerSettings:
        """From plain dicts (keys kept in the order given)."""
        return cls(source, tuple((f, tuple(v.items())) for f, v in families.items()),
                   tuple((s, tuple(v.items())) for s, v in stacks.items()))


def _read(data: dict, shown: str) -> tuple[ControllerSettings | None, list[str]]:
    problems: list[str] = []
    top = Table(data, "", problems)
    top.string("written_by", None, optional=True)
    top.string("training", None, optional=True)

    def read_group(group: str, keys: dict[str, dict]) -> dict[str, dict[str, float]]:
        out: dict[str, dict[str, float]] = {}
        raw = data.get(group, {})
        t = top.table(group)
        if not isinstance(raw, dict):
            return out
        for name in raw:
            sub = t.table(name)
            values: dict[str, float] = {}
            for key in raw[name] if isinstance(raw[name], dict) else ():
                if key not in keys:
                    sub.problem(f"unknown key{did_you_mean(key, list(keys))}", key)
                    continue
                getter = sub.integer if key in _INTEGER_KEYS else sub.number
                values[key] = getter(key, None, **keys[key])
            out[name] = values
        t.finish()
        return out

    families = read_group("families", MPC_KEYS)
    stacks = read_group("stacks", COMPENSATOR_KEYS)
    top.finish()
    if problems:
        return None, [f"{shown}: {p}" for p in problems]
    return ControllerSettings.build(families, stacks, None), []


@functools.lru_cache(maxsize=32)
def _load_cached(path: Path, mtime_ns: int) -> ControllerSettings:
    data, problems = read_toml_file(path, str(path), "a settings .toml file")
    if data is not None:
        settings, problems = _read(data, str(path))
    if problems:
        raise ScenarioError(problems)
    return dataclasses.replace(settings, source=path)


def load_settings(path: str | Path) -> ControllerSettings:
    """Read and validate a settings file.

    Raises
    ------
    ScenarioError
        One line per problem, naming the file and the dotted key.
    """
    path = Path(path).resolve()
    try:
        mtime = path.stat().st_mtime_ns
    except OSError:
        raise ScenarioError([f"{path}: settings file not found"]) from None
    return _load_cached(path, mtime)


def default_settings() -> ControllerSettings | None:
    """The shipped settings (None, with a warning once, if the file is not there)."""
    if not DEFAULT_SETTINGS_FILE.is_file():
        _warn_missing()
        return None
    return load_settings(DEFAULT_SETTINGS_FILE)


@functools.lru_cache(maxsize=1)
def _warn_missing() -> None:
    logger.warning("the shipped settings %s are missing: the built-in defaults run", DEFAULT_SETTINGS_FILE)


def _value(v: float) -> str:
    return str(v) if isinstance(v, int) else repr(float(v))


def dumps(settings: ControllerSettings, header: list[str] = (), meta: Mapping[str, str] = {}) -> str:
    """The settings as TOML text: ``header`` as comments, ``meta`` as top-level strings."""
    lines = [f"# {h}" if h else "#" for h in header]
    lines += [f'{k} = "{v}"' for k, v in meta.items()]
    for group, entries in (("families", settings.families), ("stacks", settings.stacks)):
        for name, values in entries:
            lines += ["", f'[{group}."{name}"]']
            lines += [f"{k} = {_value(v)}" for k, v in values]
    return "\n".join(lines) + "\n"


def _fmt(v: float | None) -> str:
    return "default" if v is None else f"{v:g}"


def resolve(settings: ControllerSettings | None, controller: str, mpc: MpcConfig, compensator: CompensatorSpec,
            explicit: frozenset[str] = frozenset()) -> tuple[MpcConfig, CompensatorSpec, dict]:
    """The MPC configuration and compensator ``controller`` runs with.

    Parameters
    ----------
    settings
        The settings in force (None: the scenario's values as they are).
    controller
        The stack's name.
    mpc, compensator
        The scenario's ``[mpc]`` and ``[compensator]``.
    explicit
        Dotted keys the scenario file sets (``"mpc.r_steer_rate"``): these win.

    Returns
    -------
    mpc, compensator, record
        ``record``: ``settings_file`` (the file's path, or "none") and ``settings_values``
        (every key the file gave this stack, ``key=value``; a key the scenario set
        explicitly is shown with the scenario's value and ``(scenario)``).
    """
    record = {"settings_file": str(settings.source) if settings and settings.source else NO_SETTINGS,
              "settings_values": ""}
    if settings is None:
        return mpc, compensator, record
    shown: list[str] = []
    family = settings.family_of(controller)
    if family is not None:
        given = settings.family(family)
        take = {k: v for k, v in given.items() if f"mpc.{k}" not in explicit}
        if take:
            horizon = take.get("horizon_steps", mpc.horizon_steps)
            control = take.get("control_horizon_steps", mpc.control_horizon_steps)
            if control > horizon and "mpc.control_horizon_steps" not in explicit:
                take["control_horizon_steps"] = horizon  # kept within the horizon, as the tuning does
            mpc = dataclasses.replace(mpc, **take)
        shown += [f"mpc.{k}={_fmt(getattr(mpc, k))}" + ("" if k in take else " (scenario)") for k in given]
    given = settings.stack(controller)
    take = {k: v for k, v in given.items() if f"compensator.{k}" not in explicit}
    if take:
        compensator = dataclasses.replace(compensator, **take)
    shown += [f"compensator.{k}={_fmt(getattr(compensator, k))}" + ("" if k in take else " (scenario)")
              for k in given]
    record["settings_values"] = "; ".join(shown)
    return mpc, compensator, record
