"""Latency of the MPC step in a closed loop, side by side with the same QP through cvxpy.

Runs the paper's DLC at 75 km/h on the nonlinear plant (no SUMO) with
`predcomp.control.mpc.PathTrackingMpc` and, at every step, formulates the *same* QP again
through cvxpy (the PythonRobotics pattern; `predcomp.experiments.bench_control.cvxpy_step`). Reports
p50/p99/max of the controller step (build + solve + bookkeeping), the share inside the
QP solver, the cvxpy time and the ratio, and the largest difference between the two first
moves. With ``--solvers`` it also runs the MPC on each QP backend, interleaved, and
prints p50/p99/p99.9/max of the step, the degraded share and the lateral error per
backend on the paper and the half DLC. BLAS is pinned to one thread. The measuring code is `predcomp.experiments.bench_control`'s
(`predcomp bench` reports the same figures with the rest).

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_mpc.py [--scale 1.0] [--horizon 25] [--no-cvxpy]
        [--cvxpy-solver CLARABEL|OSQP] [--solvers daqp,osqp]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402

import numpy as np  # noqa: E402
from threadpoolctl import threadpool_limits  # noqa: E402

from predcomp.experiments.bench_control import mpc_closed_loop, mpc_solver_comparison  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", type=float, default=1.0, help="DLC amplitude scale (1 = paper, 0.5 = half)")
    ap.add_argument("--horizon", type=int, default=25, help="prediction horizon Np")
    ap.add_argument("--repeats", type=int, default=3, help="closed-loop runs of our MPC (timing pooled)")
    ap.add_argument("--no-cvxpy", action="store_true", help="skip the cvxpy comparison")
    ap.add_argument("--cvxpy-solver", default="CLARABEL",
                    help="solver behind cvxpy (CLARABEL: accurate interior point; OSQP on cvxpy's sparse "
                         "form is often inaccurate on this QP near the friction limit)")
    ap.add_argument("--solvers", default="",
                    help="comma-separated QP backends to compare side by side (e.g. daqp,osqp)")
    args = ap.parse_args()
    with threadpool_limits(limits=1):
        steps = mpc_closed_loop(args.scale, args.horizon, repeats=1, cvxpy_steps=0).steps_per_run
        m = mpc_closed_loop(args.scale, args.horizon, repeats=args.repeats,
                            cvxpy_steps=0 if args.no_cvxpy else steps, cvxpy_solver=args.cvxpy_solver)
    t, so, b = m.total_s * 1e3, m.solve_s * 1e3, m.build_s * 1e3
    print(f"closed loop: DLC scale {args.scale}, 75 km/h, Np={args.horizon}, Nc=10, "
          f"{len(t)} steps pooled over {args.repeats} runs")
    print(f"  MPC step total   p50 {np.median(t):.3f} ms  p99 {np.percentile(t, 99):.3f} ms  max {t.max():.3f} ms")
    print(f"  inside the QP    p50 {np.median(so):.3f} ms  p99 {np.percentile(so, 99):.3f} ms  max {so.max():.3f} ms "
          f"(update + solve, {np.median(m.iterations):.0f} iterations p50)")
    print(f"  QP build         p50 {np.median(b):.3f} ms")
    print(f"  solver share of the step: {so.sum() / t.sum():.0%};  total / solver (p50 of per-step ratio): "
          f"{np.median(t / so):.2f}x")
    if m.cvxpy_s.size:
        c = m.cvxpy_s * 1e3
        print(f"  cvxpy ({args.cvxpy_solver}) re-formulated each step: p50 {np.median(c):.2f} ms  "
              f"p99 {np.percentile(c, 99):.2f} ms  max {c.max():.2f} ms")
        print(f"  speed-up (cvxpy p50 / MPC step p50): {np.median(c) / np.median(t):.0f}x;  "
              f"|Δu0 ours − cvxpy| p50 {np.median(m.cvxpy_du_diff_rad):.1e} max {m.cvxpy_du_diff_rad.max():.1e} rad")
    elif not args.no_cvxpy:
        print(f"  cvxpy: {m.cvxpy_note}")
    if args.solvers:
        with threadpool_limits(limits=1):
            cmp = mpc_solver_comparison(tuple(args.solvers.split(",")), repeats=args.repeats)
        for scenario, per in cmp.items():
            if not isinstance(per, dict):
                continue
            print(f"{scenario} ({cmp['statistic']}, {args.repeats} runs each):")
            for name, f in per.items():
                diff = "".join(f"  Δlat vs first rms {v * 1e3:.1f} mm" if k.endswith("_rms_m") else
                               f" max {v * 1e3:.1f} mm" for k, v in f.items() if k.startswith("lateral_diff"))
                print(f"  {name:5s} p50 {f['p50_ms']:.3f}  p99 {f['p99_ms']:.3f}  p99.9 {f['p999_ms']:.3f}  "
                      f"max {f['max_ms']:.3f} ms  iters p50/max {f['iterations_p50']:.0f}/{f['iterations_max']}  "
                      f"degraded {f['degraded_step_share']:.1%}  lat rms {f['lateral_rms_m']:.4f} m{diff}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
