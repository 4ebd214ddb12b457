"""Real-time factor and cost split of the whole co-simulation loop (issue 5).

Runs shipped scenarios with the MPC in SUMO (libsumo, BLAS pinned to one thread)
and prints, per scenario: the real-time factor of the whole run (SUMO start-up
included) and of the stepping loop alone, and the per-step cost split into SUMO's
step, the reference sampling, the controller, the plant and the bookkeeping.
Then, in dense traffic, the loop against bare SUMO stepping the same traffic (same
demand file, same options, no ego) in the same process, interleaved. The measuring
code is `predcomp.experiments.bench_loop`'s (`predcomp bench` reports the same figures with the rest).

    OMP_NUM_THREADS=1 python benchmarks/bench_cosim.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

from threadpoolctl import threadpool_limits  # noqa: E402

from predcomp.experiments.bench_loop import DENSE, FREE_FLOW, PARTS, dense_vs_bare, free_flow_loop  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3, help="runs per scenario (best is kept)")
    parser.add_argument("--controller", default="mpc")
    args = parser.parse_args()
    print(f"{'scenario':24s} {'rtf':>6s} {'loop rtf':>8s}  " +
          "  ".join(f"{p + ' ms':>14s}" for p in (*PARTS, "other")))
    with threadpool_limits(1):
        for row in free_flow_loop(FREE_FLOW, args.repeats, args.controller):
            print(f"{row['scenario']:24s} {row['realtime_factor']:6.0f} {row['loop_realtime_factor']:8.0f}  "
                  + "  ".join(f"{row[p + '_step_ms']:14.3f}" for p in (*PARTS, "other")))
        d = dense_vs_bare(DENSE, args.repeats, args.controller)
    print(f"\n{DENSE}: loop {d['loop_s']:.2f} s, bare SUMO {d['bare_sumo_s']:.2f} s for "
          f"{d['sim_s']:g} s simulated; realtime factor {d['realtime_factor']:.0f}; "
          f"overhead vs bare SUMO {d['overhead_vs_bare_sumo']:.2f}x")


if __name__ == "__main__":
    main()
