"""Which lateral model predicts the plant better over the MPC's horizon: the linear bicycle or the Magic Formula single-track.

Runs a condition once with one controller, then replays that run's steering commands on the
plant (`predcomp.vehicle.plant.Plant`, the same states bit for bit) and, from every fifth
step, predicts H steps ahead with each lateral model of the MPC's stacks, driven by the
logged speed and the steering actuator's first-order lag from the logged commands:

- ``linear``: the plant's linear single-track (`predcomp.vehicle.vehicles.bicycle_params`,
  the model of ``mpc-ideal``);
- ``magic formula``: `predcomp.control.ltv_mpc.TrueLateral`'s single-track with the Magic
  Formula axle forces at the static loads (the model of ``mpc-true``).

Prints per horizon the RMS error of the predicted lateral velocity, yaw rate and lateral
position (in the start's body frame), and the sensitivity of the lateral position to a held
+2 mrad step of the command from the start, as a ratio to the plant's own (1 = right; above
1 the model promises more steering authority than the plant has), by lateral-acceleration
band.

    OMP_NUM_THREADS=1 python benchmarks/lateral_models.py --condition half_dlc_65kmh --controller mpc-ideal
"""

from __future__ import annotations

import argparse
import math
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from dynamics_perturbed import TUNED, conditions  # noqa: E402

from predcomp.control.ltv_mpc import TrueLateral, _true_lateral  # noqa: E402
from predcomp.experiments import robust  # noqa: E402
from predcomp.experiments.runs import run_scenario  # noqa: E402
from predcomp.experiments.tuning import with_mpc  # noqa: E402
from predcomp.scenario import load_scenario  # noqa: E402
from predcomp.vehicle.plant import ISTEER, IVX, IVY, IX, IY, IYAW, IYAWRATE, Plant  # noqa: E402
from predcomp.vehicle.vehicles import GRAVITY_MPS2, bicycle_params  # noqa: E402

HORIZONS = (1, 10, 25, 35)
EPS_RAD = 2e-3
SUBSTEPS = 10  # Euler substeps of the models per control step
BANDS_G = ((0.0, 0.15), (0.15, 0.3), (0.3, 1.0))


def lateral_models(vehicle, mu: float) -> dict:
    """(dvy, dr) = f(vx, vy, r, δ) of each model."""
    bp = bicycle_params(vehicle)
    m, iz, a, b = bp.mass_kg, bp.yaw_inertia_kgm2, bp.cg_to_front_m, bp.cg_to_rear_m
    cf, cr = bp.cornering_stiffness_front_npr, bp.cornering_stiffness_rear_npr
    true = TrueLateral(vehicle, mu)
    jac = np.empty((2, 3))

    def linear(vx, vy, r, d):
        af, ar = d - (vy + a * r) / vx, (b * r - vy) / vx
        return (cf * af + cr * ar) / m - vx * r, (a * cf * af - b * cr * ar) / iz

    def magic_formula(vx, vy, r, d):
        return _true_lateral(true.tv, true.tp, vx, vx, vy, r, d, jac)

    return {"linear": linear, "magic formula": magic_formula}


def predict(f, start: np.ndarray, vx: np.ndarray, cmd: np.ndarray, lag_s: float, dt_s: float) -> tuple:
    """(vy, r, lateral position in the start's body frame) after len(cmd) steps."""
    vy, r, d, psi, y = start[IVY], start[IYAWRATE], start[ISTEER], 0.0, 0.0
    h = dt_s / SUBSTEPS
    for k in range(len(cmd)):
        for _ in range(SUBSTEPS):
            dvy, dr = f(vx[k], vy, r, d)
            y += h * (vx[k] * math.sin(psi) + vy * math.cos(psi))
            psi += h * r
            vy, r, d = vy + h * dvy, r + h * dr, d + h * (cmd[k] - d) / lag_s
    return vy, r, y


def body_lateral(start: np.ndarray, end: np.ndarray) -> float:
    c, s = math.cos(start[IYAW]), math.sin(start[IYAW])
    return -s * (end[IX] - start[IX]) + c * (end[IY] - start[IY])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicle", default="d_class_sedan")
    parser.add_argument("--condition", default="half_dlc_65kmh")
    parser.add_argument("--controller", default="mpc-ideal")
    args = parser.parse_args()
    c = conditions(args.vehicle)[args.condition]
    sc = with_mpc(robust.condition_scenario(c, robust.perturbations(1, 0)[0], load_scenario(c.scenario)), TUNED)
    trace = run_scenario(sc, args.controller, estimators={}).trace
    vehicle, dt = sc.ego.vehicle_params, sc.mpc.dt_s
    plant = Plant(vehicle, sc.mu)
    cmd, target = trace["steer_cmd_rad"].to_numpy(), trace["speed_target_mps"].to_numpy()
    states = [plant.initial_state(trace["x_m"].iloc[0], trace["y_m"].iloc[0], trace["yaw_rad"].iloc[0],
                                  trace["vx_mps"].iloc[0])]
    for k in range(len(trace) - 1):
        states.append(plant.step(states[-1], cmd[k], target[k], dt).state)
    S = np.array(states)
    replay = float(np.abs(S[:, IVY] - trace["vy_mps"].to_numpy()).max())
    ay_g = np.abs(trace["lat_accel_mps2"].to_numpy()) / GRAVITY_MPS2
    models = lateral_models(vehicle, sc.mu)
    print(f"{args.condition} ({args.vehicle}), {args.controller}'s run: {len(S)} steps, peak {ay_g.max():.2f} g; "
          f"replay on the plant |Δvy| max {replay:.1e} m/s")

    def plant_lateral(i: int, n: int, u: np.ndarray) -> float:
        x = S[i].copy()
        for k in range(n):
            x = plant.step(x, u[i + k], target[i + k], dt).state
        return body_lateral(S[i], x)

    for n in HORIZONS:
        starts = [i for i in range(0, len(S) - n, 5) if S[i, IVX] > 5.0]
        line = [f"H {n:2d} ({n * dt:.2f} s)"]
        for name, f in models.items():
            err = np.array([np.subtract(predict(f, S[i], S[i:i + n, IVX], cmd[i:i + n], vehicle.steer_lag_s, dt),
                                        (S[i + n, IVY], S[i + n, IYAWRATE], body_lateral(S[i], S[i + n])))
                            for i in starts])
            rms = np.sqrt(np.mean(err ** 2, axis=0))
            line.append(f"{name}: vy {rms[0]:.4f} m/s, r {rms[1]:.4f} rad/s, lateral {rms[2]:.4f} m")
        print("  ".join(line))
        if n == 1:
            continue
        for lo, hi in BANDS_G:
            band = [i for i in starts if lo <= ay_g[i] < hi]
            if not band:
                continue
            ratios = {name: [] for name in models}
            for i in band:
                up = cmd.copy()
                up[i:] += EPS_RAD
                s_plant = (plant_lateral(i, n, up) - plant_lateral(i, n, cmd)) / EPS_RAD
                for name, f in models.items():
                    y1 = predict(f, S[i], S[i:i + n, IVX], up[i:i + n], vehicle.steer_lag_s, dt)[2]
                    y0 = predict(f, S[i], S[i:i + n, IVX], cmd[i:i + n], vehicle.steer_lag_s, dt)[2]
                    ratios[name].append((y1 - y0) / EPS_RAD / s_plant)
            print(f"    {lo:.2f}-{hi:.2f} g ({len(band)} starts): lateral sensitivity to the command, model / plant: "
                  + ", ".join(f"{name} {np.median(r):.3f}" for name, r in ratios.items()))


if __name__ == "__main__":
    main()
