"""`predcomp bench`'s batch scaling: the wall time of the same batch on one and on two
local worker processes.
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path
from typing import Any

from predcomp.experiments.bench_loop import REPO

logger = logging.getLogger(__name__)


BATCH_SCENARIO = """
name = "bench_batch"
description = "predcomp bench: lane keeping at 90 km/h with the paper's model mismatch"
road_type = "motorway_straight"
net = "{net}"
duration_s = {duration_s}
[ego]
speed_mps = 25.0
route = ["approach", "main", "exit"]
start_lane = 1
start_pos_m = 20.0
[mpc.mismatch]
cg_shift_m = 0.25
cornering_stiffness_scale = 1.3
"""


def batch_speedup(runs: int = 24, duration_s: float = 40.0, workers: tuple[int, ...] = (1, 2),
                  repeats: int = 1) -> dict[str, Any]:
    """Wall time of the same batch (``runs`` free-flow MPC runs of `BATCH_SCENARIO`, seeds
    1..runs, ``duration_s`` each) on each number of local worker processes, process
    start-up included; a fresh output folder each time; ``repeats`` interleaved rounds,
    the best of each worker count kept."""
    from predcomp.experiments.batch import run_batch
    from predcomp.experiments.batch_plan import plan_batch

    walls: dict[int, float] = {}
    with tempfile.TemporaryDirectory(prefix="predcomp-bench-") as work:
        d = Path(work)
        src = d / "scenarios"
        src.mkdir()
        (src / "bench.toml").write_text(BATCH_SCENARIO.format(
            net=REPO / "sumo_nets" / "motorway_straight" / "motorway_straight.net.xml", duration_s=duration_s))
        plan = plan_batch([src], ["mpc"], ["free"], list(range(1, runs + 1)))
        all_walls: dict[int, list[float]] = {n: [] for n in workers}
        for r in range(max(1, repeats)):
            for n in workers:
                t0 = time.perf_counter()
                result = run_batch(plan, d / f"out{n}-{r}", executor="local", workers=n)
                all_walls[n].append(time.perf_counter() - t0)
                if result.failed:
                    logger.warning("bench batch with %d workers: %d runs failed", n, result.failed)
        walls = {n: min(v) for n, v in all_walls.items()}
    out: dict[str, Any] = {"runs": runs, "duration_s": duration_s, "wall_s": {str(k): v for k, v in walls.items()},
                           "all_wall_s": {str(k): v for k, v in all_walls.items()}}
    if 1 in walls and 2 in walls:
        out["speedup_2_workers"] = walls[1] / walls[2]
    return out


__all__ = ["BATCH_SCENARIO", "batch_speedup"]
