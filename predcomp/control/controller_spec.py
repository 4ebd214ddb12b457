"""Naming a user's controller by import path: ``module:factory`` or ``file.py:factory``,
optionally with keyword arguments, ``module:factory(lookahead_s=1.2, name="pp")``.

`parse_controller_spec` checks such a text and gives its canonical form (the label of its
runs) and the data a batch's run id hashes (the import path, the arguments and, for a
file, its sha256). `build_stack` turns a spec, a `SteeringController` object or a factory
into a controller stack for one run; a module is imported with the working folder on
``sys.path`` (as ``python -m`` would), a file from its path. Built-in names
(`predcomp.control.controllers.CONTROLLERS`) contain no ``:``; `split_controllers` splits a
comma-separated option value outside parentheses.
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import importlib.util
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from predcomp.control.external import ControllerSetup, ExternalStack
from predcomp.errors import UsageError

_FACTORY = re.compile(r"([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)\s*(?:\((.*)\))?", re.S)
_MODULE = re.compile(r"[A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*")


@dataclass(frozen=True)
class ControllerSpec:
    """A parsed ``target:factory(arguments)``.

    Attributes
    ----------
    target
        A dotted module name, or an absolute ``.py`` file path.
    factory
        The attribute of the module to call (dots allowed: ``Class.create``).
    arguments
        Keyword arguments (Python literals) passed after the `ControllerSetup`.
    file_sha256
        sha256 of the file when ``target`` is a file (editing it reruns its batch runs).
    """

    target: str
    factory: str
    arguments: dict[str, Any] = field(default_factory=dict)
    file_sha256: str | None = None

    @property
    def label(self) -> str:
        """The canonical text: arguments sorted by name, values as Python literals."""
        args = ", ".join(f"{k}={self.arguments[k]!r}" for k in sorted(self.arguments))
        return f"{self.target}:{self.factory}" + (f"({args})" if args else "")

    def hashed(self) -> dict[str, Any]:
        """What a batch run id hashes for this controller."""
        data: dict[str, Any] = {"import": f"{self.target}:{self.factory}", "arguments": self.arguments}
        if self.file_sha256 is not None:
            data["file_sha256"] = self.file_sha256
        return data


def is_import_spec(text: str) -> bool:
    """Whether a ``--controller`` value names user code (``target:factory``), not a built-in stack."""
    return ":" in text


def split_controllers(text: str) -> list[str]:
    """``"mpc,my.mod:make(a=1, b=2)"`` -> ``["mpc", "my.mod:make(a=1, b=2)"]`` (commas inside
    parentheses, brackets or quotes do not split)."""
    parts, depth, quote, cur = [], 0, "", []
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    parts.append("".join(cur).strip())
    return [p for p in parts if p]


def _literal_arguments(text: str, where: str) -> dict[str, Any]:
    try:
        call = ast.parse(f"f({text})", mode="eval").body
    except SyntaxError as exc:
        raise UsageError(f"{where}: arguments are not valid Python: ({text})") from exc
    if not isinstance(call, ast.Call) or call.args:
        raise UsageError(f"{where}: give keyword arguments only, e.g. (gain=1.5)")
    out: dict[str, Any] = {}
    for kw in call.keywords:
        if kw.arg is None:
            raise UsageError(f"{where}: give keyword arguments only, e.g. (gain=1.5)")
        try:
            value = ast.literal_eval(kw.value)
        except ValueError as exc:
            raise UsageError(f"{where}: argument {kw.arg}: only literals (numbers, strings, True/False/None, "
                             f"lists, dicts) are allowed") from exc
        out[kw.arg] = list(value) if isinstance(value, tuple) else value
    return out


def parse_controller_spec(text: str) -> ControllerSpec:
    """Parse ``module:factory``, ``path/to/file.py:factory``, each optionally ``(k=v, ...)``.

    A file path is made absolute (so worker processes find it) and must exist; a module
    is not imported here (`load_factory` does).

    Raises
    ------
    UsageError
        Not of that form, a missing file, or arguments that are not keyword literals.
    """
    where = f"--controller {text}"
    head, paren, tail = text.strip().partition("(")  # the factory follows the last ':' before '('
    target, sep, name = head.rpartition(":")
    rest = f"{name}{paren}{tail}"
    if not sep or not target:
        raise UsageError(f"{where}: expected module:factory or file.py:factory")
    m = _FACTORY.fullmatch(rest.strip())
    if m is None:
        raise UsageError(f"{where}: expected a factory name after ':', optionally with (keyword=value, ...)")
    arguments = _literal_arguments(m.group(2), where) if m.group(2) is not None else {}
    target = target.strip()
    if target.endswith(".py"):
        path = Path(target).expanduser()
        if not path.is_file():
            raise UsageError(f"{where}: file not found: {target}")
        return ControllerSpec(str(path.resolve()), m.group(1), arguments,
                              hashlib.sha256(path.read_bytes()).hexdigest())
    if _MODULE.fullmatch(target) is None:
        raise UsageError(f"{where}: {target!r} is neither a dotted module name nor a .py file")
    return ControllerSpec(target, m.group(1), arguments)


def load_factory(spec: ControllerSpec) -> Any:
    """The callable ``spec`` names (the module imported with the working folder on sys.path).

    Raises
    ------
    UsageError
        The module does not import, or has no such callable.
    """
    where = f"--controller {spec.label}"
    if spec.target.endswith(".py"):
        name = "predcomp_user_" + hashlib.sha256(spec.target.encode()).hexdigest()[:12]
        module = sys.modules.get(name)
        if module is None:
            loader_spec = importlib.util.spec_from_file_location(name, spec.target)
            if loader_spec is None or loader_spec.loader is None:
                raise UsageError(f"{where}: cannot import {spec.target}")
            module = importlib.util.module_from_spec(loader_spec)
            sys.modules[name] = module
            try:
                loader_spec.loader.exec_module(module)
            except Exception as exc:
                del sys.modules[name]
                raise UsageError(f"{where}: importing {spec.target} raised {type(exc).__name__}: {exc}") from exc
    else:
        cwd = os.getcwd()
        if cwd not in sys.path and "" not in sys.path:
            sys.path.insert(0, cwd)
        try:
            module = importlib.import_module(spec.target)
        except ImportError as exc:
            raise UsageError(f"{where}: cannot import module {spec.target!r} ({exc}); it must be importable "
                             f"from the working folder or the Python path") from exc
    obj: Any = module
    for part in spec.factory.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise UsageError(f"{where}: {spec.target} has no {spec.factory!r}")
    if not callable(obj):
        raise UsageError(f"{where}: {spec.factory!r} is not callable")
    return obj


def check_controller_names(names: list[str], option: str = "--controller") -> list[str]:
    """The canonical labels of option values: built-in stacks checked (with a "did you
    mean"), ``module:factory`` texts parsed (not imported).

    Raises
    ------
    UsageError
        Listing every unknown name or malformed spec.
    """
    from predcomp.control.controllers import CONTROLLERS
    from predcomp.tomlcheck import did_you_mean

    labels, problems = [], []
    for name in names:
        if is_import_spec(name):
            try:
                labels.append(parse_controller_spec(name).label)
            except UsageError as exc:
                problems.append(str(exc))
        elif name in CONTROLLERS:
            labels.append(name)
        else:
            problems.append(f"{option}: unknown '{name}'{did_you_mean(name, CONTROLLERS)}; choose from "
                            f"{', '.join(CONTROLLERS)}, or give module:factory (your own controller)")
    if problems:
        raise UsageError("\n".join(problems))
    return labels


def controller_label(controller: Any) -> str:
    """The ``controller`` column of a run: a built-in name, a spec's canonical text, or the
    object's ``name`` (its class name without one)."""
    if isinstance(controller, str):
        return parse_controller_spec(controller).label if is_import_spec(controller) else controller
    return str(getattr(controller, "name", None) or getattr(controller, "__name__", type(controller).__name__))


def _call(factory: Any, setup: ControllerSetup, arguments: dict[str, Any], label: str) -> Any:
    """``factory(setup, **arguments)``; a TypeError or ValueError (wrong or bad arguments) as
    a `UsageError` naming the controller."""
    try:
        return factory(setup, **arguments)
    except (TypeError, ValueError) as exc:
        raise UsageError(f"--controller {label}: {type(exc).__name__}: {exc}") from exc


def build_stack(controller: Any, setup: ControllerSetup) -> ExternalStack:
    """A controller stack for one run from a spec text, a factory, or a controller object.

    A spec's factory (and a class, or a callable without a ``step`` method) is called as
    ``factory(setup, **arguments)`` and must return an object with
    ``step(state, ref, time_s)``; an object with ``step`` is used as it is.
    """
    if isinstance(controller, str):
        spec = parse_controller_spec(controller)
        return ExternalStack(_call(load_factory(spec), setup, spec.arguments, spec.label), name=spec.label)
    if not isinstance(controller, type) and callable(getattr(controller, "step", None)):
        return ExternalStack(controller, name=controller_label(controller))
    if callable(controller):
        made = _call(controller, setup, {}, controller_label(controller))
        return ExternalStack(made, name=controller_label(made))
    raise UsageError(f"controller {controller!r}: expected a name, module:factory, a factory or an object "
                     f"with step(state, ref, time_s)")


__all__ = [
    "ControllerSpec", "build_stack", "check_controller_names", "controller_label", "is_import_spec", "load_factory",
    "parse_controller_spec", "split_controllers",
]
