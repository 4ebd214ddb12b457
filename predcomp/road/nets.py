"""Building the shipped SUMO networks with netconvert and checking the committed builds.

This module owns running netconvert (from the ``eclipse-sumo`` wheel, or the
``netconvert`` on ``PATH``) on each network folder's ``<name>.netccfg``, and the
comparison of a committed ``.net.xml`` with a fresh build that ignores the
volatile parts of netconvert's output (the XML comment header with the date,
version and absolute paths). A network folder is a directory under the networks
root that holds ``<folder name>.netccfg``.
"""

from __future__ import annotations

import difflib
import logging
import os
import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from predcomp.errors import NetBuildError, UsageError

logger = logging.getLogger(__name__)

_COMMENT_RE = re.compile(r"<!--.*?-->", re.DOTALL)


def find_sumo_tool(name: str) -> Path:
    """Path of a SUMO tool binary (``netconvert``, ``netgenerate``, ...): the ``sumo``
    wheel's ``bin/<name>``, else ``PATH``.

    Raises
    ------
    NetBuildError
        If neither exists.
    """
    try:
        import sumo  # the eclipse-sumo wheel

        cand = Path(sumo.SUMO_HOME) / "bin" / name
        if cand.is_file() and os.access(cand, os.X_OK):
            return cand
    except ImportError:
        pass
    found = shutil.which(name)
    if found:
        return Path(found)
    raise NetBuildError(f"{name} not found: install the eclipse-sumo wheel (pip install eclipse-sumo) or put "
                        f"{name} on PATH")


def find_netconvert() -> Path:
    """Path of the netconvert binary (`find_sumo_tool`)."""
    return find_sumo_tool("netconvert")


def net_folders(root: Path) -> list[Path]:
    """Network folders under `root` (sorted): subdirectories holding ``<name>/<name>.netccfg``.

    Raises
    ------
    UsageError
        If `root` is not a directory or holds no network folder.
    """
    root = Path(root)
    if not root.is_dir():
        raise UsageError(f"{root}: not a directory")
    folders = sorted(p for p in root.iterdir() if p.is_dir() and (p / f"{p.name}.netccfg").is_file())
    if not folders:
        raise UsageError(f"{root}: no network folders (expected <name>/<name>.netccfg)")
    return folders


def build_net(folder: Path, output: Path | None = None) -> Path:
    """Run netconvert on ``folder/<name>.netccfg``.

    Parameters
    ----------
    folder
        The network folder.
    output
        Where to write the net; default: the config's own output (``<name>.net.xml``
        in the folder).

    Returns
    -------
    Path
        The written ``.net.xml``, with netconvert's leading comment (build date,
        version, absolute paths) removed so that rebuilds are byte-identical.

    Raises
    ------
    NetBuildError
        If netconvert is missing, fails, or writes nothing; the message carries
        netconvert's stderr.
    """
    folder = Path(folder).resolve()
    cfg = folder / f"{folder.name}.netccfg"
    if not cfg.is_file():
        raise NetBuildError(f"{cfg}: no such netconvert configuration")
    out = (folder / f"{folder.name}.net.xml") if output is None else Path(output).resolve()
    cmd = [str(find_netconvert()), "-c", cfg.name, "--output-file", str(out)]
    logger.debug("running %s in %s", " ".join(cmd), folder)
    try:
        proc = subprocess.run(cmd, cwd=folder, capture_output=True, text=True, timeout=300, check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise NetBuildError(f"{cfg}: netconvert could not run: {exc}") from exc
    if proc.returncode != 0:
        raise NetBuildError(f"{cfg}: netconvert failed (exit {proc.returncode}):\n{proc.stderr.strip()}")
    if not out.is_file():
        raise NetBuildError(f"{cfg}: netconvert wrote no {out}:\n{proc.stderr.strip()}")
    if proc.stderr.strip():
        logger.warning("%s: netconvert said:\n%s", folder.name, proc.stderr.strip())
    strip_volatile_header(out)
    return out


def build_all(root: Path) -> list[Path]:
    """Rebuild every network folder under `root`; returns the nets written."""
    return [build_net(f) for f in net_folders(root)]


def _content_lines(text: str) -> list[str]:
    """Net XML without comments and blank lines: what a rebuild must reproduce."""
    return [ln.rstrip() for ln in _COMMENT_RE.sub("", text).splitlines() if ln.strip()]


def compare_net_files(committed: Path, fresh: Path, max_lines: int = 40) -> list[str]:
    """Differences between two ``.net.xml`` files, ignoring XML comments (netconvert's volatile header).

    Returns
    -------
    list of str
        Empty if equal, else a unified diff truncated to `max_lines` lines.
    """
    committed, fresh = Path(committed), Path(fresh)
    if not committed.is_file():
        return [f"{committed}: missing (run `predcomp nets build`)"]
    a = _content_lines(committed.read_text(encoding="utf-8"))
    b = _content_lines(fresh.read_text(encoding="utf-8"))
    if a == b:
        return []
    diff = list(difflib.unified_diff(a, b, fromfile=str(committed), tofile="fresh build", lineterm="", n=1))
    if len(diff) > max_lines:
        diff = diff[:max_lines] + [f"... ({len(diff) - max_lines} more diff lines)"]
    return diff


@dataclass(frozen=True)
class NetCheck:
    """Result of comparing one committed net with a fresh build."""

    name: str
    differences: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.differences


def check_net(folder: Path) -> NetCheck:
    """Build `folder` into a temporary file and compare it with the committed net."""
    folder = Path(folder).resolve()
    with tempfile.TemporaryDirectory(prefix="predcomp_net_") as tmp:
        fresh = build_net(folder, output=Path(tmp) / f"{folder.name}.net.xml")
        diff = compare_net_files(folder / f"{folder.name}.net.xml", fresh)
    return NetCheck(folder.name, tuple(diff))


def check_all(root: Path) -> list[NetCheck]:
    """`check_net` for every network folder under `root`."""
    return [check_net(f) for f in net_folders(root)]


def strip_volatile_header(net: Path) -> None:
    """Remove netconvert's leading comment block (date, version, absolute paths) from a written net.

    Keeps committed nets byte-stable across machines and rebuilds.
    """
    text = Path(net).read_text(encoding="utf-8")
    head, sep, rest = text.partition("?>")
    if not sep:
        return
    stripped = re.sub(r"^\s*<!--.*?-->", "", rest, count=1, flags=re.DOTALL)
    Path(net).write_text(head + sep + stripped, encoding="utf-8")
