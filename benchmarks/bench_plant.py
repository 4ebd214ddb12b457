"""Benchmark the vehicle plant: cost of one RK4 substep and of one simulated second.

Run: OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_plant.py [--preset NAME]

JIT compilation is excluded (one warm-up step). Each figure is the best of several
repeats, because the machine is shared; the median is printed too. The measuring code
is `predcomp.experiments.bench_control`'s (`predcomp bench` reports the dt 0.05 s line with the rest).
"""

from __future__ import annotations

import argparse
import time

from predcomp.experiments.bench_control import plant_cost
from predcomp.vehicle.plant import Plant
from predcomp.vehicle.vehicles import PRESET_NAMES, preset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="d_class_sedan", choices=PRESET_NAMES)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--sim-s", type=float, default=5.0)
    args = ap.parse_args()
    plant = Plant(preset(args.preset), substep_s=1e-3)
    t0 = time.perf_counter()
    plant.step(plant.initial_state(0, 0, 0, 20.0), 0.0, 20.0, 0.01)
    print(f"first call (JIT compile or cache load): {time.perf_counter() - t0:.2f} s")
    print(f"preset {args.preset}, substep 1 ms, best / median of {args.repeats} runs of {args.sim_s:g} s")
    for dt_s, label in ((1.0, "1 s per call (pure integrator)"), (0.05, "dt 0.05 s"), (0.01, "dt 0.01 s")):
        c = plant_cost(args.preset, dt_s, args.sim_s, args.repeats)
        print(
            f"  {label:<32} {c['best_ms_per_sim_s']:6.3f} ms / {c['median_ms_per_sim_s']:6.3f} ms per simulated second"
            f"   = {c['best_us_per_substep']:5.2f} us / {c['median_us_per_substep']:5.2f} us per substep"
            f"   ({c['realtime_factor']:6.0f}x real time)"
        )


if __name__ == "__main__":
    main()
