"""Delphin2 AUV depth/pitch parameters: values, units and sources, as a frozen dataclass."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from mpc_casadi.core.errors import ValidationError

# Sources: "software" = the vehicle's public control software (Southampton-Maritime-Robotics/
# DelphinROSv3, src/lowlevel_controllers/scripts/archive/ and src/hardware_interfaces/scripts/
# archive/); "estimate" = not in the software, estimated for this project. See
# /work/shared/delphin2_parameters.md.
#
# Sign conventions (as in the vehicle software): Z depth positive down; vertical tunnel thrust
# positive down; pitch θ positive nose-up, so the front thruster has a negative lever arm; net
# buoyancy acts upward and enters the depth equation as B < 0.

# Fields that must be strictly positive, and fields that must be ≥ 0.
_POSITIVE = (
    "L", "L_hydro", "diameter", "V", "m", "M", "I", "g", "xT1", "T_T", "K_T", "D",
    "speed_factor", "rpm_max", "rho",
)
_NON_NEGATIVE = (
    "BG", "k_d", "k_p", "c_z", "c_theta", "d_z_plant", "d_theta_plant",
    "rpm_deadband_low", "rpm_deadband_high",
)


@dataclass(frozen=True)
class Delphin2Parameters:
    """Physical parameters of the Delphin2 depth/pitch model (SI units).

    Every field carries its unit and source in a comment. Alternatives that appear in other
    versions of the vehicle software are noted; use :meth:`with_changes` to try them.

    Raises
    ------
    ValidationError
        On construction, if a value is not finite or violates its sign/range (the message names
        the field and the bad value).

    """

    # --- hull ---------------------------------------------------------------------------------
    L: float = 1.96  # hull length [m]; software
    L_hydro: float = 2.0  # length used in the hydrodynamic formulas [m]; software
    diameter: float = 0.26  # hull diameter [m]; estimate, consistent with the drag numbers
    V: float = 0.08  # envelope volume [m³]; software (drag refs use V^(2/3) = 0.1857 m²)

    # --- rigid body + added mass --------------------------------------------------------------
    m: float = 55.0  # mass in the restoring moment [kg]; software
    M: float = 167.5  # heave mass incl. added mass [kg]; software
    I: float = 70.0  # pitch inertia incl. added inertia [kg·m²]; software (one version: 50)  # noqa: E741
    BG: float = 0.011  # metacentric height, centre of buoyancy above gravity [m]; software
    g: float = 9.81  # gravitational acceleration [m/s²]; software
    B: float = -5.0  # net buoyancy in the depth eq. [N], positive down (5 N up); software
    #                  (4.5 N and 6 N appear in other versions)

    # --- thruster geometry --------------------------------------------------------------------
    xT0: float = -0.55  # front vertical thruster lever arm [m] (negative: ahead of CG); software
    xT1: float = 0.49  # rear vertical thruster lever arm [m] (positive: behind CG); software

    # --- damping ------------------------------------------------------------------------------
    # linear heave damping of the controller model [N·s/m] = 0.0862·½ρV^(2/3); software
    k_d: float = 8.0
    # linear pitch damping of the controller model [N·m·s/rad] = 0.01303·½ρV^(2/3); software
    k_p: float = 1.21
    # quadratic heave drag of the plant ½ρC_DZ·A_Z [kg/m] = 3.28·½ρV^(2/3); software
    c_z: float = 304.5
    # quadratic pitch drag of the plant ½ρC_Dθ·A_θ [N·m·s²/rad²] = 4.84·½ρV^(2/3); software
    # (looks large against strip theory, ~72)
    c_theta: float = 449.0
    # extra linear heave damping added by the vehicle's plant simulator [N·s/m]; software
    d_z_plant: float = 20.0
    # extra linear pitch damping added by the vehicle's plant simulator [N·m·s/rad]; software
    d_theta_plant: float = 10.0

    # --- thrusters ----------------------------------------------------------------------------
    T_T: float = 0.43  # thruster first-order time constant [s]; estimate (later identification)
    K_T: float = 0.46  # thrust coefficient, with n in rev/s [-]; software
    D: float = 0.070  # thruster diameter [m]; software
    speed_factor: float = 1.13  # empirical factor: speed demand = 1.13·n of eq. (5) [-]; software
    rpm_max: float = 2300.0  # thruster speed demand limit [rpm]; software
    rpm_deadband_low: float = 130.0  # lower edge of the motor dead band [rpm]; software
    rpm_deadband_high: float = 145.0  # upper edge of the motor dead band [rpm]; software

    # --- environment --------------------------------------------------------------------------
    rho: float = 1000.0  # water density [kg/m³]; software (fresh-water tank)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                try:
                    value = float(value)
                except (TypeError, ValueError):
                    raise ValidationError(
                        f"Delphin2Parameters.{f.name} must be a number, got {value!r}"
                    ) from None
            if not math.isfinite(value):
                raise ValidationError(
                    f"Delphin2Parameters.{f.name} must be finite, got {value!r}"
                )
            object.__setattr__(self, f.name, float(value))
        for name in _POSITIVE:
            if getattr(self, name) <= 0.0:
                raise ValidationError(
                    f"Delphin2Parameters.{name} must be > 0, got {getattr(self, name)!r}"
                )
        for name in _NON_NEGATIVE:
            if getattr(self, name) < 0.0:
                raise ValidationError(
                    f"Delphin2Parameters.{name} must be ≥ 0, got {getattr(self, name)!r}"
                )
        if self.xT0 >= 0.0:
            raise ValidationError(
                "Delphin2Parameters.xT0 (front thruster arm) must be < 0 in the nose-up-positive "
                f"convention, got {self.xT0!r}"
            )
        if self.rpm_deadband_high < self.rpm_deadband_low:
            raise ValidationError(
                "Delphin2Parameters.rpm_deadband_high must be ≥ rpm_deadband_low, got "
                f"{self.rpm_deadband_high!r} < {self.rpm_deadband_low!r}"
            )
        if self.rpm_deadband_high >= self.rpm_max:
            raise ValidationError(
                "Delphin2Parameters.rpm_max must exceed the dead band, got "
                f"{self.rpm_max!r} ≤ {self.rpm_deadband_high!r}"
            )

    # --- derived quantities -------------------------------------------------------------------
    @property
    def G(self) -> float:
        """Restoring pitch stiffness G = BG·m·g [N·m/rad] (5.94 for the defaults)."""
        return self.BG * self.m * self.g

    @property
    def drag_reference_area(self) -> float:
        """Drag reference area V^(2/3) [m²]."""
        return self.V ** (2.0 / 3.0)

    @property
    def thrust_coefficient(self) -> float:
        """ρ K_T D⁴ [kg·m]: thrust = ρ K_T D⁴ n² with n in rev/s (eq. 5)."""
        return self.rho * self.K_T * self.D**4

    @property
    def pitch_natural_period(self) -> float:
        """Undamped pitch natural period 2π √(I/G) [s] (≈ 21.6 s)."""
        return 2.0 * math.pi * math.sqrt(self.I / self.G) if self.G > 0 else math.inf

    @property
    def pitch_damping_ratio(self) -> float:
        """Pitch damping ratio of the controller model k_p / (2 √(G I)) [-] (≈ 0.03)."""
        return self.k_p / (2.0 * math.sqrt(self.G * self.I)) if self.G > 0 else math.inf

    def with_changes(self, **changes: Any) -> Delphin2Parameters:
        """Return a copy with some fields replaced (validated again).

        Parameters
        ----------
        **changes
            Field names and their new values, e.g. ``I=50.0`` or ``B=-6.0``.

        Returns
        -------
        Delphin2Parameters
            The new, validated parameter set.

        Raises
        ------
        ValidationError
            For an unknown field name or an invalid value.

        """
        known = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - known)
        if unknown:
            raise ValidationError(f"unknown Delphin2Parameters field(s): {unknown}")
        return dataclasses.replace(self, **changes)
