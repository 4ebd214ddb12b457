"""What starting SUMO needs from the machine: the ``sumo`` executable and a free TraCI port."""

from __future__ import annotations

import os
import shutil
import socket
from pathlib import Path

from predcomp.errors import SumoError


def sumo_binary(gui: bool = False) -> Path:
    """Locate the ``sumo`` (or ``sumo-gui``) executable.

    Looks in the eclipse-sumo wheel, then ``$SUMO_HOME/bin``, then ``PATH``.

    Parameters
    ----------
    gui
        Look for ``sumo-gui`` instead of ``sumo``.

    Returns
    -------
    Path
        The executable.

    Raises
    ------
    SumoError
        If it is nowhere to be found.
    """
    name = "sumo-gui" if gui else "sumo"
    candidates: list[Path] = []
    try:
        import sumo as sumo_wheel  # eclipse-sumo wheel

        candidates.append(Path(sumo_wheel.SUMO_HOME) / "bin" / name)
    except (ImportError, AttributeError):
        pass
    if os.environ.get("SUMO_HOME"):
        candidates.append(Path(os.environ["SUMO_HOME"]) / "bin" / name)
    for cand in candidates:
        if cand.is_file() and os.access(cand, os.X_OK):
            return cand
    found = shutil.which(name)
    if found:
        return Path(found)
    raise SumoError(f"cannot find the '{name}' executable (install the eclipse-sumo wheel: pip install eclipse-sumo)")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("localhost", 0))
        return int(s.getsockname()[1])
