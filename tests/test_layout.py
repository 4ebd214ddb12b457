"""The package layout (issue 18): layers, no import cycles, one home for libsumo, module
size, and the public names of `predcomp`.

The import graph is read from the source (every ``import`` statement, lazy ones inside
functions included), so a cycle hidden behind a function-level import fails here too.
"""

from __future__ import annotations

import ast
import functools
import importlib
import inspect
from pathlib import Path

import pytest

import predcomp

PACKAGE = Path(predcomp.__file__).resolve().parent
#: lowest first; a module may import its own layer and the ones before it
LAYERS = (
    ("predcomp.errors", "predcomp.scalar", "predcomp.tomlcheck", "predcomp.files", "predcomp.shipped"),
    ("predcomp.learning",),
    ("predcomp.vehicle",),
    ("predcomp.road",),
    ("predcomp.control",),
    ("predcomp.scenario",),
    ("predcomp.sim",),
    ("predcomp.experiments",),
    ("predcomp.cli",),
    ("predcomp.__main__",),
)
#: "about 800 lines" (the issue); a module over it must hold one concept that cannot be split
MAX_LINES = 850
#: the only code that imports libsumo / traci; bench_loop's growth loop is a user's plugin loop
SUMO_API_MODULES = ("predcomp.sim.sumo_bridge", "predcomp.experiments.bench_loop")


def within(module: str, package: str) -> bool:
    """``module`` is ``package`` or inside it."""
    return module == package or module.startswith(package + ".")


def module_files() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
        out[".".join(parts).removesuffix(".__init__")] = path
    return out


@functools.cache
def import_nodes(path: Path) -> tuple[ast.Import | ast.ImportFrom, ...]:
    """Every import statement of ``path``, lazy ones inside functions included (parsed once)."""
    return tuple(n for n in ast.walk(ast.parse(path.read_text())) if isinstance(n, (ast.Import, ast.ImportFrom)))


def imported_modules(path: Path, known: dict[str, Path]) -> set[str]:
    """The predcomp modules ``path`` imports (``from pkg import sub`` counts as ``pkg.sub``)."""
    found = set()
    for node in import_nodes(path):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            for alias in node.names:
                sub = f"{node.module}.{alias.name}"
                found.add(sub if sub in known else node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return {m for m in found if m in known and m != "predcomp"}


def layer_of(module: str) -> int:
    for i, prefixes in enumerate(LAYERS):
        if any(within(module, p) for p in prefixes):
            return i
    raise AssertionError(f"{module} is in no layer: add it to LAYERS")


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    return sorted(f"{m} -> {d}" for m, deps in graph.items() if m != "predcomp" for d in deps
                  if layer_of(d) > layer_of(m))


def modules_in_cycles(graph: dict[str, set[str]]) -> list[str]:
    def reachable(start):
        seen, todo = set(), [start]
        while todo:
            for nxt in graph[todo.pop()]:
                if nxt not in seen:
                    seen.add(nxt)
                    todo.append(nxt)
        return seen

    return sorted(m for m in graph if m in reachable(m))


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    known = module_files()
    return {m: imported_modules(p, known) - {m} for m, p in known.items()}


def test_every_import_goes_down_the_layers(graph):
    assert upward_imports(graph) == []


def test_there_are_no_import_cycles(graph):
    assert modules_in_cycles(graph) == []


def test_the_checks_see_a_lazy_import_a_cycle_and_an_upward_import(tmp_path):
    probe = tmp_path / "a.py"
    probe.write_text("def f():\n    from predcomp.sim import b\n")
    known = {"predcomp.road.a": probe, "predcomp.sim.b": probe, "predcomp.sim.c": probe}
    deps = imported_modules(probe, known)
    assert deps == {"predcomp.sim.b"}
    graph = {"predcomp.road.a": deps, "predcomp.sim.b": {"predcomp.sim.c"}, "predcomp.sim.c": {"predcomp.sim.b"}}
    assert upward_imports(graph) == ["predcomp.road.a -> predcomp.sim.b"]
    assert modules_in_cycles(graph) == ["predcomp.sim.b", "predcomp.sim.c"]


def test_private_names_stay_inside_their_package():
    """An underscore name may be shared between the modules of one package (the MPC's
    kernels, the bridge's mixins), never imported from another package."""
    offenders = []
    for module, path in module_files().items():
        package = module.rsplit(".", 1)[0] if path.name != "__init__.py" else module
        for node in import_nodes(path):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and (node.module or "").startswith("predcomp"):
                source_package = node.module.rsplit(".", 1)[0]
                offenders += [f"{module}: {node.module}.{a.name}" for a in node.names
                              if a.name.startswith("_") and not a.name.startswith("__")
                              and not within(package, source_package)]
    assert offenders == []


def test_only_the_bridge_imports_libsumo_or_traci():
    offenders = []
    for module, path in module_files().items():
        if any(within(module, m) for m in SUMO_API_MODULES):
            continue
        for node in import_nodes(path):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
            offenders += [f"{module}: {n}" for n in names if n.split(".")[0] in ("libsumo", "traci")]
    assert offenders == []


def test_no_module_is_over_about_800_lines():
    long = {m: n for m, p in module_files().items() if (n := len(p.read_text().splitlines())) > MAX_LINES}
    assert long == {}


@pytest.mark.parametrize("name", sorted(predcomp.PUBLIC))
def test_public_name_comes_from_its_documented_module(name):
    """The documented module defines the name, or is a package that exports it in __all__
    from one of its submodules (`predcomp.sim.sumo_bridge`)."""
    obj = getattr(predcomp, name)
    home = predcomp.PUBLIC[name]
    module = importlib.import_module(home)
    assert getattr(module, name) is obj
    if inspect.isclass(obj) or inspect.isfunction(obj):
        if hasattr(module, "__path__"):
            assert name in module.__all__ and obj.__module__.startswith(home + ".")
        else:
            assert obj.__module__ == home


def test_an_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        predcomp.nope  # noqa: B018


def public_table() -> str:
    """`predcomp.PUBLIC` as the README's table: one row per defining module, in order."""
    rows: dict[str, list[str]] = {}
    for name, module in predcomp.PUBLIC.items():
        rows.setdefault(module, []).append(f"`{name}`")
    lines = ["| names | defined in |", "|---|---|"]
    lines += [f"| {', '.join(names)} | `{module}` |" for module, names in rows.items()]
    return "\n".join(lines) + "\n"


def test_the_readme_lists_the_public_names():
    readme = (PACKAGE.parent / "README.md").read_text()
    assert public_table() in readme


def readme_module_table() -> dict[str, set[str]]:
    """Folder ("" for predcomp/ itself) -> the modules its row of the README's table names."""
    readme = (PACKAGE.parent / "README.md").read_text()
    section = readme[readme.index("## Architecture"):readme.index("## Command-line reference")]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 3 and cells[0].startswith("`") and cells[0].endswith("/`"):
            folder = cells[0].strip("`").removeprefix("predcomp/")
            rows[folder] = {m.strip("`").rstrip("/") for m in cells[1].split(", ")}
    return rows


def test_the_readme_table_names_every_module_in_its_folder():
    actual: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        folder = path.parent.relative_to(PACKAGE).as_posix()
        folder = "" if folder == "." else folder + "/"
        if path.name == "__init__.py":  # a subpackage: its parent's row names it as `name/`
            if folder:
                parent = str(Path(folder).parent)
                actual.setdefault("" if parent == "." else parent + "/", set()).add(Path(folder).name)
            continue
        if path.name != "__main__.py":
            actual.setdefault(folder, set()).add(path.stem)
    # predcomp/'s row lists its modules; the top-level subpackages have rows of their own
    actual[""] -= {init.parent.name for init in PACKAGE.glob("*/__init__.py")}
    assert readme_module_table() == actual
