"""Benchmark: SUMO step cost, bare vs. with the ego pushed and observed through the bridge.

On a straight 2 km, 3-lane road (built here with netconvert) a flow fills the road to
about N background vehicles (warm-up, same seed in every run). Then, per step:

* ``bare``   - SUMO's own ``simulationStep`` through the raw backend (no bridge work);
* ``step``   - :meth:`SumoBridge.step` (step report: time, departures, arrivals,
  teleports, collisions), no ego;
* ``ego``    - what the co-simulation does each step: ``push_ego`` (moveToXY + setSpeed),
  ``step``, ``ego_observation`` (subscriptions: leader, neighbours) and ``follow_speed``
  behind the leader.

each with and without the sublane model (``--lateral-resolution 0.5``). Reported: µs per
step (mean and p50: the least disturbed of ``--repeats`` interleaved runs; p99: their
median) and the p50 overhead of ``step`` and ``ego`` over ``bare``.

Run::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_sumo.py            # N = 50, 150
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_sumo.py --vehicles 50 --backend traci
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from predcomp.sim.sumo_bridge import SumoBridge, SumoOptions

LANE_W = 3.75
LANE1_Y = -1.5 * LANE_W  # centre of lane 1 (netconvert puts one-way lanes right of the node line)
DT = 0.05
MODES = ("bare", "step", "ego")
TRAVEL_S = 2000.0 / 28.0  # rough time a background car needs for the road, s


def build_net(d: Path) -> Path:
    """Write and netconvert the straight road; return the net path."""
    (d / "n.nod.xml").write_text(
        '<nodes><node id="n0" x="0" y="0"/><node id="n1" x="1000" y="0"/><node id="n2" x="2000" y="0"/></nodes>'
    )
    (d / "n.edg.xml").write_text(
        "<edges>"
        f'<edge id="e0" from="n0" to="n1" numLanes="3" speed="33.33" width="{LANE_W}"/>'
        f'<edge id="e1" from="n1" to="n2" numLanes="3" speed="33.33" width="{LANE_W}"/>'
        "</edges>"
    )
    try:
        import sumo

        netconvert = str(Path(sumo.SUMO_HOME) / "bin" / "netconvert")
        env = {**os.environ, "SUMO_HOME": os.environ.get("SUMO_HOME", sumo.SUMO_HOME)}
    except ImportError:
        netconvert = shutil.which("netconvert") or "netconvert"
        env = dict(os.environ)
    out = d / "straight.net.xml"
    subprocess.run(
        [netconvert, "-n", str(d / "n.nod.xml"), "-e", str(d / "n.edg.xml"), "-o", str(out), "--no-turnarounds", "true"],
        check=True, capture_output=True, env=env,
    )  # fmt: skip
    return out


def write_flows(d: Path, n_vehicles: int) -> Path:
    """A flow that keeps about n_vehicles on the road (q = N / travel time)."""
    vph = n_vehicles * 3600.0 / TRAVEL_S
    path = d / f"flow_{n_vehicles}.rou.xml"
    path.write_text(
        f"""<routes>
  <route id="r" edges="e0 e1"/>
  <flow id="f" route="r" begin="0" end="100000" vehsPerHour="{vph:.1f}" departLane="random" departSpeed="max"/>
</routes>"""
    )
    return path


def free_spot(raw: object, lane_id: str, lo_m: float, hi_m: float) -> float:
    """Middle of the largest gap between vehicles on a lane within [lo_m, hi_m], m."""
    pos = sorted(
        p for vid in raw.lane.getLastStepVehicleIDs(lane_id)  # type: ignore[attr-defined]
        if lo_m <= (p := raw.vehicle.getLanePosition(vid)) <= hi_m  # type: ignore[attr-defined]
    )
    edges = [lo_m, *pos, hi_m]
    a, b = max(zip(edges, edges[1:]), key=lambda ab: ab[1] - ab[0])
    return (a + b) / 2.0 + 2.5  # front bumper, half a car ahead of the gap centre


def run_case(
    net: Path, flows: Path, mode: str, lateral: float | None, steps: int, warmup_steps: int, backend: str, seed: int
) -> dict[str, float | int | str | None]:
    """Time one configuration; return µs/step statistics."""
    opts = SumoOptions(step_length_s=DT, seed=seed, lateral_resolution_m=lateral)
    times_ns: list[int] = []
    counts: list[int] = []
    ego_collisions = 0
    with SumoBridge.start(net, opts, route_files=[flows], backend=backend) as sim:
        raw = sim.raw_api
        for _ in range(warmup_steps):
            raw.simulationStep()
        x, v = 30.0, 20.0
        if mode == "ego":
            x = free_spot(raw, "e0_1", 100.0, 700.0)
            sim.add_ego("ego", ["e0", "e1"], 1, x, v, 4.6, 1.8)
            sim.push_ego(x, LANE1_Y, 0.0, v)
            sim.step()
        clock = time.perf_counter_ns
        for k in range(steps):
            if mode == "bare":
                t0 = clock()
                raw.simulationStep()
                times_ns.append(clock() - t0)
            elif mode == "step":
                t0 = clock()
                sim.step()
                times_ns.append(clock() - t0)
            else:
                t0 = clock()
                x += v * DT
                # a gentle weave (+-1 m) so lateral offsets and lane changes are exercised
                y = LANE1_Y + math.sin(2.0 * math.pi * k * DT / 8.0)
                sim.push_ego(x, y, 0.0, v)
                rep = sim.step()
                obs = sim.ego_observation()
                ego_collisions += rep.new_ego_collision
                if obs.leader.present:
                    v = min(25.0, sim.follow_speed(v, obs.leader.gap_m, obs.leader.speed_mps, 4.5))
                else:
                    v = min(25.0, v + 2.0 * DT)
                times_ns.append(clock() - t0)
            if k % 50 == 0:
                counts.append(sim.vehicle_count())
    us = sorted(t / 1000.0 for t in times_ns)
    return {
        "mode": mode,
        "backend": backend,
        "lateral_resolution_m": lateral,
        "vehicles_mean": round(statistics.fmean(counts), 1),
        "steps": steps,
        "mean_us": round(statistics.fmean(us), 1),
        "p50_us": round(us[len(us) // 2], 1),
        "p99_us": round(us[min(len(us) - 1, int(0.99 * len(us)))], 1),
        "ego_collisions": ego_collisions,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vehicles", type=int, nargs="+", default=[50, 150], help="background vehicle targets")
    ap.add_argument("--steps", type=int, default=1000, help="timed steps per case")
    ap.add_argument("--warmup-s", type=float, default=90.0, help="simulated warm-up before timing, s")
    ap.add_argument("--backend", choices=["libsumo", "traci"], default="libsumo")
    ap.add_argument("--seed", type=int, default=42)
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats per case (min of means/p50s)")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows as JSON")
    args = ap.parse_args(argv)
    if os.environ.get("OMP_NUM_THREADS") != "1":
        print("note: set OMP_NUM_THREADS=1 for comparable numbers", file=sys.stderr)
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_sumo_") as tmp:
        d = Path(tmp)
        net = build_net(d)
        warmup = int(round(args.warmup_s / DT))
        for n in args.vehicles:
            flows = write_flows(d, n)
            for lateral in (None, 0.5):
                reps: dict[str, list[dict]] = {m: [] for m in MODES}
                for _ in range(args.repeats):  # interleaved, so machine noise hits all modes alike
                    for mode in MODES:
                        reps[mode].append(run_case(net, flows, mode, lateral, args.steps, warmup, args.backend, args.seed))
                case = {}
                for mode in MODES:
                    # least-disturbed repeat for mean and p50 (min), typical one for p99 (median)
                    r = dict(reps[mode][0])
                    r["mean_us"] = min(x["mean_us"] for x in reps[mode])
                    r["p50_us"] = min(x["p50_us"] for x in reps[mode])
                    r["p99_us"] = statistics.median(x["p99_us"] for x in reps[mode])
                    r["repeats"] = args.repeats
                    r["target_vehicles"] = n
                    case[mode] = r
                    rows.append(r)
                bare = float(case["bare"]["p50_us"])
                for mode in ("step", "ego"):
                    over = float(case[mode]["p50_us"]) - bare
                    case[mode]["overhead_vs_bare_us"] = round(over, 1)
                    case[mode]["overhead_vs_bare_pct"] = round(100.0 * over / bare, 1)
    hdr = f"{'N':>4} {'sublane':>8} {'mode':>5} {'veh':>6} {'mean_us':>9} {'p50_us':>8} {'p99_us':>8} {'+p50_us':>7} {'+p50_%':>6} {'ego_coll':>8}"
    print(f"backend={args.backend} steps={args.steps} repeats={args.repeats} warmup={args.warmup_s:.0f}s dt={DT}s seed={args.seed}")
    print(hdr)
    for r in rows:
        sub = "off" if r["lateral_resolution_m"] is None else f"{r['lateral_resolution_m']}m"
        print(
            f"{r['target_vehicles']:>4} {sub:>8} {r['mode']:>5} {r['vehicles_mean']:>6} {r['mean_us']:>9} "
            f"{r['p50_us']:>8} {r['p99_us']:>8} {r.get('overhead_vs_bare_us', ''):>7} {r.get('overhead_vs_bare_pct', ''):>6} {r['ego_collisions']:>8}"
        )
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
