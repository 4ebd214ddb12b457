"""Is predcomp's Python slower after a large SUMO step because of the machine's caches?

The plugin loop's extra cost per step grows from 100 to 1000 vehicles on the bench's grid
city although the ego's context subscription holds about as many vehicles in both
(`predcomp bench`, ``details.network_growth``). The explanation to test: SUMO's step over
1000 vehicles evicts predcomp's data and code from the CPU caches, so the same work runs
slower after it. The counter-check: a fixed workload that does not depend on traffic (one
plant control step and 5 footprint gaps on fixed boxes) timed right after each bare
SUMO step with 100 and with 1000 vehicles, and with no SUMO step in between.

    python benchmarks/cache_after_sumo_step.py

Prints the workload's median time per step in each case; if the explanation holds, it is
slower after the 1000-vehicle step although the work is identical.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

STEPS = 400


def workload():
    """One plant control step and 5 footprint gaps: fixed inputs, no traffic."""
    from predcomp.interaction import Box, box_gap
    from predcomp.plant import Plant
    from predcomp.vehicles import preset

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


def main() -> None:
    import libsumo

    from predcomp.bench import _grid_config
    from predcomp.sumo_bridge import sumo_binary

    run = workload()
    print(f"no SUMO step in between: {timed(run):.1f} us", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for n in (100, 1000):
            routes = _grid_config(d, n, 1)
            cfg = d / f"grid_{n}.sumocfg"
            cfg.write_text(f'<configuration><input><net-file value="grid.net.xml"/><route-files '
                           f'value="{routes.name}"/></input><time><step-length value="0.05"/></time>'
                           '</configuration>')
            libsumo.start([str(sumo_binary()), "-c", str(cfg), "--seed", "1", "--no-step-log", "true",
                           "--no-warnings", "true", "--collision.action", "none", "--time-to-teleport", "-1"])
            try:
                for _ in range(100):  # every vehicle inserted (over the first 5 s)
                    libsumo.simulationStep()
                print(f"after each bare SUMO step, {libsumo.vehicle.getIDCount()} vehicles: "
                      f"{timed(run, libsumo.simulationStep):.1f} us", flush=True)
            finally:
                libsumo.close()


if __name__ == "__main__":
    main()
