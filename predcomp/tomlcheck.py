"""Reading untrusted TOML tables into typed values while collecting every problem.

A `Table` wraps one TOML table with its dotted key prefix. Each getter checks the
type and range of one key, records a readable problem (``"ego.speed_mps: must be
> 0, got -3"``) instead of raising, and returns a placeholder so reading goes on and
*all* problems of a file are reported at once. `Table.finish` reports unknown keys
with a "did you mean" hint.
"""

from __future__ import annotations

import difflib
import math
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

REQUIRED: Any = object()  # default meaning "the key must be given"


def did_you_mean(word: str, candidates: Sequence[str]) -> str:
    """Return ``" (did you mean 'x'?)"`` for a close candidate, else ``""``."""
    close = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def read_toml_file(path: Path, shown: str, expected: str,
                   not_found: str = "file not found") -> tuple[dict | None, list[str]]:
    """The TOML table of ``path``, or None and one problem line prefixed by ``shown``.

    ``expected`` completes "is a directory, expected ..."; ``not_found`` is the missing
    file's message. Empty files and syntax errors are problems too.
    """
    if path.is_dir():
        return None, [f"{shown}: is a directory, expected {expected}"]
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None, [f"{shown}: {not_found}"]
    except (OSError, UnicodeDecodeError) as exc:
        return None, [f"{shown}: cannot read: {exc}"]
    if not text.strip():
        return None, [f"{shown}: file is empty"]
    try:
        return tomllib.loads(text), []
    except tomllib.TOMLDecodeError as exc:
        return None, [f"{shown}: TOML syntax error: {exc}"]


def _type_name(value: Any) -> str:
    return {bool: "boolean", int: "integer", float: "number", str: "string",
            list: "array", dict: "table"}.get(type(value), type(value).__name__)


class Table:
    """One TOML table being read; problems go to the shared ``problems`` list."""

    def __init__(self, data: Any, prefix: str, problems: list[str]):
        self.prefix = prefix
        self.problems = problems
        self._used: set[str] = set()
        if isinstance(data, dict):
            self._data = data
        else:
            self._data = {}
            self.problem(f"must be a table, got {_type_name(data)}")

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def problem(self, message: str, name: str | None = None) -> None:
        where = self.key(name) if name is not None else (self.prefix or "(top level)")
        self.problems.append(f"{where}: {message}")

    def has(self, name: str) -> bool:
        return name in self._data

    def _raw(self, name: str, default: Any) -> Any:
        self._used.add(name)
        if name in self._data:
            return self._data[name]
        if default is REQUIRED:
            self.problem("required key is missing", name)
        return default

    def table(self, name: str) -> Table:
        """Sub-table ``name`` (empty when absent)."""
        self._used.add(name)
        return Table(self._data.get(name, {}), self.key(name), self.problems)

    def tables(self, name: str) -> list[Table]:
        """Array of tables ``name`` (``[[name]]``), empty when absent."""
        self._used.add(name)
        raw = self._data.get(name, [])
        if not isinstance(raw, list):
            self.problem(f"must be an array of tables, got {_type_name(raw)}", name)
            return []
        return [Table(item, f"{self.key(name)}[{i}]", self.problems) for i, item in enumerate(raw)]

    def number(self, name: str, default: Any = REQUIRED, *, gt: float | None = None,
               ge: float | None = None, lt: float | None = None, le: float | None = None,
               optional: bool = False) -> float:
        """A finite float (TOML int or float); range bounds are checked when given."""
        raw = self._raw(name, default)
        if raw is None and optional:
            return None  # type: ignore[return-value]
        if raw is REQUIRED:
            return math.nan
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            self.problem(f"must be a number, got {_type_name(raw)} {raw!r}", name)
            return math.nan
        value = float(raw)
        if not math.isfinite(value):
            self.problem(f"must be finite, got {raw}", name)
            return math.nan
        checks = ((gt, lambda v, b: v > b, ">"), (ge, lambda v, b: v >= b, ">="),
                  (lt, lambda v, b: v < b, "<"), (le, lambda v, b: v <= b, "<="))
        for bound, ok, sign in checks:
            if bound is not None and not ok(value, bound):
                self.problem(f"must be {sign} {bound:g}, got {raw:g}", name)
                return math.nan
        return value

    def integer(self, name: str, default: Any = REQUIRED, *, ge: int | None = None,
                le: int | None = None) -> int:
        raw = self._raw(name, default)
        if raw is REQUIRED:
            return -1
        if isinstance(raw, bool) or not isinstance(raw, int):
            self.problem(f"must be an integer, got {_type_name(raw)} {raw!r}", name)
            return -1
        if ge is not None and raw < ge:
            self.problem(f"must be >= {ge}, got {raw}", name)
        elif le is not None and raw > le:
            self.problem(f"must be <= {le}, got {raw}", name)
        return raw

    def string(self, name: str, default: Any = REQUIRED, *, optional: bool = False) -> str:
        raw = self._raw(name, default)
        if raw is None and optional:
            return None  # type: ignore[return-value]
        if raw is REQUIRED:
            return ""
        if not isinstance(raw, str) or not raw.strip():
            self.problem(f"must be a non-empty string, got {_type_name(raw)} {raw!r}", name)
            return ""
        return raw

    def choice(self, name: str, choices: Sequence[str], default: Any = REQUIRED) -> str:
        raw = self.string(name, default)
        if raw and raw not in choices:
            self.problem(f"must be one of {', '.join(choices)}; got '{raw}'"
                         f"{did_you_mean(raw, choices)}", name)
            return ""
        return raw

    def boolean(self, name: str, default: Any = REQUIRED) -> bool:
        raw = self._raw(name, default)
        if raw is REQUIRED:
            return False
        if not isinstance(raw, bool):
            self.problem(f"must be true or false, got {_type_name(raw)} {raw!r}", name)
            return False
        return raw

    def strings(self, name: str, default: Any = REQUIRED, *, non_empty: bool = True) -> tuple[str, ...]:
        raw = self._raw(name, default)
        if raw is REQUIRED:
            return ()
        if not isinstance(raw, (list, tuple)) or not all(isinstance(x, str) and x for x in raw):
            self.problem(f"must be an array of non-empty strings, got {raw!r}", name)
            return ()
        if non_empty and not raw:
            self.problem("must not be empty", name)
        return tuple(raw)

    def checked(self, name: str, value: Any, check: Callable[[Any], str | None]) -> None:
        """Record ``check(value)``'s message (if any) against key ``name``."""
        message = check(value)
        if message:
            self.problem(message, name)

    def finish(self) -> None:
        """Report keys that no getter asked for."""
        known = sorted(self._used)
        for name in self._data:
            if name not in self._used:
                self.problem(f"unknown key{did_you_mean(name, known)}", name)


def repo_root(start: Path) -> Path | None:
    """The nearest folder at or above ``start`` holding pyproject.toml or sumo_nets/: where
    a configuration file's relative paths are looked up after its own folder."""
    for folder in (start, *start.parents):
        if (folder / "pyproject.toml").is_file() or (folder / "sumo_nets").is_dir():
            return folder
    return None


def candidate_paths(raw: str | Path, folder: Path) -> list[Path]:
    """Where a configuration file's relative path ``raw`` may be: in ``folder`` (the naming
    file's), then at the repository root (`repo_root`), then among the shipped files
    (`predcomp.shipped.shipped_root`: a copied shipped scenario still finds its net); an
    absolute path as given."""
    from predcomp.shipped import shipped_root

    path = Path(raw)
    if path.is_absolute():
        return [path]
    tried = [folder / path]
    for root in (repo_root(folder.resolve()), shipped_root()):
        if root is not None and root / path not in tried and root.resolve() / path not in tried:
            tried.append(root / path)
    return tried
