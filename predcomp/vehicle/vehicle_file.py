"""Vehicle files: a preset plus overrides in TOML, validated into a frozen `VehicleParams`.

This module owns custom vehicles: reading a vehicle file (``base = "<preset>"`` and any
of the keys `predcomp vehicle show NAME --json` prints, the tyre's under ``[tyre]``),
checking every key against the bounds table `VEHICLE_BOUNDS` / `TYRE_BOUNDS` (one entry
per field of `VehicleParams` / `TyreParams`; ``tests/test_vehicle_file.py`` fails when a
field has none), and `load_vehicle`, the one way a preset name *or* a vehicle file
becomes `VehicleParams` (scenario files, `predcomp vehicle show`, `predcomp maneuver`).
Like scenario files, every problem of a file is reported at once, one line each naming
the file and the dotted key: ``"my_car.toml: tyre.lat_shape_c: must be < 2, got 2.5"``.
The format is documented in README.md ("Vehicle files").
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from predcomp.errors import UsageError, VehicleFileError
from predcomp.tomlcheck import Table, candidate_paths, did_you_mean, read_toml_file
from predcomp.vehicle.tire import TyreParams
from predcomp.vehicle.vehicles import PRESET_NAMES, VehicleParams, describe, preset

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class Bound:
    """Admissible range of one numeric parameter (None: that side is unbounded)."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None

    def kwargs(self) -> dict[str, float | None]:
        """The bounds as `Table.number` keyword arguments."""
        return {"gt": self.gt, "ge": self.ge, "lt": self.lt, "le": self.le}

    def contains(self, value: float) -> bool:
        """True if ``value`` is finite and within the bounds."""
        return (math.isfinite(value)
                and (self.gt is None or value > self.gt) and (self.ge is None or value >= self.ge)
                and (self.lt is None or value < self.lt) and (self.le is None or value <= self.le))


# Physical bounds of every numeric VehicleParams field (SI units, as the key names say).
# Generous enough for anything from a small car to a heavy truck, tight enough to catch
# a wrong unit (degrees for radians, grams for kilograms, kW for W).
VEHICLE_BOUNDS: dict[str, Bound] = {
    "mass_kg": Bound(gt=0.0, le=60000.0),
    "yaw_inertia_kgm2": Bound(gt=0.0, le=1e6),
    "cg_to_front_m": Bound(gt=0.0, le=10.0),
    "cg_to_rear_m": Bound(gt=0.0, le=10.0),
    "cg_height_m": Bound(gt=0.0, le=3.0),
    "track_front_m": Bound(gt=0.0, le=3.0),
    "track_rear_m": Bound(gt=0.0, le=3.0),
    "wheel_radius_m": Bound(gt=0.0, le=1.5),
    "wheel_inertia_kgm2": Bound(gt=0.0, le=100.0),
    "length_m": Bound(gt=0.0, le=25.0),
    "width_m": Bound(gt=0.0, le=3.0),
    "front_overhang_m": Bound(ge=0.0, le=5.0),
    "roll_stiffness_front_fraction": Bound(ge=0.0, le=1.0),
    "load_transfer_lag_s": Bound(gt=0.0, le=2.0),
    "drag_coeff": Bound(ge=0.0, le=2.0),
    "frontal_area_m2": Bound(ge=0.0, le=15.0),
    "air_density_kgpm3": Bound(gt=0.0, le=2.0),
    "engine_power_w": Bound(gt=0.0, le=2e6),
    "max_accel_mps2": Bound(gt=0.0, le=15.0),
    "max_decel_mps2": Bound(gt=0.0, le=15.0),
    "drive_front_fraction": Bound(ge=0.0, le=1.0),
    "brake_front_fraction": Bound(ge=0.0, le=1.0),
    "steer_lag_s": Bound(gt=0.0, le=1.0),
    "steer_rate_max_radps": Bound(gt=0.0, le=10.0),
    "steer_max_rad": Bound(gt=0.0, le=1.2),
    "steer_delay_s": Bound(ge=0.0, le=1.0),
    "compliance_steer_front_deg_per_kn": Bound(ge=-2.0, le=2.0),
    "compliance_steer_rear_deg_per_kn": Bound(ge=-2.0, le=2.0),
}
# VehicleParams fields that are text (checked as non-empty strings, no bounds).
VEHICLE_TEXT_KEYS: tuple[str, ...] = ("name", "source")

# Bounds of every TyreParams field. Stiffness per load: passenger and truck tyres have
# K_y / Fz of about 8-30 /rad and K_x / Fz of about 10-40 (Pacejka 2012 ch. 4, App. 3).
TYRE_BOUNDS: dict[str, Bound] = {
    "nominal_load_n": Bound(gt=0.0, le=1e5),
    "lat_stiffness_peak_per_rad": Bound(ge=1.0, le=100.0),
    "lat_stiffness_load_ratio": Bound(gt=0.0, le=10.0),
    "lat_shape_c": Bound(gt=1.0, lt=2.0),
    "lat_curvature_e": Bound(ge=-10.0, lt=1.0),
    "long_stiffness_per_load": Bound(ge=1.0, le=100.0),
    "long_shape_c": Bound(gt=1.0, lt=2.0),
    "long_curvature_e": Bound(ge=-10.0, lt=1.0),
    "long_stiffness_load_slope": Bound(ge=-50.0, le=50.0),
    "long_stiffness_load_exp": Bound(ge=-5.0, le=5.0),
    "lat_friction": Bound(gt=0.0, le=3.0),
    "lat_friction_load_slope": Bound(gt=-1.0, lt=1.0),
    "long_friction": Bound(gt=0.0, le=3.0),
    "long_friction_load_slope": Bound(gt=-1.0, lt=1.0),
    "relaxation_length_long_m": Bound(ge=0.0, le=3.0),
    "relaxation_length_lat_m": Bound(ge=0.0, le=3.0),
    "rolling_resistance_coeff": Bound(ge=0.0, le=0.1),
    "slip_speed_floor_mps": Bound(gt=0.0, le=5.0),
}

# VehicleParams fields that are nested parameter tables: their class and bounds table.
_NESTED: dict[str, tuple[type, dict[str, Bound]]] = {"tyre": (TyreParams, TYRE_BOUNDS)}
VEHICLE_TABLE_KEYS: tuple[str, ...] = tuple(_NESTED)


def _field_names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


@functools.lru_cache(maxsize=1)
def _derived_keys() -> tuple[str, ...]:
    return tuple(describe(preset(PRESET_NAMES[0]))["derived"])


def is_preset_name(spec: str | Path) -> bool:
    """True if ``spec`` names a preset (as `predcomp.vehicle.vehicles.preset` accepts it)."""
    return isinstance(spec, str) and spec.strip().lower().replace("-", "_") in PRESET_NAMES


def _looks_like_path(spec: str | Path) -> bool:
    return isinstance(spec, Path) or spec.endswith(".toml") or "/" in spec or "\\" in spec


def _read_numbers(t: Table, raw: dict, bounds: Mapping[str, Bound], names: tuple[str, ...]) -> dict[str, float]:
    """The overrides of the numeric fields ``names`` given in ``raw``, bounds checked."""
    out: dict[str, float] = {}
    for name in names:
        if name not in raw:
            continue
        bound = bounds.get(name)
        if bound is None:  # a new dataclass field nobody gave bounds: refuse, never pass it unchecked
            t.checked(name, None, lambda _: "cannot be set from a vehicle file: predcomp.vehicle.vehicle_file "
                                            "has no bounds for it (a bug; please report)")
            continue
        value = t.number(name, **bound.kwargs())
        if not math.isnan(value):
            out[name] = value
    return out


def _unknown_keys(t: Table, raw: dict, known: tuple[str, ...], elsewhere: Mapping[str, str]) -> None:
    for name in raw:
        if name in known:
            continue
        if name in elsewhere:
            t.problem(f"unknown key here; {elsewhere[name]}", name)
        else:
            t.problem(f"unknown key{did_you_mean(name, known)}", name)


def _check_body(t: Table, v: VehicleParams, given: set[str]) -> None:
    """Cross-checks of the body dimensions, for the keys the file sets."""
    body = ("cg_to_front_m", "cg_to_rear_m", "front_overhang_m", "length_m")
    if given & set(body):
        inside = v.cg_to_front_m + v.cg_to_rear_m + v.front_overhang_m
        if inside > v.length_m:
            t.problem(f"the wheelbase {v.wheelbase_m:g} m plus the front overhang "
                      f"{v.front_overhang_m:g} m must fit into the body length, got {v.length_m:g} m",
                      "length_m" if "length_m" in given else next(k for k in body if k in given))
    for track in ("track_front_m", "track_rear_m"):
        if given & {track, "width_m"} and getattr(v, track) > v.width_m:
            t.problem(f"must not exceed width_m ({v.width_m:g} m), got {getattr(v, track):g}", track)


def vehicle_problems(data: Any, path: Path) -> tuple[VehicleParams | None, list[str]]:
    """Validate parsed vehicle-file TOML ``data`` as if read from ``path``.

    Parameters
    ----------
    data
        The parsed TOML document.
    path
        The file it came from (for the default ``name`` and ``source``).

    Returns
    -------
    (params, problems)
        The vehicle (None on any problem) and the problems, ``"dotted.key: message"``
        each, not yet prefixed by the file.
    """
    problems: list[str] = []
    top = Table(data, "", problems)
    raw: dict = data if isinstance(data, dict) else {}
    base: VehicleParams | None = None
    base_name = top.string("base") if "base" in raw else ""
    if "base" not in raw:
        top.problem(f"required key is missing: the preset the file starts from "
                    f"({', '.join(PRESET_NAMES)})", "base")
    elif base_name:
        if is_preset_name(base_name):
            base = preset(base_name)
        else:
            top.problem(f"must be a preset name, got '{base_name}'{did_you_mean(base_name, PRESET_NAMES)}"
                        f" (presets: {', '.join(PRESET_NAMES)})", "base")
    if "derived" in raw:
        top.problem("is output only (`predcomp vehicle show` computes it from the parameters); "
                    "remove it", "derived")
    name = top.string("name", path.stem)
    source = top.string("source", None, optional=True)

    vehicle_fields = _field_names(VehicleParams)
    numeric = tuple(n for n in vehicle_fields if n not in VEHICLE_TEXT_KEYS and n not in _NESTED)
    derived = {k: "it is derived from the parameters (output of `predcomp vehicle show`), not set"
               for k in _derived_keys()}
    given = set(raw) & set(vehicle_fields)
    overrides: dict[str, Any] = _read_numbers(top, raw, VEHICLE_BOUNDS, numeric)
    nested: dict[str, tuple[Table, dict[str, float]]] = {}
    for key, (cls, bounds) in _NESTED.items():
        if key not in raw:
            continue
        sub = top.table(key)
        sub_raw = raw[key] if isinstance(raw[key], dict) else {}
        sub_fields = _field_names(cls)
        nested[key] = (sub, _read_numbers(sub, sub_raw, bounds, sub_fields))
        _unknown_keys(sub, sub_raw, sub_fields,
                      {**{k: "it is a vehicle parameter: put it above the [" + key + "] table"
                          for k in vehicle_fields}, **derived})
    tables_hint = {k: f"it is a {key} parameter: put it under [{key}]"
                   for key, (cls, _) in _NESTED.items() for k in _field_names(cls)}
    _unknown_keys(top, raw, (*vehicle_fields, "base", "derived"), {**tables_hint, **derived})
    if problems or base is None:
        return None, problems

    for key, (sub, values) in nested.items():
        try:
            overrides[key] = dataclasses.replace(getattr(base, key), **values)
        except (ValueError, TypeError) as exc:  # the dataclass's own checks: last line of defence
            sub.problem(str(exc))
    if problems:
        return None, problems
    if source is None:
        source = f"custom vehicle file {path}, based on {base.name}: {base.source}"
    try:
        vehicle = dataclasses.replace(base, name=name, source=source, **overrides)
    except (ValueError, TypeError) as exc:
        top.problem(str(exc))
        return None, problems
    _check_body(top, vehicle, given)
    return (None if problems else vehicle), problems


def read_vehicle_file(path: Path, display: str | None = None) -> tuple[VehicleParams | None, list[str]]:
    """Read and validate one vehicle file.

    Parameters
    ----------
    path
        The file (already resolved).
    display
        How messages name the file (default: ``str(path)``).

    Returns
    -------
    (params, problems)
        The vehicle (None on any problem) and the problems, each prefixed by the file.
    """
    shown = str(path) if display is None else display
    data, problems = read_toml_file(path, shown, "a vehicle .toml file", "vehicle file not found")
    if data is None:
        return None, problems
    vehicle, problems = vehicle_problems(data, path)
    return vehicle, [f"{shown}: {p}" for p in problems]


def _candidates(raw: str | Path, relative_to: Path | None) -> list[Path]:
    """Where a vehicle file may be: beside ``relative_to`` (a file or folder), then the
    repository root (as a scenario's net); without ``relative_to`` the path as given."""
    if relative_to is None:
        return [Path(raw)]
    return candidate_paths(raw, relative_to if relative_to.is_dir() else relative_to.parent)


def resolve_vehicle(spec: str | Path, relative_to: Path | None = None) -> tuple[str, VehicleParams | None, list[str]]:
    """A preset name or vehicle file path, resolved and validated without raising.

    Parameters
    ----------
    spec
        A preset name (`predcomp.vehicle.vehicles.PRESET_NAMES`) or the path of a vehicle file.
    relative_to
        The file that names ``spec`` (a relative path is looked for beside it, then at
        the repository root), or a folder; None: relative to the working directory.

    Returns
    -------
    (vehicle_id, params, problems)
        The canonical preset name or the file's absolute path; the vehicle (None on any
        problem); the problems, one line each (a vehicle file's own are prefixed by
        ``spec``).
    """
    if is_preset_name(spec):
        vehicle = preset(str(spec))
        return vehicle.name, vehicle, []
    text = str(spec)
    if not text.strip() or not _looks_like_path(spec):
        try:
            preset(text)
        except UsageError as exc:  # the presets' own message, with its "did you mean"
            return text, None, [f"{exc}; or give the path of a vehicle .toml file"]
    tried = _candidates(spec, relative_to)
    for candidate in tried:
        if candidate.is_file():
            resolved = candidate.resolve()
            vehicle, problems = read_vehicle_file(resolved, display=text)
            logger.debug("vehicle file %s: %s", resolved, "ok" if vehicle else f"{len(problems)} problem(s)")
            return str(resolved), vehicle, problems
    folders = [p for p in tried if p.is_dir()]
    if folders:
        return text, None, [f"vehicle file '{text}' is a directory, expected a .toml file: {folders[0]}"]
    return text, None, [f"vehicle file '{text}' not found; tried "
                        f"{', '.join(str(p.absolute()) for p in tried)}"]


def load_vehicle(spec: str | Path, relative_to: Path | None = None) -> VehicleParams:
    """The vehicle a preset name or vehicle file describes.

    Parameters
    ----------
    spec
        A preset name or the path of a vehicle TOML file.
    relative_to
        See `resolve_vehicle`.

    Returns
    -------
    VehicleParams
        The preset, or the file's base preset with its overrides.

    Raises
    ------
    VehicleFileError
        Listing every problem of the file (``"file: dotted.key: message"``), or naming
        the unknown preset / the paths tried for a missing file.
    """
    _, vehicle, problems = resolve_vehicle(spec, relative_to)
    if problems or vehicle is None:
        raise VehicleFileError(problems or [f"{spec}: not a vehicle"])
    return vehicle


def base_preset(spec: str | Path, relative_to: Path | None = None) -> str:
    """The preset a vehicle is built on: the preset itself, or a vehicle file's ``base``.

    Raises `VehicleFileError` as `load_vehicle` does.
    """
    vehicle_id, vehicle, problems = resolve_vehicle(spec, relative_to)
    if problems or vehicle is None:
        raise VehicleFileError(problems or [f"{spec}: not a vehicle"])
    if is_preset_name(spec):
        return vehicle.name
    with open(vehicle_id, "rb") as f:
        return preset(tomllib.load(f)["base"]).name
