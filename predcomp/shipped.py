"""Where the shipped scenarios and SUMO nets are, and copying them into a working folder.

An installed predcomp carries them as package data (``predcomp/data/scenarios``,
``predcomp/data/sumo_nets``); a checkout has them at its root beside ``predcomp/``.
`shipped_root` is whichever holds them, `init_folder` copies both into a folder of the
user's (``predcomp init DIR``), where they run as in a checkout.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from predcomp.errors import UsageError

_PACKAGE = Path(__file__).resolve().parent
SHIPPED = ("scenarios", "sumo_nets")


def shipped_root() -> Path:
    """The folder holding ``scenarios/`` and ``sumo_nets/``: the installed package's data,
    else the checkout's root (the folder above the package)."""
    data = _PACKAGE / "data"
    if all((data / name).is_dir() for name in SHIPPED):
        return data
    return _PACKAGE.parent


def init_folder(dest: Path, force: bool = False) -> list[Path]:
    """Copy the shipped ``scenarios/`` and ``sumo_nets/`` into ``dest`` (created if missing).

    Returns
    -------
    list of Path
        The two folders written.

    Raises
    ------
    UsageError
        ``dest`` is a file, one of the two folders exists there already (without
        ``force``), or the shipped files are missing.
    """
    dest = Path(dest)
    if dest.exists() and not dest.is_dir():
        raise UsageError(f"{dest}: exists and is not a folder")
    root = shipped_root()
    missing = [name for name in SHIPPED if not (root / name).is_dir()]
    if missing:
        raise UsageError(f"the shipped {' and '.join(missing)} are not in {root}: reinstall predcomp")
    there = [str(dest / name) for name in SHIPPED if (dest / name).exists()]
    if there and not force:
        raise UsageError(f"{', '.join(there)} exist(s) already: choose another folder or give --force")
    written = []
    for name in SHIPPED:
        shutil.copytree(root / name, dest / name, dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        written.append(dest / name)
    return written
