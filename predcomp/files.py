"""Writing result files atomically with the mode the user's umask gives, and reading a model archive.

`atomic_file` writes to a temporary name in the target's folder and moves it into
place with `os.replace` (atomic on POSIX), so a reader sees the old file or the new
one, never a part. ``tempfile.mkstemp`` creates its file 0600 whatever the umask;
the file is set to ``0666 & ~umask`` before the move, as ``open()`` would have made it.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import IO

_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process's umask: Linux's /proc/self/status, else read by setting it and putting it
    back (under a lock; another thread creating a file meanwhile would get 022)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "w") -> Iterator[IO]:
    """Open a temporary file beside ``path`` (``"w"``: text, UTF-8, no newline translation;
    ``"wb"``: bytes); on a clean exit flush, fsync, set the umask's mode and move it to
    ``path``; on an exception remove it and leave ``path`` as it was."""
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with (os.fdopen(fd, "w", encoding="utf-8", newline="") if mode == "w" else os.fdopen(fd, "wb")) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
            os.fchmod(fh.fileno(), 0o666 & ~current_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_archive(path: Path) -> tuple[dict, dict]:
    """A model file's JSON ``header`` and its other arrays (an ``.npz`` without pickles, as the
    estimators' and the dynamics residual's files are). Raises what reading a foreign, empty
    or truncated file raises (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile);
    the loaders turn those into their own messages."""
    import json

    import numpy as np

    with np.load(path, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    return json.loads(str(arrays.pop("header"))), arrays
