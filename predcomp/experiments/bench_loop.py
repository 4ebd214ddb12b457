"""`predcomp bench`'s timing of the co-simulation loop: free flow on shipped scenarios,
dense traffic against bare SUMO stepping the same demand, and the plugin loop's extra
cost per step over bare SUMO on a generated grid city of growing size (`grid_city`, also
used by ``benchmarks/*.py``).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from predcomp.shipped import shipped_root

REPO = shipped_root()  # the checkout, or the installed package data
#: Shipped free-flow scenarios the loop's real-time factor is taken on.
FREE_FLOW = ("motorway_curve", "rural_sbend", "exit_loop_ramp", "paper_dlc_half_75kmh")
DENSE = "traffic/motorway_dense"
#: Parts of the loop's per-step cost split (metrics ``<part>_step_ms``); the rest of a
#: step (``other_step_ms``) is the session's tactics and interaction bookkeeping.
PARTS = ("sumo", "observe", "push", "reference", "controller", "plant", "bookkeeping")


# ------------------------------------------------------------------------------ loop

def shipped(name: str):
    """A shipped scenario by its name under ``scenarios/`` (e.g. ``traffic/motorway_dense``), with
    the built-in MPC settings (no settings file: Np 25, the figures' history is measured so)."""
    import dataclasses

    from predcomp.scenario import load_scenario

    return dataclasses.replace(load_scenario(REPO / "scenarios" / f"{name}.toml"), settings=None)


def bare_sumo_loop_s(sc, seed: int) -> float:
    """Wall time of SUMO alone stepping the scenario's traffic for its duration (no ego), s."""
    from predcomp.sim.sumo_bridge import SumoBridge, SumoOptions
    from predcomp.sim.traffic import plan_traffic

    with tempfile.TemporaryDirectory() as work:
        plan = plan_traffic(sc, Path(work), seed)
        options = SumoOptions(step_length_s=sc.control_period_s, seed=seed,
                              lateral_resolution_m=sc.sumo.lateral_resolution_m)
        with SumoBridge.start(sc.net_file, options, route_files=plan.route_files,
                              additional_files=plan.additional_files) as sim:
            t0 = time.perf_counter()
            for _ in range(sc.steps):
                sim.step()
            return time.perf_counter() - t0


def free_flow_loop(names: tuple[str, ...] = FREE_FLOW, repeats: int = 3, controller: str = "mpc") -> list[dict]:
    """Per shipped scenario, the metrics of the run with the best loop real-time factor."""
    from predcomp.sim.cosim import run_scenario

    rows = []
    for name in names:
        sc = shipped(name)
        runs = [run_scenario(sc, controller).metrics for _ in range(repeats)]
        best = max(runs, key=lambda m: m["loop_realtime_factor"])
        loop_ms = 1e3 * sc.control_period_s / best["loop_realtime_factor"]  # a whole step
        parts = {f"{p}_step_ms": best[f"{p}_step_ms"] for p in PARTS}
        rows.append({"scenario": name, "status": best["status"], "realtime_factor": best["realtime_factor"],
                     "loop_realtime_factor": best["loop_realtime_factor"], "loop_step_ms": loop_ms,
                     **parts, "other_step_ms": loop_ms - sum(parts.values())})
    return rows


def dense_vs_bare(name: str = DENSE, repeats: int = 3, controller: str = "mpc") -> dict[str, Any]:
    """Our loop in dense traffic against bare SUMO stepping the same demand, interleaved.

    Both run in this process with the same SUMO options and seed; the best of each is kept.
    """
    from predcomp.sim.cosim import run_scenario

    sc = shipped(name)
    ours, bare, status = [], [], ""
    for _ in range(repeats):
        m = run_scenario(sc, controller).metrics
        status = m["status"]
        ours.append(sc.duration_s / m["loop_realtime_factor"])
        bare.append(bare_sumo_loop_s(sc, sc.seed))
    sim_s = sc.duration_s
    # the ratio depends on how busy SUMO is; our own cost per step does not (much)
    extra_ms = 1e3 * (min(ours) - min(bare)) / sc.steps
    return {"scenario": name, "status": status, "sim_s": sim_s, "loop_s": min(ours), "bare_sumo_s": min(bare),
            "realtime_factor": sim_s / min(ours), "overhead_vs_bare_sumo": min(ours) / min(bare),
            "bare_sumo_step_ms": 1e3 * min(bare) / sc.steps, "extra_step_ms": extra_ms}


# ------------------------------------------------------------------------------ network size

GROWTH_VEHICLES = (100, 1000)


def grid_city(d: Path, vehicles: int, seed: int) -> tuple[Path, Path]:
    """A generated 12 x 12 grid city (150 m blocks, 2 lanes each way) with ``vehicles``
    random-walk cars inserted over the first 5 s and the ego ``ego`` on a straight row,
    written into ``d``: (its .sumocfg at 0.05 s steps, a scenario taking over ``ego``)."""
    import subprocess
    import xml.etree.ElementTree as ET

    from predcomp.road.nets import find_sumo_tool
    from predcomp.road.road import read_net

    net_file = d / "grid.net.xml"
    if not net_file.exists():
        subprocess.run([str(find_sumo_tool("netgenerate")), "--grid", "--grid.number", "12", "--grid.length", "150",
                        "--default.lanenumber", "2", "--default.speed", "13.89", "--no-turnarounds", "true",
                        "--tls.guess", "false", "-o", str(net_file)], check=True, capture_output=True)
    net = read_net(net_file)
    rng = np.random.default_rng(seed)
    edges = [e for e in net.getEdges() if not e.getID().startswith(":")]
    root = ET.Element("routes")
    ET.SubElement(root, "vType", id="car", accel="2.6", decel="4.5", sigma="0.5", length="4.5")
    row = [f"A{i}A{i + 1}" for i in range(11)]  # the ego's straight row along x = 0
    ET.SubElement(root, "vehicle", id="ego", type="car", depart="0", departPos="10", departSpeed="0",
                  departLane="0").append(ET.Element("route", edges=" ".join(row)))
    for i in range(vehicles):
        walk = [edges[int(rng.integers(len(edges)))]]
        for _ in range(12):
            out = [e for e in walk[-1].getOutgoing() if e.getToNode() != walk[-1].getFromNode()]
            if not out:
                break
            walk.append(out[int(rng.integers(len(out)))])
        v = ET.SubElement(root, "vehicle", id=f"bg{i}", type="car", depart=f"{5.0 * i / vehicles:.2f}",
                          departPos="random_free", departLane="free", departSpeed="max")
        v.append(ET.Element("route", edges=" ".join(e.getID() for e in walk)))
    routes = d / f"grid_{vehicles}.rou.xml"
    ET.ElementTree(root).write(routes)
    cfg = d / f"grid_{vehicles}.sumocfg"
    cfg.write_text(f'<configuration><input><net-file value="{net_file.name}"/><route-files '
                   f'value="{routes.name}"/></input><time><step-length value="0.05"/></time>'
                   '</configuration>')
    takeover = d / f"takeover_{vehicles}.toml"
    takeover.write_text(f'road_type = "other"\nsettings = "none"\nsumocfg = "{cfg.name}"\nduration_s = 60.0\n'
                        '[ego]\ntake_over = "ego"\nspeed_mps = 12.0\n')
    return cfg, takeover


#: Steps of the growth loops left out of their timing: the ego departs at t = 0 and is taken
#: over within them, and the take-over's one-time cost (building its course) is not a step's.
GROWTH_WARMUP_STEPS = 20


def _growth_loop_s(task: tuple) -> tuple[float, int, str | None]:
    """Worker (a fresh spawned process: libsumo cannot run a second simulation after a
    take-over in the same process): (wall time of the steps after `GROWTH_WARMUP_STEPS`, s;
    vehicles running; ego outcome, ``late_take_over`` if it was not taken over by then)."""
    cfg, takeover, steps, seed = task
    import libsumo

    from predcomp.sim.plugin import TakeOver
    from predcomp.sim.sumo_bridge import sumo_binary

    libsumo.start([str(sumo_binary()), "-c", cfg, "--seed", str(seed), "--no-step-log", "true",
                   "--no-warnings", "true", "--collision.action", "none", "--time-to-teleport", "-1"])
    try:
        ego = TakeOver(libsumo, "ego", takeover) if takeover else None
        late = False
        t0 = time.perf_counter()
        for k in range(steps):
            if k == GROWTH_WARMUP_STEPS:
                late = ego is not None and ego.session is None
                t0 = time.perf_counter()
            libsumo.simulationStep()
            if ego is not None:
                ego.step()
                if ego.outcome:
                    break
        loop_s = time.perf_counter() - t0
        outcome = None if ego is None else ("late_take_over" if late else
                                            ego.outcome.status if ego.outcome else "running")
        return loop_s, int(libsumo.vehicle.getIDCount()), outcome
    finally:
        libsumo.close()


def network_growth(vehicles: tuple[int, ...] = GROWTH_VEHICLES, sim_s: float = 20.0, repeats: int = 2,
                   seed: int = 1) -> dict[str, Any]:
    """The plugin loop's extra cost per step over bare SUMO on the same generated city, for
    each number of background vehicles: does what predcomp queries grow with the network?

    Bare: the caller's loop steps SUMO and SUMO drives the ego. Plugin: the same loop with
    `predcomp.sim.plugin.TakeOver` driving the ego (MPC, plant, observation by subscription).
    Each loop runs in its own spawned process, interleaved, best of ``repeats``;
    ``extra_step_ms`` is (plugin - bare) / steps, over the steps after the take-over's
    warm-up (`GROWTH_WARMUP_STEPS`).
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    out: dict[str, Any] = {}
    steps = int(round(sim_s / 0.05))
    timed = steps - GROWTH_WARMUP_STEPS
    ctx = multiprocessing.get_context("spawn")
    with tempfile.TemporaryDirectory(prefix="predcomp-grid-") as tmp:
        d = Path(tmp)
        for n in vehicles:
            cfg, takeover = grid_city(d, n, seed)
            bare, plugin, running, outcome = [], [], 0, None
            for _ in range(repeats):
                for mode in (None, str(takeover)):
                    with ProcessPoolExecutor(max_workers=1, mp_context=ctx) as pool:
                        loop_s, running, o = pool.submit(_growth_loop_s, (str(cfg), mode, steps, seed)).result()
                    (plugin if mode else bare).append(loop_s)
                    outcome = o if mode else outcome
            out[n] = {"vehicles_running": running, "ego": outcome, "bare_step_ms": 1e3 * min(bare) / timed,
                      "plugin_step_ms": 1e3 * min(plugin) / timed,
                      "extra_step_ms": 1e3 * (min(plugin) - min(bare)) / timed}
    return out


__all__ = [
    "DENSE", "FREE_FLOW", "GROWTH_VEHICLES", "PARTS", "bare_sumo_loop_s", "dense_vs_bare",
    "free_flow_loop", "grid_city", "network_growth", "shipped",
]
