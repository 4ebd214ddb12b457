"""Is predcomp's Python slower after a large SUMO step because of the machine's caches?

The plugin loop's extra cost per step grows from 100 to 1000 vehicles on the bench's grid
city although the ego's context subscription holds about as many vehicles in both
(`predcomp bench`, ``details.network_growth``). The explanation to test: SUMO's step over
1000 vehicles evicts predcomp's data and code from the CPU caches, so the same work runs
slower after it. The counter-check: a fixed workload that does not depend on traffic (one
plant control step and 5 footprint gaps on fixed boxes) timed right after each bare
SUMO step with 100 and with 1000 vehicles, and with no SUMO step in between.

    python benchmarks/cache_after_sumo_step.py [--rounds 5]

Prints the workload's median time per step in each case per round, interleaved, and the
medians and ranges of the ratios over the rounds; if the explanation holds, it is slower
after the 1000-vehicle step although the work is identical.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

STEPS = 400


def workload():
    """One plant control step and 5 footprint gaps: fixed inputs, no traffic."""
    from predcomp.sim.interaction import Box, box_gap
    from predcomp.vehicle.plant import Plant
    from predcomp.vehicle.vehicles import preset

    plant = Plant(preset("d_class_sedan"))
    state = plant.initial_state(0.0, 0.0, 0.0, 20.0)
    a, b = Box(0.0, 0.0, 0.1, 4.8, 1.9), Box(12.0, 3.0, -0.05, 4.5, 1.8)

    def run() -> None:
        plant.step(state, 0.01, 20.0, 0.05)
        for _ in range(5):
            box_gap(a, b)

    run()  # compile / warm
    return run


def timed(run, step=None) -> float:
    """Median wall time of ``run`` right after each ``step`` (or back to back), us."""
    times = []
    for _ in range(STEPS):
        if step is not None:
            step()
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    return 1e6 * statistics.median(times)


def after_sumo_steps_us(run, cfg: Path) -> float:
    """`timed` of ``run`` after each bare SUMO step of ``cfg``, once every vehicle is in."""
    import libsumo

    from predcomp.sim.sumo_bridge import sumo_binary

    libsumo.start([str(sumo_binary()), "-c", str(cfg), "--seed", "1", "--no-step-log", "true",
                   "--no-warnings", "true", "--collision.action", "none", "--time-to-teleport", "-1"])
    try:
        for _ in range(100):  # every vehicle inserted (over the first 5 s)
            libsumo.simulationStep()
        return timed(run, libsumo.simulationStep)
    finally:
        libsumo.close()


def main() -> None:
    import argparse

    from predcomp.experiments.bench_loop import grid_city

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds of the three cases")
    rounds = ap.parse_args().rounds
    run = workload()
    ratios_none, ratios_100 = [], []
    with tempfile.TemporaryDirectory() as tmp:
        cfgs = {n: grid_city(Path(tmp), n, 1)[0] for n in (100, 1000)}
        for i in range(rounds):
            alone = timed(run)
            after = {n: after_sumo_steps_us(run, cfg) for n, cfg in cfgs.items()}
            ratios_none.append(after[1000] / alone)
            ratios_100.append(after[1000] / after[100])
            print(f"round {i + 1}: back to back {alone:.0f} us, after a 100-vehicle step {after[100]:.0f} us, "
                  f"after a 1000-vehicle step {after[1000]:.0f} us", flush=True)
    print(f"after a 1000-vehicle step / back to back: median {statistics.median(ratios_none):.2f} "
          f"[{min(ratios_none):.2f}, {max(ratios_none):.2f}]; / after a 100-vehicle step: median "
          f"{statistics.median(ratios_100):.2f} [{min(ratios_100):.2f}, {max(ratios_100):.2f}] ({rounds} rounds)")


if __name__ == "__main__":
    main()
