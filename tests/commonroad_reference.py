"""CommonRoad reference runs and the matched predcomp plant for the cross-check tests.

Helper of ``tests/test_crosscheck_commonroad.py`` (see its docstring for what is matched
and why). It owns: the CommonRoad parameter sets as published and as "matched" (features
our plant has no counterpart for switched off by parameter), the predcomp
`VehicleParams` built from a CommonRoad set, the shared actuator and speed-hold law, and
runners that drive CommonRoad's multi-body model (``vehicle_dynamics_mb``), its
single-track drift model (``vehicle_dynamics_std``) and our `Plant` with the same
zero-order-held steering command on the same 10 ms grid. References are integrated with
scipy's ``solve_ivp`` (LSODA, rtol = atol = 1e-9, one call per stretch of equal held
commands, so the command's steps fall on call boundaries); their steady states are
solved for directly (``scipy.optimize.root`` on the full state).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import root
from vehiclemodels.init_mb import init_mb
from vehiclemodels.init_std import init_std
from vehiclemodels.parameters_vehicle1 import parameters_vehicle1
from vehiclemodels.parameters_vehicle2 import parameters_vehicle2
from vehiclemodels.vehicle_dynamics_mb import vehicle_dynamics_mb
from vehiclemodels.vehicle_dynamics_std import vehicle_dynamics_std

from predcomp.vehicle.plant import ISTEER, IVX, IYAWRATE, Plant, SpeedController, initial_state
from predcomp.vehicle.tire import TyreParams
from predcomp.vehicle.vehicles import VehicleParams

G = 9.81  # both CommonRoad and predcomp use 9.81 m/s^2
DT_S = 0.01  # control step: the steering command is held over it in every model
STEER_LAG_S = 0.05  # first-order steering lag, the same law in every model
SPEED_KP, SPEED_KI, SPEED_IMAX = 4.0, 4.0, 3.0  # one PI speed hold on v_x for every model
RTOL = ATOL = 1e-9
PKY2_LINEAR = 1e4  # p_Ky2 so large that our K_y(Fz) is CommonRoad's p_Ky1 Fz to 1e-8

# CommonRoad tyre terms our tyre has no counterpart for (camber, shifts, kappa-induced Fy)
TYRE_TERMS_OFF = ("p_dy3", "p_hy1", "p_hy3", "p_vy1", "p_vy3", "r_vy1", "r_vy3", "p_hx1", "p_vx1")

_SETS = {1: parameters_vehicle1, 2: parameters_vehicle2}

Schedule = Callable[[float], float]  # steering command (rad) issued at control time t (s)


def cr_params(vehicle_id: int, matched: bool = True):
    """CommonRoad parameter set `vehicle_id` (1 Ford Escort, 2 BMW 320i).

    matched=True switches off, by parameter, what our plant cannot represent: the tyre
    terms in `TYRE_TERMS_OFF` are zeroed, and the unsprung mass is split between the axles
    in the ratio b : a (total kept). The second matters because MB balances yaw about
    the sprung-mass CG with the tyre forces alone (the unsprung masses' lateral inertia
    is missing from its yaw equation) while its static axle loads include the unsprung
    masses: with the published equal split that is an understeer our (consistent,
    load-linear-tyre) car cannot have. With the b : a split both agree.
    """
    p = _SETS[vehicle_id]()
    if not matched:
        return p
    tyre = dataclasses.replace(p.tire, **{k: 0.0 for k in TYRE_TERMS_OFF})
    m_u = p.m - p.m_s
    lwb = p.a + p.b
    return dataclasses.replace(p, tire=tyre, m_uf=m_u * p.b / lwb, m_ur=m_u * p.a / lwb)


def roll_stiffness_nmprad(p) -> tuple[float, float]:
    """MB's suspension roll stiffness per axle (springs at half track + torsion bar), N m/rad.

    From MB's suspension forces F_S = ... - z_S K_s + dphi K_ts / T with z_S containing
    T/2 dphi: the roll moment is -(K_s T^2 / 2 - K_ts) dphi (K_ts is "normally negative").
    """
    return p.K_sf * p.T_f ** 2 / 2.0 - p.K_tsf, p.K_sr * p.T_r ** 2 / 2.0 - p.K_tsr


def plant_vehicle(p, load_transfer_lag_s: float = 0.1) -> VehicleParams:
    """Our VehicleParams matched to CommonRoad parameter set `p` (see the test docstring)."""
    t = p.tire
    tyre = TyreParams(
        nominal_load_n=4000.0,
        lat_stiffness_peak_per_rad=-t.p_ky1 * PKY2_LINEAR / 2.0,  # K_y -> 2 p_Ky1 Fz / p_Ky2 = |CR p_ky1| Fz
        lat_stiffness_load_ratio=PKY2_LINEAR,
        lat_shape_c=t.p_cy1,
        lat_curvature_e=t.p_ey1,
        lat_friction=t.p_dy1,
        long_stiffness_per_load=t.p_kx1,
        long_shape_c=t.p_cx1,
        long_curvature_e=t.p_ex1,
        long_friction=t.p_dx1,
        relaxation_length_long_m=0.0,
        relaxation_length_lat_m=0.0,
        rolling_resistance_coeff=0.0,
    )
    k_f, k_r = roll_stiffness_nmprad(p)
    return VehicleParams(
        name=f"commonroad_{p.m:.0f}kg",
        source="CommonRoad vehicle parameters (commonroad-vehicle-models 3.x), matched for the cross-check",
        mass_kg=p.m,
        yaw_inertia_kgm2=p.I_z,  # MB's yaw equation uses I_z alone
        cg_to_front_m=p.a,
        cg_to_rear_m=p.b,
        cg_height_m=p.h_s,  # MB's pitch moment and STD's load transfer use h_s
        track_front_m=p.T_f,
        track_rear_m=p.T_r,
        wheel_radius_m=p.R_w,
        wheel_inertia_kgm2=p.I_y_w,
        length_m=p.l,
        width_m=p.w,
        front_overhang_m=0.8,
        roll_stiffness_front_fraction=k_f / (k_f + k_r),
        load_transfer_lag_s=load_transfer_lag_s,
        drag_coeff=0.0,
        frontal_area_m2=0.0,
        engine_power_w=1e6,
        max_accel_mps2=11.5,
        max_decel_mps2=11.5,
        drive_front_fraction=p.T_se,
        brake_front_fraction=p.T_sb,
        steer_lag_s=STEER_LAG_S,
        steer_rate_max_radps=p.steering.v_max,
        steer_max_rad=p.steering.max,
        tyre=tyre,
    )


def make_plant(p, **kw) -> Plant:
    controller = SpeedController(kp_1ps=SPEED_KP, ki_1ps2=SPEED_KI, integral_max_mps2=SPEED_IMAX)
    return Plant(plant_vehicle(p, **kw), mu=1.0, substep_s=1e-3, controller=controller)


def _pi(v_target: float, vx: float, integral: float) -> float:
    """The plant's PI law (predcomp.vehicle.plant._deriv), unsaturated (never saturates here)."""
    i_term = max(-SPEED_IMAX, min(SPEED_IMAX, SPEED_KI * integral))
    return SPEED_KP * (v_target - vx) + i_term


class Reference:
    """A CommonRoad model with the shared steering lag and PI speed hold.

    State: the model's own state plus the speed-error integral (last entry).
    """

    def __init__(self, kind: str, p):
        if kind not in ("mb", "std"):
            raise ValueError(kind)
        self.kind, self.p = kind, p
        self.n = 29 if kind == "mb" else 9
        self._straight: dict[float, np.ndarray] = {}

    # -- model glue
    def vx(self, x) -> float:
        return x[3] if self.kind == "mb" else x[3] * math.cos(x[6])

    def rhs(self, t, x, cmd, v_target):
        xs = list(x[: self.n])
        e = v_target - self.vx(xs)
        u = [(cmd - xs[2]) / STEER_LAG_S, _pi(v_target, self.vx(xs), x[self.n])]
        f = (vehicle_dynamics_mb if self.kind == "mb" else vehicle_dynamics_std)(xs, u, self.p)
        return list(f) + [e]

    def outputs(self, x, cmd, v_target) -> tuple[float, float]:
        """(yaw rate, lateral acceleration = sum of body-frame lateral tyre forces / m)."""
        f = self.rhs(0.0, x, cmd, v_target)
        p = self.p
        if self.kind == "mb":
            # the joint forces cancel in the sum over sprung and unsprung bodies
            ay = (p.m_s * f[10] + p.m_uf * f[15] + p.m_ur * f[20]) / p.m + x[5] * x[3]
        else:
            v, beta = x[3], x[6]
            ay = f[3] * math.sin(beta) + v * math.cos(beta) * (f[6] + x[5])  # d(v sin b)/dt + r v cos b
        return x[5], ay

    # -- steady states
    def _free(self) -> np.ndarray:
        return np.array([i for i in range(self.n + 1) if i not in (0, 1, 4)])

    def steady(self, steer_rad: float, v_target: float, guess=None, t_approach: float = 1.5) -> np.ndarray:
        """Steady cornering (all derivatives but position and heading zero) at v_x = v_target.

        The guess (default: CommonRoad's init state) is first run for `t_approach` s with
        the command held, then the steady state is solved for from there.
        """
        if guess is None:
            guess = self.initial_guess(v_target)
        x = np.array(guess, float)
        if t_approach > 0.0:
            sol = solve_ivp(self.rhs, (0.0, t_approach), x, args=(steer_rad, v_target), method="LSODA",
                            rtol=1e-7, atol=1e-7)
            x = sol.y[:, -1]
        free = self._free()

        def res(z):
            xx = x.copy()
            xx[free] = z
            return np.asarray(self.rhs(0.0, xx, steer_rad, v_target))[free]

        sol = root(res, x[free], method="hybr", options={"xtol": 1e-13})
        x[free] = sol.x
        scale = np.maximum(1.0, np.abs(np.asarray(self.rhs(0.0, x, steer_rad, v_target))[free]).max())
        if not (sol.success or np.abs(res(sol.x)).max() < 1e-8 * scale):
            raise RuntimeError(f"{self.kind} steady state at {steer_rad} rad: {sol.message}")
        return x

    def initial_guess(self, v_target: float) -> list[float]:
        if self.kind == "mb":
            x0 = init_mb([0.0, 0.0, 0.0, v_target, 0.0, 0.0, 0.0], self.p)
        else:
            x0 = init_std([0.0, 0.0, 0.0, v_target, 0.0, 0.0, 0.0], self.p)
        return list(x0) + [0.0]

    def straight(self, v_target: float) -> np.ndarray:
        """Steady straight running at v_target (computed once per speed)."""
        if v_target not in self._straight:
            self._straight[v_target] = self.steady(0.0, v_target)
        return self._straight[v_target].copy()

    # -- transient runs
    def run(self, schedule: Schedule, v_target: float, t_end: float, x0=None) -> dict[str, np.ndarray]:
        """Start at x0 (default: straight at v_target), steer with `schedule` held per DT_S.

        Outputs are sampled every DT_S, at the command of the step that ends there (as the
        plant reports them). Stretches of equal commands are integrated in one call.
        """
        x = self.straight(v_target) if x0 is None else np.array(x0, float)
        n_steps = int(round(t_end / DT_S))
        cmds = [schedule(k * DT_S) for k in range(n_steps)]
        out = np.empty((n_steps + 1, 4))
        r, ay = self.outputs(x, cmds[0] if cmds else 0.0, v_target)
        out[0] = (r, ay, x[2], self.vx(x))
        k = 0
        while k < n_steps:
            j = k
            while j + 1 < n_steps and cmds[j + 1] == cmds[k]:
                j += 1
            grid = np.arange(k + 1, j + 2) * DT_S
            sol = solve_ivp(self.rhs, (k * DT_S, (j + 1) * DT_S), x, args=(cmds[k], v_target), method="LSODA",
                            rtol=RTOL, atol=ATOL, t_eval=grid)
            if sol.status != 0:
                raise RuntimeError(f"{self.kind}: solve_ivp failed at t={k * DT_S:.2f} s: {sol.message}")
            bad = ~np.all(np.isfinite(sol.y), axis=0)
            if bad.any():
                raise RuntimeError(f"{self.kind}: non-finite state from t={grid[np.argmax(bad)]:.2f} s")
            for i in range(grid.size):
                r, ay = self.outputs(sol.y[:, i], cmds[k], v_target)
                out[k + 1 + i] = (r, ay, sol.y[2, i], self.vx(sol.y[:, i]))
            x = sol.y[:, -1]
            k = j + 1
        return {"time_s": np.arange(n_steps + 1) * DT_S, "yaw_rate_radps": out[:, 0],
                "lat_accel_mps2": out[:, 1], "steer_rad": out[:, 2], "vx_mps": out[:, 3], "state": x}

    def settle(self, steer_rad: float, v_target: float, t_s: float = 6.0) -> dict[str, float]:
        """Steady state by simulation only, for the published sets: their camber terms switch
        with sign(camber), which defeats a root solver (and chatters while running
        straight, so the steer is applied from CommonRoad's init state at t = 0). Returns
        the outputs after `t_s` s and the yaw-rate drift over the last second (relative)."""
        x = np.array(self.initial_guess(v_target))
        sol = solve_ivp(self.rhs, (0.0, t_s), x, args=(steer_rad, v_target), method="LSODA", rtol=1e-8,
                        atol=1e-8, t_eval=[t_s - 1.0, t_s])
        r, ay = self.outputs(sol.y[:, -1], steer_rad, v_target)
        return {"yaw_rate_radps": r, "lat_accel_mps2": ay, "drift_rel": abs(sol.y[5, -1] / sol.y[5, 0] - 1.0)}


def run_plant(plant: Plant, schedule: Schedule, v_target: float, t_end: float,
              allow_failure: bool = False, x0=None) -> dict[str, np.ndarray]:
    """Our plant on the same schedule from x0 (default: straight at v_target), outputs every DT_S.

    A divergence-guard stop (spin-out) raises, or with allow_failure=True ends the run
    early with ``ok`` False and the ``reason``.
    """
    x = initial_state(plant.vehicle, 0.0, 0.0, 0.0, v_target) if x0 is None else np.array(x0, float)
    n_steps = int(round(t_end / DT_S))
    out = np.empty((n_steps + 1, 4))
    ev = plant.evaluate(x, 0.0, v_target)
    out[0] = (x[IYAWRATE], ev["lat_accel_mps2"], x[ISTEER], x[IVX])
    ok, reason, k_end = True, "ok", n_steps
    for k in range(n_steps):
        step = plant.step(x, schedule(k * DT_S), v_target, DT_S)
        if not step.ok:
            if not allow_failure:
                raise RuntimeError(f"plant: {step.reason} at t={k * DT_S:.2f} s")
            ok, reason, k_end = False, f"{step.reason} at t={k * DT_S:.2f} s", k
            break
        x = step.state
        out[k + 1] = (x[IYAWRATE], step.outputs["lat_accel_mps2"], x[ISTEER], x[IVX])
    return {"time_s": np.arange(k_end + 1) * DT_S, "yaw_rate_radps": out[:k_end + 1, 0],
            "lat_accel_mps2": out[:k_end + 1, 1], "steer_rad": out[:k_end + 1, 2], "vx_mps": out[:k_end + 1, 3],
            "state": x, "ok": ok, "reason": reason}


def plant_steady(plant: Plant, steer_rad: float, v_target: float, t_settle: float = 6.0,
                 x0=None) -> dict:
    """Our plant's steady cornering at `steer_rad`: the steer held for `t_settle` s from x0
    (default: straight running).

    Returns yaw rate, a_y, v_x, the state, and the drift of the yaw rate over the last
    second (relative), which tells whether it really settled.
    """
    run = run_plant(plant, lambda t: steer_rad, v_target, t_settle, x0=x0)
    r = run["yaw_rate_radps"]
    k1 = int(round(1.0 / DT_S))
    return {"yaw_rate_radps": float(r[-1]), "lat_accel_mps2": float(run["lat_accel_mps2"][-1]),
            "vx_mps": float(run["vx_mps"][-1]), "drift_rel": float(abs(r[-1] - r[-1 - k1]) / abs(r[-1])),
            "outputs": plant.evaluate(run["state"], steer_rad, v_target), "state": run["state"]}


def steady_sweep(ref: Reference, plant: Plant, v_target: float, targets_g) -> list[dict]:
    """Reference and plant steady states at the steering angles that give the reference
    the target lateral accelerations (continuation in steer, secant on a_y to 0.05 %)."""
    p = ref.p
    x = ref.straight(v_target)
    ratio = (p.a + p.b) / v_target ** 2  # steer per a_y of the neutral car
    rows = []
    x_plant = None
    for target in targets_g:
        ay_t = target * G
        steer = ay_t * ratio
        x = ref.steady(steer, v_target, x, t_approach=0.5)
        ay = ref.outputs(x, steer, v_target)[1]
        prev = None
        for _ in range(4):  # secant on a_y(steer), to 0.05 %
            if abs(ay / ay_t - 1.0) < 5e-4:
                break
            new = steer * ay_t / ay if prev is None else steer + (ay_t - ay) * (steer - prev[0]) / (ay - prev[1])
            prev = (steer, ay)
            steer = new
            x = ref.steady(steer, v_target, x, t_approach=0.0)
            ay = ref.outputs(x, steer, v_target)[1]
        r_ref, ay_ref = ref.outputs(x, steer, v_target)
        ratio = steer / ay_ref
        ours = plant_steady(plant, steer, v_target, x0=x_plant)  # continuation, as for the reference
        x_plant = ours["state"]
        rows.append({"steer_rad": steer, "ay_ref_mps2": ay_ref, "yaw_ref_radps": r_ref,
                     "yaw_rel": ours["yaw_rate_radps"] / r_ref - 1.0,
                     "ay_rel": ours["lat_accel_mps2"] / ay_ref - 1.0,
                     "plant_drift_rel": ours["drift_rel"], "plant_vx_err_mps": ours["vx_mps"] - v_target,
                     "ref_state": x, "plant_outputs": ours["outputs"]})
    return rows


def bicycle_run(bp, v_mps: float, schedule: Schedule, t_end: float) -> dict[str, np.ndarray]:
    """The linear single-track model (Gillespie 1992 eqs. 6-36/6-37 with a first-order
    steering lag) on the same held-command grid, exact discretisation (matrix exponential)."""
    from scipy.linalg import expm

    m, iz, a, b = bp.mass_kg, bp.yaw_inertia_kgm2, bp.cg_to_front_m, bp.cg_to_rear_m
    cf, cr = bp.cornering_stiffness_front_npr, bp.cornering_stiffness_rear_npr
    A = np.array([
        [-(cf + cr) / (m * v_mps), (b * cr - a * cf) / (m * v_mps) - v_mps, cf / m],
        [(b * cr - a * cf) / (iz * v_mps), -(a * a * cf + b * b * cr) / (iz * v_mps), a * cf / iz],
        [0.0, 0.0, -1.0 / bp.steer_lag_s],
    ])
    B = np.array([0.0, 0.0, 1.0 / bp.steer_lag_s])
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3] = A, B
    E = expm(M * DT_S)
    Ad, Bd = E[:3, :3], E[:3, 3]
    n_steps = int(round(t_end / DT_S))
    z = np.zeros(3)
    out = np.zeros((n_steps + 1, 2))
    for k in range(n_steps):
        u = schedule(k * DT_S)
        z = Ad @ z + Bd * u
        dz = A @ z + B * u
        out[k + 1] = (z[1], dz[0] + v_mps * z[1])
    return {"time_s": np.arange(n_steps + 1) * DT_S, "yaw_rate_radps": out[:, 0], "lat_accel_mps2": out[:, 1]}


def mb_wheel_loads_n(p, x) -> list[float]:
    """MB's four vertical tyre forces (its own formula; LF, RF, LR, RR in MB's labels)."""
    return [(x[16] + p.R_w * (math.cos(x[13]) - 1) - 0.5 * p.T_f * math.sin(x[13])) * p.K_zt,
            (x[16] + p.R_w * (math.cos(x[13]) - 1) + 0.5 * p.T_f * math.sin(x[13])) * p.K_zt,
            (x[21] + p.R_w * (math.cos(x[18]) - 1) - 0.5 * p.T_r * math.sin(x[18])) * p.K_zt,
            (x[21] + p.R_w * (math.cos(x[18]) - 1) + 0.5 * p.T_r * math.sin(x[18])) * p.K_zt]


def std_commanded_accel_mps2(ref: Reference, x, v_target: float) -> float:
    """The acceleration the speed hold commands in STD's state x (STD's load transfer uses it)."""
    return _pi(v_target, ref.vx(x), x[ref.n])
