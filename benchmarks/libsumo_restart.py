"""Does libsumo survive starting another simulation in a process that has run a TakeOver?

Each trial is a fresh process that runs ``--simulations`` simulations one after another on
a small netconvert net (the plugin tests' foreign net) and reports how it ended. Modes:

* ``user-takeover``: the user's own ``libsumo.start`` and loop with a `TakeOver`
  (alternately 400 steps with the vehicle still driving at ``close``, and to its route end);
* ``user-plain``: the same loop without a TakeOver;
* ``predcomp-run``: `predcomp.sim.cosim.run_scenario` of the take-over scenario (predcomp
  starts and closes SUMO itself).

    python benchmarks/libsumo_restart.py --trials 4 --simulations 8

Prints one line per mode: trials that crashed (signal, or SUMO's FatalTraCIError) / trials.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

TESTS = Path(__file__).resolve().parents[1] / "tests"

TRIAL = """
from pathlib import Path
import libsumo
from predcomp.sim.cosim import run_scenario
from predcomp.sim.plugin import TakeOver
from predcomp.scenario import load_scenario
from predcomp.sim.sumo_bridge import sumo_binary

folder, mode, n = Path({folder!r}), {mode!r}, {n}
for i in range(n):
    if mode == "predcomp-run":
        run_scenario(load_scenario(folder / "takeover.toml"), "mpc")
        continue
    libsumo.start([str(sumo_binary()), "-c", str(folder / "foreign.sumocfg"), "--seed", "3",
                   "--lateral-resolution", "0.5", "--no-step-log", "true", "--no-warnings", "true"])
    try:
        ego = TakeOver(libsumo, "veh0", folder / "takeover.toml") if mode == "user-takeover" else None
        for _ in range(400 if i % 2 == 0 else 2000):
            if libsumo.simulation.getMinExpectedNumber() == 0 or (ego is not None and ego.outcome):
                break
            libsumo.simulationStep()
            if ego is not None:
                ego.step()
    finally:
        libsumo.close()
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=4, help="fresh processes per mode")
    ap.add_argument("--simulations", type=int, default=8, help="simulations per process")
    ap.add_argument("--modes", default="user-takeover,user-plain,predcomp-run")
    args = ap.parse_args()
    sys.path.insert(0, str(TESTS))
    from test_plugin import write_foreign  # the plugin tests' foreign net and take-over scenario

    with tempfile.TemporaryDirectory() as tmp:
        folder = write_foreign(Path(tmp))
        for mode in args.modes.split(","):
            crashed = 0
            for _ in range(args.trials):
                code = TRIAL.format(folder=str(folder), mode=mode, n=args.simulations)
                proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
                crashed += proc.returncode != 0
            print(f"{mode:14s} crashed in {crashed} of {args.trials} processes "
                  f"({args.simulations} simulations each)", flush=True)


if __name__ == "__main__":
    main()
