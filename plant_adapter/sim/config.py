"""Configuration of the simulated plant.

Every default is the reference bench of ``shared/reference/SCENARIO.md`` (the
seed paper's bench, Table 1, plus the physical assumptions stated there). All
dataclasses are frozen; derive variants with :func:`dataclasses.replace` or with
:meth:`PlantConfig.with_changes`, which also reaches nested fields::

    cfg = reference_bench().with_changes(cylinder__dead_volume_p_m3=2.2e-5,
                                         sensors__offset_p_pa=500.0)

Units are SI throughout; pressures are absolute.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from typing import Any, Literal

__all__ = [
    "CylinderConfig",
    "FrictionConfig",
    "GasConfig",
    "ValveConfig",
    "SensorConfig",
    "LeakConfig",
    "PlantConfig",
    "PositionKind",
    "reference_bench",
]

PositionKind = Literal["incremental", "absolute"]
_AID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _finite(*values: float) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


@dataclass(frozen=True)
class CylinderConfig:
    """Double-acting cylinder with a through rod (seed Table 1).

    Chamber volumes (PROTOCOL.md, +y grows the P chamber)::

        V_P(y) = S·half_stroke + dead_p + S·y
        V_N(y) = S·half_stroke + dead_n − S·y

    The wall area wetted by a chamber's gas, used for heat exchange, counts the
    piston face and the end cap (``S`` each) and the barrel and rod over the
    chamber's equivalent length ``V/S`` (the dead volume is counted as extra
    length)::

        A_wall(V) = 2·S + π·(bore + rod)·V/S

    Parameters
    ----------
    piston_area_m2 : float, m²
        Effective piston area S, π/4·(bore² − rod²) = 7238 mm².
    half_stroke_m : float, m
        y ∈ [−half_stroke, +half_stroke]; the end stops are there.
    dead_volume_p_m3, dead_volume_n_m3 : float, m³
        Volume of each side at its own end of stroke (ports and tubing).
    bore_m, rod_m : float, m
        Barrel bore and rod diameter (wall area only).
    moving_mass_kg : float, kg
        Piston, rod and load M.
    viscous_n_s_per_m : float, N·s/m
        Viscous friction coefficient b.
    """

    piston_area_m2: float = 7.238e-3
    half_stroke_m: float = 0.025
    dead_volume_p_m3: float = 2.0e-5
    dead_volume_n_m3: float = 2.0e-5
    bore_m: float = 0.100
    rod_m: float = 0.028
    moving_mass_kg: float = 5.0
    viscous_n_s_per_m: float = 60.0

    def __post_init__(self) -> None:
        _check(
            _finite(
                self.piston_area_m2,
                self.half_stroke_m,
                self.dead_volume_p_m3,
                self.dead_volume_n_m3,
                self.bore_m,
                self.rod_m,
                self.moving_mass_kg,
                self.viscous_n_s_per_m,
            ),
            "cylinder parameters must be finite numbers",
        )
        _check(self.piston_area_m2 > 0, "cylinder.piston_area_m2 must be > 0")
        _check(self.half_stroke_m > 0, "cylinder.half_stroke_m must be > 0")
        _check(self.dead_volume_p_m3 > 0, "cylinder.dead_volume_p_m3 must be > 0")
        _check(self.dead_volume_n_m3 > 0, "cylinder.dead_volume_n_m3 must be > 0")
        _check(self.bore_m > self.rod_m >= 0, "cylinder needs bore_m > rod_m >= 0")
        _check(self.moving_mass_kg > 0, "cylinder.moving_mass_kg must be > 0")
        _check(self.viscous_n_s_per_m >= 0, "cylinder.viscous_n_s_per_m must be >= 0")

    @property
    def v_p0(self) -> float:
        """V_P at y = 0, m³."""
        return self.piston_area_m2 * self.half_stroke_m + self.dead_volume_p_m3

    @property
    def v_n0(self) -> float:
        """V_N at y = 0, m³."""
        return self.piston_area_m2 * self.half_stroke_m + self.dead_volume_n_m3

    def volumes(self, y: float) -> tuple[float, float]:
        """Chamber volumes (V_P(y), V_N(y)), m³."""
        s = self.piston_area_m2
        return self.v_p0 + s * y, self.v_n0 - s * y

    @property
    def wall_area_coefficients(self) -> tuple[float, float]:
        """``(a0, a1)`` with ``A_wall(V) = a0 + a1·V``: a0 = 2S (m²), a1 = π(bore+rod)/S (1/m)."""
        s = self.piston_area_m2
        return 2.0 * s, math.pi * (self.bore_m + self.rod_m) / s

    def wall_area_m2(self, volume_m3: float) -> float:
        """Wall area wetted by a chamber of volume V, m² (see class docstring)."""
        a0, a1 = self.wall_area_coefficients
        return a0 + a1 * volume_m3


@dataclass(frozen=True)
class FrictionConfig:
    """Tustin dry friction with true stiction (seed eq. 6).

    While sliding, ``F_dry(v) = sign(v)·[F_c + (F_s − F_c)·exp(−|v|/v_s)]``; at rest
    the piston stays put while ``|ΣF| < F_s``.

    Parameters
    ----------
    static_n : float, N
        Breakaway force F_s.
    coulomb_n : float, N
        Coulomb (kinetic) force F_c ≤ F_s.
    stribeck_m_s : float, m/s
        Stribeck velocity v_s.
    """

    static_n: float = 150.0
    coulomb_n: float = 100.0
    stribeck_m_s: float = 0.005

    def __post_init__(self) -> None:
        _check(_finite(self.static_n, self.coulomb_n, self.stribeck_m_s), "friction must be finite")
        _check(0.0 <= self.coulomb_n <= self.static_n, "friction needs 0 <= coulomb_n <= static_n")
        _check(self.stribeck_m_s > 0, "friction.stribeck_m_s must be > 0")


@dataclass(frozen=True)
class GasConfig:
    """Air and heat exchange of the plant (not the observer's polytropic model).

    Parameters
    ----------
    r : float, J/(kg·K)
        Specific gas constant of air.
    gamma : float
        Ratio of specific heats (the plant's true adiabatic index).
    supply_temperature_k : float, K
        Temperature of the air entering a chamber from the supply.
    wall_temperature_k : float, K
        Barrel, piston and rod wall temperature; also the ambient temperature of
        air drawn back from the exhaust.
    heat_transfer_w_m2k : float, W/(m²·K)
        Convective coefficient h in ``Q̇ = h·A_wall·(T_wall − T)``. With 20 W/(m²K)
        a sealed chamber at mid-stroke has the thermal time constant
        ``τ = m·c_v/(h·A_wall) = p·V/((γ−1)·T·h·A_wall)`` ≈ 1.0 s at 3 bar abs
        (0.34 s at 1 bar, 2.3 s at 7 bar). 0 makes the chambers adiabatic.
    initial_temperature_k : float or None, K
        Gas temperature of both chambers when the plant starts (a check begins a few
        milliseconds later): air that has just been expanded by a motion is colder
        than the wall, air that has been compressed is warmer. None: at the wall
        temperature. ``SimulatedPlant(temperature0_k=...)`` overrides it.
    """

    r: float = 287.0
    gamma: float = 1.4
    supply_temperature_k: float = 293.15
    wall_temperature_k: float = 293.15
    heat_transfer_w_m2k: float = 20.0
    initial_temperature_k: float | None = None

    def __post_init__(self) -> None:
        _check(
            _finite(
                self.r,
                self.gamma,
                self.supply_temperature_k,
                self.wall_temperature_k,
                self.heat_transfer_w_m2k,
            ),
            "gas parameters must be finite",
        )
        _check(self.r > 0, "gas.r must be > 0")
        _check(1.0 < self.gamma <= 1.67, "gas.gamma must lie in (1, 1.67]")
        _check(self.supply_temperature_k > 0, "gas.supply_temperature_k must be > 0")
        _check(self.wall_temperature_k > 0, "gas.wall_temperature_k must be > 0")
        _check(self.heat_transfer_w_m2k >= 0, "gas.heat_transfer_w_m2k must be >= 0")
        t0 = self.initial_temperature_k
        _check(
            t0 is None or (_finite(t0) and t0 > 0),
            "gas.initial_temperature_k must be None or a finite temperature > 0",
        )

    @property
    def cv(self) -> float:
        """Specific heat at constant volume r/(γ−1), J/(kg·K)."""
        return self.r / (self.gamma - 1.0)


@dataclass(frozen=True)
class ValveConfig:
    """One proportional servovalve feeding one chamber (Festo MPYE-5-1/8-HF).

    The spool position ``s`` is normalised to [−1, 1]: the command maps
    linearly, ``s_cmd = (u − u_neutral)/(u_max − u_neutral)`` above neutral and
    ``(u − u_neutral)/(u_neutral − u_min)`` below. Two metering edges, each an
    ISO 6358 restriction (:mod:`plant_adapter.sim.valve`) whose sonic conductance
    is proportional to its opening, with a small underlap δ so that both edges
    leak at the centre::

        C_supply  = C·(1+g)·(1+g_s)·clip(s + δ, 0, 1 + δ)/(1 + δ)
        C_exhaust = C·(1+g)·(1+g_e)·clip(δ − s, 0, 1 + δ)/(1 + δ)

    δ is solved from ``centre_leakage_l_min_anr``: the steady flow through the
    valve at ``u_neutral`` with its chamber port blocked (supply → chamber →
    exhaust, both edges at conductance C·δ/(1+δ)) at the leakage reference
    pressures.

    The spool follows the command as a second-order system,
    ``s̈ = ω²(s_cmd − s) − 2ζω·ṡ``, ω = 2π·spool_frequency_hz.

    One valve *instance* differs from its type (:meth:`nominal`) by its gain errors
    and by three deviations of its spool set point (:meth:`ValvePhysics.set_point
    <plant_adapter.sim.valve.ValvePhysics.set_point>`)::

        x     = normalised(u − null_offset_v)                    (null offset)
        s*    = x + κ·b·tanh(x/b),  b = neutral_band_v/(u_max − u_neutral)
        s_cmd = play(s*, width = hysteresis_v/(u_max − u_neutral))   (hysteresis)

    κ = ``neutral_gain_error`` is the relative change of the flow gain at neutral,
    fading out beyond ``neutral_band_v`` (flow nonlinearity near neutral, where the
    excitation of a check runs); the play operator keeps ``s_cmd`` within half the
    hysteresis width of ``s*`` and moves it only when pushed.

    Parameters
    ----------
    sonic_conductance_m3_s_pa : float, m³/(s·Pa)
        C of one edge at full opening (|s| = 1).
    critical_ratio_b : float
        ISO 6358 critical pressure ratio b.
    laminar_ratio : float
        Pressure ratio above which the edge flow is linear in Δp (laminar
        branch). 0.99 keeps the branch to Δp < 1 % of the upstream pressure, well
        below any pressure swing of interest, while bounding dq/dp at Δp → 0 to
        ≈ 17·C·ρ0 (0.999 would triple that stiffness, 0.995 double it).
    u_neutral_v, u_min_v, u_max_v : float, V
        Closed-centre command and command range.
    centre_leakage_l_min_anr : float, l/min (ANR)
        Blocked-port leakage at the centre; 0 gives a perfectly closed centre.
    leakage_reference_supply_pa, leakage_reference_exhaust_pa : float, Pa abs
        Pressures at which the leakage is stated (6 bar gauge ≈ 7 bar abs).
    spool_frequency_hz, spool_damping : float
        Natural frequency (Hz) and damping ratio of the spool.
    gain_error : float
        Relative conductance error of the whole valve (both edges).
    gain_error_supply, gain_error_exhaust : float
        Relative conductance error of one edge, multiplied with ``gain_error``:
        +0.03 makes that edge's conductance 1.03 times the nominal one.
    null_offset_v : float, V
        Command at which this instance's spool sits at its geometric centre, minus
        ``u_neutral_v``.
    hysteresis_v : float, V
        Total width of the spool's hysteresis band, in command volts (≥ 0).
    neutral_gain_error : float
        κ, the relative flow-gain deviation at neutral (> −1).
    neutral_band_v : float, V
        Width of the command band about neutral over which κ fades out (> 0).
    """

    sonic_conductance_m3_s_pa: float = 2.7e-8
    critical_ratio_b: float = 0.3
    laminar_ratio: float = 0.99
    u_neutral_v: float = 5.0
    u_min_v: float = 0.0
    u_max_v: float = 10.0
    centre_leakage_l_min_anr: float = 10.0
    leakage_reference_supply_pa: float = 7.0e5
    leakage_reference_exhaust_pa: float = 1.013e5
    spool_frequency_hz: float = 100.0
    spool_damping: float = 0.7
    gain_error: float = 0.0
    gain_error_supply: float = 0.0
    gain_error_exhaust: float = 0.0
    null_offset_v: float = 0.0
    hysteresis_v: float = 0.0
    neutral_gain_error: float = 0.0
    neutral_band_v: float = 0.25

    def __post_init__(self) -> None:
        _check(
            _finite(
                self.sonic_conductance_m3_s_pa,
                self.critical_ratio_b,
                self.laminar_ratio,
                self.u_neutral_v,
                self.u_min_v,
                self.u_max_v,
                self.centre_leakage_l_min_anr,
                self.leakage_reference_supply_pa,
                self.leakage_reference_exhaust_pa,
                self.spool_frequency_hz,
                self.spool_damping,
                self.gain_error,
                self.gain_error_supply,
                self.gain_error_exhaust,
                self.null_offset_v,
                self.hysteresis_v,
                self.neutral_gain_error,
                self.neutral_band_v,
            ),
            "valve parameters must be finite",
        )
        _check(self.sonic_conductance_m3_s_pa > 0, "valve.sonic_conductance_m3_s_pa must be > 0")
        _check(0.0 <= self.critical_ratio_b < 1.0, "valve.critical_ratio_b must lie in [0, 1)")
        _check(
            self.critical_ratio_b < self.laminar_ratio < 1.0,
            "valve.laminar_ratio must lie in (critical_ratio_b, 1)",
        )
        _check(
            self.u_min_v < self.u_neutral_v < self.u_max_v, "valve needs u_min < u_neutral < u_max"
        )
        _check(self.centre_leakage_l_min_anr >= 0, "valve.centre_leakage_l_min_anr must be >= 0")
        _check(
            0 < self.leakage_reference_exhaust_pa < self.leakage_reference_supply_pa,
            "valve leakage reference needs 0 < exhaust < supply",
        )
        _check(self.spool_frequency_hz > 0, "valve.spool_frequency_hz must be > 0")
        _check(self.spool_damping > 0, "valve.spool_damping must be > 0")
        for name in ("gain_error", "gain_error_supply", "gain_error_exhaust", "neutral_gain_error"):
            _check(getattr(self, name) > -1.0, f"valve.{name} must be > -1")
        _check(self.hysteresis_v >= 0, "valve.hysteresis_v must be >= 0")
        _check(self.neutral_band_v > 0, "valve.neutral_band_v must be > 0")
        _check(
            abs(self.null_offset_v) < min(self.u_max_v - self.u_neutral_v,
                                          self.u_neutral_v - self.u_min_v),
            "valve.null_offset_v must lie within the command range",
        )

    @property
    def supply_gain(self) -> float:
        """Conductance factor of the supply edge, (1 + gain_error)(1 + gain_error_supply)."""
        return (1.0 + self.gain_error) * (1.0 + self.gain_error_supply)

    @property
    def exhaust_gain(self) -> float:
        """Conductance factor of the exhaust edge, (1 + gain_error)(1 + gain_error_exhaust)."""
        return (1.0 + self.gain_error) * (1.0 + self.gain_error_exhaust)

    def nominal(self) -> ValveConfig:
        """The valve type: this valve without its instance's deviations (gain errors, null
        offset, hysteresis, gain near neutral)."""
        return dataclasses.replace(
            self,
            gain_error=0.0,
            gain_error_supply=0.0,
            gain_error_exhaust=0.0,
            null_offset_v=0.0,
            hysteresis_v=0.0,
            neutral_gain_error=0.0,
        )

    @property
    def ideal(self) -> bool:
        """No instance deviation of the spool set point (null offset, hysteresis, κ)."""
        return self.null_offset_v == 0.0 and self.hysteresis_v == 0.0 and (
            self.neutral_gain_error == 0.0
        )

    def with_gain_error(self, gain_error: float) -> ValveConfig:
        """The same valve with a relative conductance error on both edges."""
        return dataclasses.replace(self, gain_error=gain_error)


@dataclass(frozen=True)
class SensorConfig:
    """Chamber pressure sensors and the position sensor.

    Pressure reading (each sensor, each sample, t the plant time)::

        p_meas = quantise(clip((1 + span)·p + offset + drift·t + σ·N(0, 1), p_min, p_max))

    with ``quantise`` rounding to the LSB ``(p_max − p_min)/(2^bits − 1)``.

    Position reading, rounded to ``position_resolution_m``::

        incremental: value = y − incremental_offset_m          (+ noise)
        absolute:    value = y + absolute_bias_m + absolute_drift_m_per_s·t   (+ noise)

    Parameters
    ----------
    pressure_min_pa, pressure_max_pa : float, Pa abs
        Sensor range (0–10 bar abs).
    pressure_bits : int
        ADC resolution.
    pressure_noise_sigma_pa : float, Pa
        White noise standard deviation, independent per sensor and sample.
    offset_p_pa, offset_n_pa : float, Pa
        Static offset of the P and N sensors.
    span_error_p, span_error_n : float
        Relative span (gain) error of the P and N sensors: +0.002 reads 0.2 % high.
    offset_drift_p_pa_s, offset_drift_n_pa_s : float, Pa/s
        Slow drift of each sensor's offset (thermal drift of the sensor), in plant time.
    position_kind : "incremental" | "absolute"
        Position sensor type (PROTOCOL.md ``position.kind``).
    position_resolution_m : float, m
        Resolution (encoder count or LVDT digitisation step).
    incremental_offset_m : float, m
        Encoder power-up zero: the absolute position is ``value + offset``.
    absolute_bias_m, absolute_drift_m_per_s : float
        Bias (m) and drift (m/s, in plant time) of an absolute sensor.
    position_noise_sigma_m : float, m
        White noise of the position reading (0 by default).
    """

    pressure_min_pa: float = 0.0
    pressure_max_pa: float = 10.0e5
    pressure_bits: int = 16
    pressure_noise_sigma_pa: float = 300.0
    offset_p_pa: float = 0.0
    offset_n_pa: float = 0.0
    span_error_p: float = 0.0
    span_error_n: float = 0.0
    offset_drift_p_pa_s: float = 0.0
    offset_drift_n_pa_s: float = 0.0
    position_kind: PositionKind = "incremental"
    position_resolution_m: float = 1e-6
    incremental_offset_m: float = 0.0
    absolute_bias_m: float = 0.0
    absolute_drift_m_per_s: float = 0.0
    position_noise_sigma_m: float = 0.0

    def __post_init__(self) -> None:
        _check(
            _finite(
                self.pressure_min_pa,
                self.pressure_max_pa,
                self.pressure_noise_sigma_pa,
                self.offset_p_pa,
                self.offset_n_pa,
                self.span_error_p,
                self.span_error_n,
                self.offset_drift_p_pa_s,
                self.offset_drift_n_pa_s,
                self.position_resolution_m,
                self.incremental_offset_m,
                self.absolute_bias_m,
                self.absolute_drift_m_per_s,
                self.position_noise_sigma_m,
            ),
            "sensor parameters must be finite",
        )
        _check(0.0 <= self.pressure_min_pa < self.pressure_max_pa, "sensor pressure range invalid")
        _check(
            isinstance(self.pressure_bits, int) and 1 <= self.pressure_bits <= 32,
            "sensors.pressure_bits must be an int in [1, 32]",
        )
        _check(self.pressure_noise_sigma_pa >= 0, "sensors.pressure_noise_sigma_pa must be >= 0")
        _check(
            self.position_kind in ("incremental", "absolute"),
            "sensors.position_kind must be 'incremental' or 'absolute'",
        )
        _check(self.position_resolution_m > 0, "sensors.position_resolution_m must be > 0")
        _check(self.position_noise_sigma_m >= 0, "sensors.position_noise_sigma_m must be >= 0")
        _check(
            self.span_error_p > -1.0 and self.span_error_n > -1.0,
            "sensors.span_error_p/n must be > -1",
        )

    @property
    def ideal_pressure(self) -> bool:
        """No span error and no offset drift (the reading is p + offset + noise)."""
        return (
            self.span_error_p == 0.0
            and self.span_error_n == 0.0
            and self.offset_drift_p_pa_s == 0.0
            and self.offset_drift_n_pa_s == 0.0
        )

    @property
    def pressure_lsb_pa(self) -> float:
        """Quantisation step of the pressure reading, Pa."""
        return (self.pressure_max_pa - self.pressure_min_pa) / float(2**self.pressure_bits - 1)


@dataclass(frozen=True)
class LeakConfig:
    """Air leaks of the cylinder and its fittings (none by default).

    Each leak is stated by the flow it lets through at a reference condition, in
    l/min (ANR, ISO 8778), and is physical from there on:

    * **fitting** (a loose port fitting or a cracked tube, per chamber): an ISO 6358
      orifice from the chamber to the atmosphere (the exhaust pressure) with critical
      ratio ``fitting_critical_ratio_b``, sized so that it passes ``fitting_*_l_min`` from
      a chamber at ``reference_pressure_pa`` and the wall temperature;
    * **rod seal** (per chamber: the rod passes through both end caps): a laminar gap,
      ``q = G·(p − p_atm)``, passing ``rod_*_l_min`` at ``reference_pressure_pa``;
    * **piston seal**: a laminar gap between the chambers, ``q = G·(p_P − p_N)`` from P
      to N, passing ``piston_l_min`` at a difference of ``piston_reference_dp_pa``.

    Air leaving a chamber leaves at its temperature; air drawn in from the atmosphere
    (a chamber below it) comes in at the wall temperature, across the piston seal at
    the other chamber's.
    """

    fitting_p_l_min: float = 0.0
    fitting_n_l_min: float = 0.0
    rod_p_l_min: float = 0.0
    rod_n_l_min: float = 0.0
    piston_l_min: float = 0.0
    reference_pressure_pa: float = 2.0e5
    piston_reference_dp_pa: float = 1.0e5
    fitting_critical_ratio_b: float = 0.5

    def __post_init__(self) -> None:
        vals = (
            self.fitting_p_l_min,
            self.fitting_n_l_min,
            self.rod_p_l_min,
            self.rod_n_l_min,
            self.piston_l_min,
            self.reference_pressure_pa,
            self.piston_reference_dp_pa,
            self.fitting_critical_ratio_b,
        )
        _check(_finite(*vals), "leak parameters must be finite")
        _check(all(v >= 0 for v in vals[:5]), "leak flows must be >= 0")
        _check(self.reference_pressure_pa > 0, "leaks.reference_pressure_pa must be > 0")
        _check(self.piston_reference_dp_pa > 0, "leaks.piston_reference_dp_pa must be > 0")
        _check(
            0.0 <= self.fitting_critical_ratio_b < 0.99,
            "leaks.fitting_critical_ratio_b must lie in [0, 0.99)",
        )

    @property
    def any(self) -> bool:
        """At least one leak is open."""
        return (
            self.fitting_p_l_min > 0
            or self.fitting_n_l_min > 0
            or self.rod_p_l_min > 0
            or self.rod_n_l_min > 0
            or self.piston_l_min > 0
        )


@dataclass(frozen=True)
class PlantConfig:
    """The whole simulated plant (defaults: SCENARIO.md reference bench).

    Parameters
    ----------
    cylinder, friction, gas : CylinderConfig, FrictionConfig, GasConfig
        Mechanics and thermodynamics.
    valve_p, valve_n : ValveConfig
        The servovalves feeding chamber P and chamber N.
    sensors : SensorConfig
        Pressure and position sensors.
    leaks : LeakConfig
        Air leaks (none by default).
    supply_pressure_pa, exhaust_pressure_pa : float, Pa abs
        Regulated supply (7 bar abs, 40 l tank: constant) and exhaust (1.013 bar).
    sample_rate_hz : float, Hz
        Sampling and control rate the adapter publishes.
    static_friction_min_n : float, N
        The breakaway lower bound the description *states* (not the true F_s).
    aid : str
        Actuator id, ``[A-Za-z0-9_-]{1,64}``.
    integration_dt_s : float, s
        Largest internal integration substep.
    external_force_n : float, N
        Constant external axial force on the piston, positive towards +y: a weight W
        on a vertical axis pulling towards −y is ``−W`` (PROTOCOL.md v1.1 ``load_n``).
    """

    cylinder: CylinderConfig = field(default_factory=CylinderConfig)
    friction: FrictionConfig = field(default_factory=FrictionConfig)
    gas: GasConfig = field(default_factory=GasConfig)
    valve_p: ValveConfig = field(default_factory=ValveConfig)
    valve_n: ValveConfig = field(default_factory=ValveConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    leaks: LeakConfig = field(default_factory=LeakConfig)
    supply_pressure_pa: float = 7.0e5
    exhaust_pressure_pa: float = 1.013e5
    sample_rate_hz: float = 1000.0
    static_friction_min_n: float = 120.0
    aid: str = "press-7"
    integration_dt_s: float = 1.0e-4
    external_force_n: float = 0.0

    def __post_init__(self) -> None:
        _check(
            _finite(
                self.supply_pressure_pa,
                self.exhaust_pressure_pa,
                self.sample_rate_hz,
                self.static_friction_min_n,
                self.integration_dt_s,
                self.external_force_n,
            ),
            "plant parameters must be finite",
        )
        _check(
            0 < self.exhaust_pressure_pa < self.supply_pressure_pa,
            "plant needs 0 < exhaust_pressure_pa < supply_pressure_pa",
        )
        _check(self.sample_rate_hz > 0, "sample_rate_hz must be > 0")
        _check(self.static_friction_min_n > 0, "static_friction_min_n must be > 0")
        _check(bool(_AID.match(self.aid)), f"aid must match {_AID.pattern}, got {self.aid!r}")
        _check(0 < self.integration_dt_s <= 1e-2, "integration_dt_s must lie in (0, 0.01] s")

    def with_changes(self, **changes: Any) -> PlantConfig:
        """A copy with fields replaced; ``section__field=value`` reaches nested configs.

        Examples
        --------
        >>> cfg = reference_bench().with_changes(sample_rate_hz=500.0,
        ...                                      valve_p__gain_error=0.03)
        >>> cfg.valve_p.gain_error
        0.03
        """
        top: dict[str, Any] = {}
        nested: dict[str, dict[str, Any]] = {}
        for key, value in changes.items():
            if "__" in key:
                section, sub = key.split("__", 1)
                nested.setdefault(section, {})[sub] = value
            else:
                top[key] = value
        for section, subs in nested.items():
            base = top.get(section, getattr(self, section))
            if not dataclasses.is_dataclass(base) or isinstance(base, type):
                raise TypeError(f"{section} is not a nested configuration")
            top[section] = dataclasses.replace(base, **subs)
        return dataclasses.replace(self, **top)

    def with_valve_gain_errors(self, p: float = 0.0, n: float = 0.0) -> PlantConfig:
        """A copy whose valves have the whole-valve gain errors ``p`` and ``n`` (relative)."""
        return dataclasses.replace(
            self, valve_p=self.valve_p.with_gain_error(p), valve_n=self.valve_n.with_gain_error(n)
        )

    def nominal(self) -> PlantConfig:
        """A copy whose valves are their type (no gain error, no instance deviation)."""
        return dataclasses.replace(
            self, valve_p=self.valve_p.nominal(), valve_n=self.valve_n.nominal()
        )


def reference_bench(**changes: Any) -> PlantConfig:
    """The SCENARIO.md reference bench, optionally with :meth:`PlantConfig.with_changes`."""
    cfg = PlantConfig()
    return cfg.with_changes(**changes) if changes else cfg
