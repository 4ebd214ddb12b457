"""Writing a run's results folder: trace.csv and metrics.json, never half-written.

Each file is written to a temporary name in the same folder and moved into place
with `os.replace` (atomic on POSIX), metrics.json last: a folder with a
metrics.json holds a complete run. Values that JSON cannot hold (NaN, inf) are
written as null / "inf" strings so every reader can parse the file.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Any

import pandas as pd

from predcomp.errors import UsageError
from predcomp.files import atomic_file

TRACE_FILE = "trace.csv"
METRICS_FILE = "metrics.json"


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that readers see the old file or the new one, never a part.

    The file gets the mode any new file gets under the user's umask
    (`predcomp.files.atomic_file`), not mkstemp's owner-only 0600.
    """
    with atomic_file(path, "w") as fh:
        fh.write(text)


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if hasattr(value, "item"):  # numpy scalars
        return _json_safe(value.item())
    return value


def metrics_json(metrics: dict) -> str:
    """``metrics`` as strict JSON (NaN -> null, ±inf -> "inf"/"-inf"), keys in order."""
    return json.dumps({k: _json_safe(v) for k, v in metrics.items()}, indent=2, allow_nan=False) + "\n"


def write_run(out_dir: Path, trace: pd.DataFrame, metrics: dict) -> None:
    """Write ``out_dir/trace.csv`` then ``out_dir/metrics.json``, each atomically.

    Raises
    ------
    UsageError
        If ``out_dir`` exists and is not a folder, or cannot be written.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"--out {out_dir}: exists and is not a folder")
    try:
        write_atomic(out_dir / TRACE_FILE, trace.to_csv(index=False, float_format="%.9g"))
        write_atomic(out_dir / METRICS_FILE, metrics_json(metrics))
    except OSError as exc:
        raise UsageError(f"cannot write results to {out_dir}: {exc.strerror or exc}") from exc


def run_folder_name(scenario: str, controller: str) -> str:
    """``<scenario>__<controller>``, the sub-folder of one of several runs of `predcomp run`; a
    controller label with characters a folder name should not hold (a user's
    ``module:factory(k=v)``) is spelled with ``_`` and an 8-digit hash of the label."""
    safe = re.sub(r"[^A-Za-z0-9_.+-]+", "_", controller).strip("_")
    if safe != controller:
        import hashlib

        safe = f"{safe[:60]}-{hashlib.sha256(controller.encode()).hexdigest()[:8]}"
    return f"{scenario}__{safe}"


def _is_run_folder(path: Path) -> bool:
    """Holds only a run's files (and their temporary names), as `write_run` leaves them."""
    return path.is_dir() and all(
        p.is_file() and (p.name in (TRACE_FILE, METRICS_FILE) or re.fullmatch(r"\..+\.tmp", p.name))
        for p in path.iterdir())


def check_run_out(out_dir: Path, overwrite: bool = False) -> None:
    """Refuse to write `predcomp run` results into a folder that holds something else.

    ``out_dir`` may be missing, empty, or an earlier result of `predcomp run` (a run's
    trace.csv and metrics.json, or sub-folders that each hold only those); anything
    else needs ``overwrite``.

    Raises
    ------
    UsageError
        ``out_dir`` is a file, or holds other files and ``overwrite`` is False.
    """
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"--out {out_dir}: exists and is not a folder")
    if overwrite or not out_dir.is_dir():
        return
    entries = list(out_dir.iterdir())
    if not entries or _is_run_folder(out_dir) or all(_is_run_folder(p) for p in entries):
        return
    other = sorted(p.name for p in entries if not (p.name in (TRACE_FILE, METRICS_FILE) or _is_run_folder(p)))
    raise UsageError(f"--out {out_dir}: not empty and not an earlier `predcomp run` result (it holds "
                     f"{', '.join(other[:3])}{', ...' if len(other) > 3 else ''}); choose a new folder "
                     f"or give --overwrite")


def read_metrics(run_dir: Path) -> dict:
    """Load a run's metrics.json (strict JSON as written by `write_run`)."""
    return json.loads((Path(run_dir) / METRICS_FILE).read_text(encoding="utf-8"))
