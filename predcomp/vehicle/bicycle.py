"""Parameters of the single-track (bicycle) model that the MPC predicts with.

The MPC's model is deliberately simpler than the plant (linear tyres, small angles,
paper eq. (2)) and, in experiments, deliberately wrong: `apply_mismatch` derives the
MPC's "defective" parameters from the true ones (paper §III-C: shifted CG, other
tyre type). Cornering stiffnesses here are per *axle* (the paper's 2·C_c).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class BicycleParams:
    """Linear single-track model parameters (SI units).

    Attributes
    ----------
    mass_kg, yaw_inertia_kgm2
        Vehicle mass and yaw moment of inertia about the CG.
    cg_to_front_m, cg_to_rear_m
        Distances from the CG to the front and rear axles (a, b).
    cornering_stiffness_front_npr, cornering_stiffness_rear_npr
        Axle cornering stiffness dFy/dalpha at zero slip, N/rad (both tyres).
    steer_lag_s
        Time constant of the first-order steering actuator (0 = none).
    """

    mass_kg: float
    yaw_inertia_kgm2: float
    cg_to_front_m: float
    cg_to_rear_m: float
    cornering_stiffness_front_npr: float
    cornering_stiffness_rear_npr: float
    steer_lag_s: float = 0.0

    @property
    def wheelbase_m(self) -> float:
        return self.cg_to_front_m + self.cg_to_rear_m

    @property
    def understeer_gradient_s2pm(self) -> float:
        """Understeer gradient K such that r/delta = vx / (L + K vx^2), s^2/m.

        Gillespie, Fundamentals of Vehicle Dynamics, eq. 6-15 (in path-curvature form).
        """
        m, a, b = self.mass_kg, self.cg_to_front_m, self.cg_to_rear_m
        cf, cr = self.cornering_stiffness_front_npr, self.cornering_stiffness_rear_npr
        return m / self.wheelbase_m * (b / cf - a / cr)


@dataclass(frozen=True)
class ModelMismatch:
    """How the MPC's model differs from the plant (paper §III-C).

    Attributes
    ----------
    cg_shift_m
        CG moved forward by this much in the MPC model (negative = rearward);
        the wheelbase is kept.
    cornering_stiffness_scale
        Both axle cornering stiffnesses multiplied by this ("different tyre type").
    mass_scale, yaw_inertia_scale
        Multipliers on mass and yaw inertia.
    """

    cg_shift_m: float = 0.0
    cornering_stiffness_scale: float = 1.0
    mass_scale: float = 1.0
    yaw_inertia_scale: float = 1.0


def apply_mismatch(true: BicycleParams, mismatch: ModelMismatch) -> BicycleParams:
    """Return the MPC's defective parameters derived from the true ones.

    Raises
    ------
    ValueError
        If the shift puts the CG outside the wheelbase or a scale is not positive.
    """
    a = true.cg_to_front_m - mismatch.cg_shift_m
    b = true.cg_to_rear_m + mismatch.cg_shift_m
    if a <= 0.0 or b <= 0.0:
        raise ValueError(
            f"cg_shift_m={mismatch.cg_shift_m} moves the CG outside the wheelbase "
            f"(a={true.cg_to_front_m}, b={true.cg_to_rear_m})"
        )
    for name in ("cornering_stiffness_scale", "mass_scale", "yaw_inertia_scale"):
        if getattr(mismatch, name) <= 0.0:
            raise ValueError(f"{name} must be > 0, got {getattr(mismatch, name)}")
    return dataclasses.replace(
        true,
        mass_kg=true.mass_kg * mismatch.mass_scale,
        yaw_inertia_kgm2=true.yaw_inertia_kgm2 * mismatch.yaw_inertia_scale,
        cg_to_front_m=a,
        cg_to_rear_m=b,
        cornering_stiffness_front_npr=true.cornering_stiffness_front_npr
        * mismatch.cornering_stiffness_scale,
        cornering_stiffness_rear_npr=true.cornering_stiffness_rear_npr
        * mismatch.cornering_stiffness_scale,
    )
