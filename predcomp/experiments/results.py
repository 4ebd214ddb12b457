"""Writing a run's results folder: trace.csv and metrics.json, never half-written.

Each file is written to a temporary name in the same folder and moved into place
with `os.replace` (atomic on POSIX), metrics.json last: a folder with a
metrics.json holds a complete run. Values that JSON cannot hold (NaN, inf) are
written as null / "inf" strings so every reader can parse the file.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import pandas as pd

from predcomp.errors import UsageError

TRACE_FILE = "trace.csv"
METRICS_FILE = "metrics.json"


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that readers see the old file or the new one, never a part."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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


def read_metrics(run_dir: Path) -> dict:
    """Load a run's metrics.json (strict JSON as written by `write_run`)."""
    return json.loads((Path(run_dir) / METRICS_FILE).read_text(encoding="utf-8"))
