"""The README's robust table (`predcomp reproduce`'s readme_table.md): its cells, its headline
cells and a rerun of them with the settings the table states.

The headline cells are chosen by rule from the table itself, so that they follow it when it
is regenerated: on each test condition and on the first band and the first lane-keeping
condition, the `mpc` RMS and the learned stack with the largest median RMS reduction (the
ceilings `mpc-ideal`, `mpc-true` and the true-error oracles are not learned stacks).

    python tests/readme_table.py        # rerun the headline cells, print them as JSON
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass
from pathlib import Path

from predcomp.experiments import robust

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
NOT_LEARNED = ("mpc-ideal", "mpc-true", "mpc+oracle", "mpc+oracle-model")


def robust_rows() -> tuple[str, dict[str, list[str]]]:
    """The table's header line and its rows by condition (cells stripped)."""
    m = re.search(r"<!-- robust-table:begin -->\n(.*?)\n<!-- robust-table:end -->", README.read_text(), re.S)
    if not m:
        raise ValueError("README lacks the robust table markers")
    lines = [line for line in m.group(1).strip().splitlines() if line.startswith("|")]
    rows = {}
    for line in lines[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = cells
    return lines[0], rows


def mpc_settings() -> dict[str, dict[str, float]]:
    """The tuned settings the table was measured with (its settings line)."""
    text = README.read_text()
    m = re.search(r"`mpc` and every compensated stack (.*?); `mpc-ideal` (.*?)\.(?: |\n)", text)
    if not m:
        raise ValueError("README lacks the MPC settings line of the robust table")
    c = re.search(r"Compensation \(selected on the training DLCs with the true error\): (.*?)\.\n", text)

    d = re.search(r"`mpc\+elm-dynamics` and its ceiling `mpc-true` (.*?): a ceiling", text)

    def parse(part: str) -> dict[str, float]:
        pairs = [p.split(" = ") for p in part.split(", ") if " = " in p]
        return {k: (int(float(v)) if k.endswith("_steps") else float(v)) for k, v in pairs}
    return {"mpc": parse(m.group(1)), "mpc-ideal": parse(m.group(2)),
            "mpc+elm-dynamics": parse(d.group(1)) if d else parse(m.group(1)),
            "compensation": parse(c.group(1)) if c else {}}


def bracket(cell: str) -> tuple[float, float, float]:
    """'+58 % [+55, +61]' or '0.058 [0.056, 0.061]' -> (median, p10, p90)."""
    nums = [float(x) for x in re.findall(r"[-+]?\d+(?:\.\d+)?", cell)[:3]]
    return nums[0], nums[1], nums[2]


@dataclass(frozen=True)
class Cell:
    """One headline cell: a condition, a controller, its median (m for `mpc`, % otherwise)."""

    condition: str
    controller: str
    median: float


def headline_cells() -> list[Cell]:
    """The cells named in the module docstring, from the README's table."""
    header, rows = robust_rows()
    cols = [c.strip() for c in header.strip("|").split("|")]
    stacks = {i: re.search(r"`([^`]+)` RMS reduction", c).group(1) for i, c in enumerate(cols)
              if "RMS reduction" in c}
    learned = {i: name for i, name in stacks.items() if name not in NOT_LEARNED}
    mpc_col = next(i for i, c in enumerate(cols) if "`mpc` RMS" in c)
    groups = {c.name: c.group for c in robust.default_conditions()}
    chosen = [name for name in rows if groups.get(name) == "test"]
    chosen += [next(name for name in rows if groups.get(name) == g) for g in ("band", "lane keeping")]
    cells = []
    for name in chosen:
        row = rows[name]
        cells.append(Cell(name, "mpc", bracket(row[mpc_col])[0]))
        best = max((i for i in learned if row[i]), key=lambda i: bracket(row[i])[0])
        cells.append(Cell(name, learned[best], bracket(row[best])[0]))
    return cells


def rerun(cells: list[Cell], workers: int = 2) -> dict[tuple[str, str], float]:
    """The cells' medians from a rerun: the shipped training runs, the table's settings, its
    10 perturbations. Returns {(condition, controller): median} (m for `mpc`, % otherwise)."""
    from predcomp.experiments import dynamics, residual
    from predcomp.experiments.reproduce import SELECTED
    from predcomp.experiments.runs import collect
    from predcomp.experiments.tuning import with_mpc
    from predcomp.learning.training import TrainSettings
    from predcomp.scenario import load_scenarios

    settings = mpc_settings()

    def as_measured(sc, ctrl=None):
        sc = with_mpc(sc, settings["mpc"])
        if ctrl in (dynamics.STACK, "mpc-true"):  # at the stack's own settings, its ceiling too
            sc = with_mpc(sc, settings[dynamics.STACK])
        spec = dataclasses.replace(sc.compensator, **{**SELECTED, **settings["compensation"]})
        return dataclasses.replace(sc, compensator=spec)

    by_name = {c.name: c for c in robust.default_conditions()}
    conditions = tuple(by_name[name] for name in dict.fromkeys(c.condition for c in cells))
    if any(c.vehicle for c in conditions):
        raise ValueError("headline cells on another vehicle need its own training tables")
    controllers = tuple(dict.fromkeys(["mpc", *(c.controller for c in cells)]))
    training = [as_measured(sc) for sc in load_scenarios([REPO / "scenarios" / "training"])]
    paper, _ = collect(training)
    tables = {"paper": paper}
    if residual.STACK in controllers:
        tables["residual"] = residual.dagger(training, paper, TrainSettings())[0]
    if dynamics.STACK in controllers:  # as `predcomp reproduce` trains and selects it
        family = settings[dynamics.STACK]
        model, _ = dynamics.train(training, family=family)
        tables["dynamics"] = dynamics.select_gain(training, model, family=family)[0]
    rows = robust.run_conditions(conditions, {"d_class_sedan": tables}, TrainSettings(),
                                 robust.perturbations(10, 0), workers=workers, controllers=controllers,
                                 adjust=as_measured)
    summary = robust.summarise(rows)
    return {(c.condition, c.controller): summary[c.condition][c.controller][
        "rms_median_m" if c.controller == "mpc" else "rms_reduction_median_pct"] for c in cells}


if __name__ == "__main__":
    cells = headline_cells()
    got = rerun(cells)
    print(json.dumps([{"condition": c.condition, "controller": c.controller, "readme": c.median,
                       "rerun": got[(c.condition, c.controller)]} for c in cells], indent=1))
