"""Actuator parameters, shaped after the PROTOCOL.md actuator description.

The description published on ``plant/<aid>/info`` is the parameter set the
estimator takes. :func:`actuator_from_description` validates it and builds the
frozen dataclasses below; :meth:`ActuatorParams.to_description` writes it back.

Geometry (PROTOCOL.md, paper eq. 2 generalised to unequal dead volumes)::

    V_P(y) = V_P0 + S·y,  V_P0 = S·half_stroke + dead_volume_p
    V_N(y) = V_N0 − S·y,  V_N0 = S·half_stroke + dead_volume_n

With ``V0 = (V_P0 + V_N0)/2`` and ``y_c = (V_N0 − V_P0)/(2S)`` this is the
paper's symmetric form in the shifted coordinate ``y − y_c``:
``V_P = V0 + S(y − y_c)``, ``V_N = V0 − S(y − y_c)``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from .errors import ParameterError

__all__ = [
    "CylinderParams",
    "GasParams",
    "ValveTable",
    "ValveParams",
    "PositionSensorParams",
    "PressureSensorParams",
    "ActuatorParams",
    "DEFAULT_FLOW_UNCERTAINTY_REL",
    "DEFAULT_FLOW_UNCERTAINTY_KG_S",
    "DEFAULT_NULL_FLOW_UNCERTAINTY_KG_S",
    "DEFAULT_FLOW_UNCERTAINTY_SMALL_REL",
    "DEFAULT_DEAD_VOLUME_UNCERTAINTY_REL",
    "actuator_from_description",
    "AID_PATTERN",
]

AID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
MAX_SUPPLY_PA = 5.0e6
"""No pneumatic supply exceeds 50 bar absolute."""
MAX_DEAD_TO_SWEPT = 50.0
"""A dead volume beyond this many swept volumes makes y unobservable (eq. 41)."""
SensorKind = Literal["incremental", "absolute"]
FloatArray = NDArray[np.float64]

# Safe defaults of the optional quality fields (docs/protocol.md): what a v1 description
# that states nothing about its own quality is assumed to be worth. Standard
# uncertainties (1 σ); deliberately wide, so that its intervals stay honest.
DEFAULT_FLOW_UNCERTAINTY_REL = 0.03
"""A catalogue valve against a table measured on another valve of its type (±3 % and
more)."""
DEFAULT_FLOW_UNCERTAINTY_KG_S = 5.0e-5
"""The absolute part of a valve's flow error near neutral (null offset, lap, hysteresis)."""
DEFAULT_FLOW_UNCERTAINTY_SMALL_REL = 0.3
"""The relative uncertainty of a valve's smallest flows (the near-neutral part saturates)."""
DEFAULT_NULL_FLOW_UNCERTAINTY_KG_S = 1.0e-4
"""A valve's flow at its table's zero-flow command: ≈ 5 l/min (ANR)."""
DEFAULT_DEAD_VOLUME_UNCERTAINTY_REL = 0.10
"""Dead volumes from drawings (ports, tubing): 10 %."""
DEFAULT_SPAN_UNCERTAINTY_REL = 0.005
DEFAULT_OFFSET_UNCERTAINTY_PA = 1.0e3
DEFAULT_DRIFT_UNCERTAINTY_PA_S = 50.0


def _opt_nonneg(name: str, value: Any, default: float) -> float:
    """An optional quality field: absent (None) gives ``default``; else a finite ≥ 0 number."""
    if value is None:
        return default
    v = _finite(name, value)
    if v < 0.0:
        raise ParameterError(f"{name} must be >= 0, got {v!r}")
    return v


def _positive(name: str, value: Any) -> float:
    v = _finite(name, value)
    if v <= 0.0:
        raise ParameterError(f"{name} must be > 0, got {v!r}")
    return v


def _finite(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ParameterError(f"{name} must be a number, got {type(value).__name__}")
    try:
        v = float(value)
    except OverflowError:  # an integer beyond any float
        raise ParameterError(f"{name} must be finite, got an integer beyond any float") from None
    if not math.isfinite(v):
        raise ParameterError(f"{name} must be finite, got {v!r}")
    return v


def _get(d: Mapping[str, Any], key: str, where: str) -> Any:
    if not isinstance(d, Mapping):
        raise ParameterError(f"{where} must be an object, got {type(d).__name__}")
    if key not in d:
        raise ParameterError(f"{where}.{key} is missing")
    return d[key]


@dataclass(frozen=True)
class CylinderParams:
    """Cylinder geometry and the stated breakaway-force lower bound.

    Parameters
    ----------
    piston_area_m2 : float, m²
        Effective piston area S (paper Table 1).
    half_stroke_m : float, m
        y ranges over [−half_stroke, +half_stroke].
    dead_volume_p_m3, dead_volume_n_m3 : float, m³
        Dead volume of each side at its end of stroke (ports and tubing included).
    static_friction_min_n : float, N
        Lower bound of the breakaway force; |ΔF_pneu| is kept below it (eq. 23).
    dead_volume_uncertainty_rel : float
        Optional: standard uncertainty of each dead volume, relative (default 10 %).
    bore_m, rod_m : float or None, m
        Optional: bore and rod diameter, for the barrel's wall area in the thermal model
        (default: from the piston area with a rod of 28 % of the bore).
    """

    piston_area_m2: float
    half_stroke_m: float
    dead_volume_p_m3: float
    dead_volume_n_m3: float
    static_friction_min_n: float
    dead_volume_uncertainty_rel: float = DEFAULT_DEAD_VOLUME_UNCERTAINTY_REL
    bore_m: float | None = None
    rod_m: float | None = None

    def __post_init__(self) -> None:
        _positive("cylinder.piston_area_m2", self.piston_area_m2)
        _positive("cylinder.half_stroke_m", self.half_stroke_m)
        _positive("cylinder.dead_volume_p_m3", self.dead_volume_p_m3)
        _positive("cylinder.dead_volume_n_m3", self.dead_volume_n_m3)
        _positive("cylinder.static_friction_min_n", self.static_friction_min_n)
        u = _opt_nonneg("cylinder.dead_volume_uncertainty_rel", self.dead_volume_uncertainty_rel, 0)
        if u > 1.0:
            raise ParameterError(f"cylinder.dead_volume_uncertainty_rel must be <= 1, got {u}")
        if self.bore_m is not None:
            _positive("cylinder.bore_m", self.bore_m)
        if self.rod_m is not None:
            r = _opt_nonneg("cylinder.rod_m", self.rod_m, 0.0)
            if self.bore_m is not None and not r < self.bore_m:
                raise ParameterError("cylinder.rod_m must be smaller than cylinder.bore_m")

    @property
    def wall_perimeter_m(self) -> float:
        """π·(bore + rod): the wetted perimeter of barrel and rod, m (the thermal model's
        wall area per length). Without ``bore_m``, from the piston area with a rod of 28 %
        of the bore (the reference bench's proportions)."""
        if self.bore_m is not None:
            rod = self.rod_m if self.rod_m is not None else 0.0
            return math.pi * (self.bore_m + rod)
        bore = math.sqrt(4.0 * self.piston_area_m2 / (math.pi * (1.0 - 0.28**2)))
        return math.pi * 1.28 * bore

    @property
    def v_p0(self) -> float:
        """V_P at y = 0, m³."""
        return self.piston_area_m2 * self.half_stroke_m + self.dead_volume_p_m3

    @property
    def v_n0(self) -> float:
        """V_N at y = 0, m³."""
        return self.piston_area_m2 * self.half_stroke_m + self.dead_volume_n_m3

    @property
    def v0(self) -> float:
        """The paper's half volume V0 (mean of V_P0 and V_N0), m³ (eq. 3)."""
        return 0.5 * (self.v_p0 + self.v_n0)

    @property
    def y_centre(self) -> float:
        """y_c where V_P = V_N; 0 for equal dead volumes, m."""
        return (self.v_n0 - self.v_p0) / (2.0 * self.piston_area_m2)

    @property
    def half_length(self) -> float:
        """The paper's l/2 = V0/S (eq. 3), m; > half_stroke + |y_c|."""
        return self.v0 / self.piston_area_m2

    def volumes(self, y: float) -> tuple[float, float]:
        """Chamber volumes (V_P(y), V_N(y)), m³ (eq. 2)."""
        s = self.piston_area_m2
        return self.v_p0 + s * y, self.v_n0 - s * y


@dataclass(frozen=True)
class GasParams:
    """The observer's gas model: polytropic index k, gas constant r, supply temperature T."""

    polytropic_k: float = 1.2
    r_j_per_kg_k: float = 287.0
    supply_temperature_k: float = 293.15

    def __post_init__(self) -> None:
        k = _positive("gas.polytropic_k", self.polytropic_k)
        if not 1.0 <= k <= 1.67:
            raise ParameterError(f"gas.polytropic_k must lie in [1, 1.67], got {k}")
        _positive("gas.r_j_per_kg_k", self.r_j_per_kg_k)
        t = _positive("gas.supply_temperature_k", self.supply_temperature_k)
        if not 150.0 <= t <= 500.0:
            raise ParameterError(f"gas.supply_temperature_k out of range [150, 500] K: {t}")

    @property
    def krt(self) -> float:
        """k·r·T, J/kg."""
        return self.polytropic_k * self.r_j_per_kg_k * self.supply_temperature_k


def _strictly_increasing(name: str, values: Sequence[float] | FloatArray) -> FloatArray:
    try:
        a = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ParameterError(f"{name} must be a list of numbers") from exc
    if a.ndim != 1 or a.size < 2:
        raise ParameterError(f"{name} must be a list of at least 2 numbers")
    if not np.all(np.isfinite(a)):
        raise ParameterError(f"{name} contains a non-finite value")
    if not np.all(np.diff(a) > 0):
        raise ParameterError(f"{name} must be strictly increasing")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ValveTable:
    """Measured steady-state valve characteristic (paper §2.3).

    ``qm_kg_s[i, j]`` is the mass flow into the chamber (kg/s, negative out of it)
    at command ``u_v[i]`` and chamber pressure ``p_pa[j]``.
    """

    u_v: FloatArray
    p_pa: FloatArray
    qm_kg_s: FloatArray

    def __post_init__(self) -> None:
        u = _strictly_increasing("table.u_v", self.u_v)
        p = _strictly_increasing("table.p_pa", self.p_pa)
        try:
            q = np.array(self.qm_kg_s, dtype=np.float64)
        except (TypeError, ValueError, OverflowError) as exc:
            raise ParameterError("table.qm_kg_s must be a 2-D list of numbers") from exc
        if q.shape != (u.size, p.size):
            raise ParameterError(
                f"table.qm_kg_s must have shape ({u.size}, {p.size}) = (len(u_v), len(p_pa)), "
                f"got {q.shape}"
            )
        if not np.all(np.isfinite(q)):
            raise ParameterError("table.qm_kg_s contains a non-finite value")
        if np.any(p <= 0):
            raise ParameterError("table.p_pa must be absolute pressures > 0")
        # Flow must not decrease with the command at any pressure (more u, more inflow).
        if np.any(np.diff(q, axis=0) < -1e-12 * max(1.0, float(np.abs(q).max()))):
            raise ParameterError("table.qm_kg_s must be non-decreasing in u_v at every pressure")
        q.setflags(write=False)
        object.__setattr__(self, "u_v", u)
        object.__setattr__(self, "p_pa", p)
        object.__setattr__(self, "qm_kg_s", q)

    def to_dict(self) -> dict[str, Any]:
        return {
            "u_v": self.u_v.tolist(),
            "p_pa": self.p_pa.tolist(),
            "qm_kg_s": self.qm_kg_s.tolist(),
        }


@dataclass(frozen=True)
class ValveParams:
    """One servovalve: command range, closed-centre command, its flow table and the table's
    quality.

    ``flow_uncertainty_rel`` (optional, 1 σ) is the relative uncertainty of the valve's
    real flow against its table for large flows; ``flow_uncertainty_kg_s`` (a) and
    ``flow_uncertainty_small_rel`` (κ_n) that of the near-neutral part (null offset, lap,
    hysteresis): a flow of amplitude Q is uncertain by ``√(rel² + (a/(Q + a/κ_n))²)``
    relative, which tends to ``a/Q`` for large flows and to κ_n for the smallest.
    ``null_flow_uncertainty_kg_s`` (optional, 1 σ) is that of the flow at the table's
    zero-flow command (what the leak check cannot tell from a leak without a baseline).
    """

    table: ValveTable
    u_neutral_v: float = 5.0
    u_min_v: float = 0.0
    u_max_v: float = 10.0
    flow_uncertainty_rel: float = DEFAULT_FLOW_UNCERTAINTY_REL
    flow_uncertainty_kg_s: float = DEFAULT_FLOW_UNCERTAINTY_KG_S
    null_flow_uncertainty_kg_s: float = DEFAULT_NULL_FLOW_UNCERTAINTY_KG_S
    flow_uncertainty_small_rel: float = DEFAULT_FLOW_UNCERTAINTY_SMALL_REL

    def __post_init__(self) -> None:
        _opt_nonneg("valve.flow_uncertainty_rel", self.flow_uncertainty_rel, 0.0)
        _opt_nonneg("valve.flow_uncertainty_kg_s", self.flow_uncertainty_kg_s, 0.0)
        _opt_nonneg("valve.null_flow_uncertainty_kg_s", self.null_flow_uncertainty_kg_s, 0.0)
        _opt_nonneg("valve.flow_uncertainty_small_rel", self.flow_uncertainty_small_rel, 0.0)
        lo = _finite("valve.u_min_v", self.u_min_v)
        hi = _finite("valve.u_max_v", self.u_max_v)
        mid = _finite("valve.u_neutral_v", self.u_neutral_v)
        if not lo < mid < hi:
            raise ParameterError(
                f"valve needs u_min_v < u_neutral_v < u_max_v, got {lo}, {mid}, {hi}"
            )

    def near_neutral(self, q_amp_kg_s: float) -> float:
        """The near-neutral part of the relative flow uncertainty at amplitude Q (1 σ),
        ``a/(Q + a/κ_n)``."""
        a, kn = self.flow_uncertainty_kg_s, self.flow_uncertainty_small_rel
        if a <= 0.0 or kn <= 0.0:
            return 0.0
        return a / (max(q_amp_kg_s, 0.0) + a / kn)


@dataclass(frozen=True)
class PositionSensorParams:
    kind: SensorKind = "incremental"
    resolution_m: float = 1e-6

    def __post_init__(self) -> None:
        if self.kind not in ("incremental", "absolute"):
            raise ParameterError(
                f"position_sensor.kind must be 'incremental' or 'absolute', got {self.kind!r}"
            )
        _positive("position_sensor.resolution_m", self.resolution_m)


@dataclass(frozen=True)
class PressureSensorParams:
    """The chamber pressure sensors' quality (optional; standard uncertainties, 1 σ).

    Parameters
    ----------
    span_uncertainty_rel : float
        Relative span (gain) error of each sensor.
    offset_uncertainty_pa : float, Pa
        Offset of each sensor. The valve tables are read at the reading, so an offset
        acts like a valve gain error (the budget's sensors term carries it).
    drift_uncertainty_pa_s : float, Pa/s
        Slow drift of each sensor's offset (the trend is removed with each lock-in
        period's; the offset it builds up until the batch is in the budget).
    """

    span_uncertainty_rel: float = DEFAULT_SPAN_UNCERTAINTY_REL
    offset_uncertainty_pa: float = DEFAULT_OFFSET_UNCERTAINTY_PA
    drift_uncertainty_pa_s: float = DEFAULT_DRIFT_UNCERTAINTY_PA_S

    def __post_init__(self) -> None:
        _opt_nonneg("pressure_sensors.span_uncertainty_rel", self.span_uncertainty_rel, 0.0)
        _opt_nonneg("pressure_sensors.offset_uncertainty_pa", self.offset_uncertainty_pa, 0.0)
        _opt_nonneg("pressure_sensors.drift_uncertainty_pa_s", self.drift_uncertainty_pa_s, 0.0)


@dataclass(frozen=True)
class ActuatorParams:
    """Everything the estimator knows about one actuator (PROTOCOL.md ``info``)."""

    aid: str
    cylinder: CylinderParams
    valve_p: ValveParams
    valve_n: ValveParams
    gas: GasParams = field(default_factory=GasParams)
    sample_rate_hz: float = 1000.0
    supply_pressure_pa: float = 7.0e5
    exhaust_pressure_pa: float = 1.013e5
    position_sensor: PositionSensorParams = field(default_factory=PositionSensorParams)
    protocol: int = 1
    pressure_sensors: PressureSensorParams = field(default_factory=PressureSensorParams)

    def __post_init__(self) -> None:
        import re

        if not isinstance(self.aid, str) or not re.match(AID_PATTERN, self.aid):
            raise ParameterError(f"aid must match {AID_PATTERN}, got {self.aid!r}")
        fs = _positive("sample_rate_hz", self.sample_rate_hz)
        if not 200.0 <= fs <= 5000.0:
            raise ParameterError(f"sample_rate_hz must lie in [200, 5000] Hz, got {fs}")
        ps = _positive("supply_pressure_pa", self.supply_pressure_pa)
        pe = _positive("exhaust_pressure_pa", self.exhaust_pressure_pa)
        if not pe < ps:
            raise ParameterError("exhaust_pressure_pa must be below supply_pressure_pa")
        if ps > MAX_SUPPLY_PA:
            raise ParameterError(f"supply_pressure_pa {ps!r} is beyond {MAX_SUPPLY_PA:.0f} Pa")
        c = self.cylinder
        # Plausibility (a description is input too): the pneumatic force cannot exceed
        # S·(p_s − p_e), so a larger stated breakaway bound would switch the guard off.
        f_max = self.max_pneumatic_force_n
        if c.static_friction_min_n > f_max:
            raise ParameterError(
                f"cylinder.static_friction_min_n {c.static_friction_min_n:.1f} N is beyond "
                f"S·(p_s − p_e) = {f_max:.1f} N, the largest force the chambers can make"
            )
        swept = c.piston_area_m2 * 2.0 * c.half_stroke_m
        for name, dv in (("p", c.dead_volume_p_m3), ("n", c.dead_volume_n_m3)):
            if dv > MAX_DEAD_TO_SWEPT * swept:
                raise ParameterError(
                    f"cylinder.dead_volume_{name}_m3 {dv!r} is more than {MAX_DEAD_TO_SWEPT:.0f} "
                    f"times the swept volume {swept:.3g} m³: the position is then unobservable"
                )
        if self.protocol != 1:
            raise ParameterError(f"unsupported protocol version {self.protocol!r} (this is 1)")

    @property
    def sample_period_s(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def max_pneumatic_force_n(self) -> float:
        """``S·(p_s − p_e)``: the largest force the chambers can make, N."""
        return self.cylinder.piston_area_m2 * (self.supply_pressure_pa - self.exhaust_pressure_pa)

    def to_description(self) -> dict[str, Any]:
        """The PROTOCOL.md actuator description (JSON-ready)."""
        c, g = self.cylinder, self.gas

        def valve(v: ValveParams) -> dict[str, Any]:
            return {
                "u_neutral_v": v.u_neutral_v,
                "u_min_v": v.u_min_v,
                "u_max_v": v.u_max_v,
                "table": v.table.to_dict(),
                "flow_uncertainty_rel": v.flow_uncertainty_rel,
                "flow_uncertainty_kg_s": v.flow_uncertainty_kg_s,
                "null_flow_uncertainty_kg_s": v.null_flow_uncertainty_kg_s,
                "flow_uncertainty_small_rel": v.flow_uncertainty_small_rel,
            }

        cyl: dict[str, Any] = {
            "piston_area_m2": c.piston_area_m2,
            "half_stroke_m": c.half_stroke_m,
            "dead_volume_p_m3": c.dead_volume_p_m3,
            "dead_volume_n_m3": c.dead_volume_n_m3,
            "static_friction_min_n": c.static_friction_min_n,
            "dead_volume_uncertainty_rel": c.dead_volume_uncertainty_rel,
        }
        if c.bore_m is not None:
            cyl["bore_m"] = c.bore_m
        if c.rod_m is not None:
            cyl["rod_m"] = c.rod_m
        ps = self.pressure_sensors

        return {
            "protocol": self.protocol,
            "aid": self.aid,
            "sample_rate_hz": self.sample_rate_hz,
            "cylinder": cyl,
            "gas": {
                "polytropic_k": g.polytropic_k,
                "r_j_per_kg_k": g.r_j_per_kg_k,
                "supply_temperature_k": g.supply_temperature_k,
            },
            "supply_pressure_pa": self.supply_pressure_pa,
            "exhaust_pressure_pa": self.exhaust_pressure_pa,
            "valves": {"p": valve(self.valve_p), "n": valve(self.valve_n)},
            "position_sensor": {
                "kind": self.position_sensor.kind,
                "resolution_m": self.position_sensor.resolution_m,
            },
            "pressure_sensors": {
                "span_uncertainty_rel": ps.span_uncertainty_rel,
                "offset_uncertainty_pa": ps.offset_uncertainty_pa,
                "drift_uncertainty_pa_s": ps.drift_uncertainty_pa_s,
            },
        }


def _valve_from(d: Any, where: str) -> ValveParams:
    t = _get(d, "table", where)
    table = ValveTable(
        u_v=_get(t, "u_v", f"{where}.table"),
        p_pa=_get(t, "p_pa", f"{where}.table"),
        qm_kg_s=_get(t, "qm_kg_s", f"{where}.table"),
    )
    return ValveParams(
        table=table,
        u_neutral_v=_finite(f"{where}.u_neutral_v", d.get("u_neutral_v", 5.0)),
        u_min_v=_finite(f"{where}.u_min_v", d.get("u_min_v", 0.0)),
        u_max_v=_finite(f"{where}.u_max_v", d.get("u_max_v", 10.0)),
        flow_uncertainty_rel=_opt_nonneg(
            f"{where}.flow_uncertainty_rel",
            d.get("flow_uncertainty_rel"),
            DEFAULT_FLOW_UNCERTAINTY_REL,
        ),
        flow_uncertainty_kg_s=_opt_nonneg(
            f"{where}.flow_uncertainty_kg_s",
            d.get("flow_uncertainty_kg_s"),
            DEFAULT_FLOW_UNCERTAINTY_KG_S,
        ),
        null_flow_uncertainty_kg_s=_opt_nonneg(
            f"{where}.null_flow_uncertainty_kg_s",
            d.get("null_flow_uncertainty_kg_s"),
            DEFAULT_NULL_FLOW_UNCERTAINTY_KG_S,
        ),
        flow_uncertainty_small_rel=_opt_nonneg(
            f"{where}.flow_uncertainty_small_rel",
            d.get("flow_uncertainty_small_rel"),
            DEFAULT_FLOW_UNCERTAINTY_SMALL_REL,
        ),
    )


def actuator_from_description(d: Mapping[str, Any]) -> ActuatorParams:
    """Validate a PROTOCOL.md actuator description and build :class:`ActuatorParams`.

    Raises
    ------
    ParameterError
        With the offending field named, for a missing field, a wrong type, a
        non-finite or out-of-range value, or a malformed valve table.
    """
    if not isinstance(d, Mapping):
        raise ParameterError(f"description must be an object, got {type(d).__name__}")
    cyl = _get(d, "cylinder", "description")
    cylinder = CylinderParams(
        piston_area_m2=_finite("cylinder.piston_area_m2", _get(cyl, "piston_area_m2", "cylinder")),
        half_stroke_m=_finite("cylinder.half_stroke_m", _get(cyl, "half_stroke_m", "cylinder")),
        dead_volume_p_m3=_finite(
            "cylinder.dead_volume_p_m3", _get(cyl, "dead_volume_p_m3", "cylinder")
        ),
        dead_volume_n_m3=_finite(
            "cylinder.dead_volume_n_m3", _get(cyl, "dead_volume_n_m3", "cylinder")
        ),
        static_friction_min_n=_finite(
            "cylinder.static_friction_min_n", _get(cyl, "static_friction_min_n", "cylinder")
        ),
        dead_volume_uncertainty_rel=_opt_nonneg(
            "cylinder.dead_volume_uncertainty_rel",
            cyl.get("dead_volume_uncertainty_rel"),
            DEFAULT_DEAD_VOLUME_UNCERTAINTY_REL,
        ),
        bore_m=None if cyl.get("bore_m") is None else _finite("cylinder.bore_m", cyl["bore_m"]),
        rod_m=None if cyl.get("rod_m") is None else _finite("cylinder.rod_m", cyl["rod_m"]),
    )
    gas_d = d.get("gas", {})
    if not isinstance(gas_d, Mapping):
        raise ParameterError("description.gas must be an object")
    gas = GasParams(
        polytropic_k=_finite("gas.polytropic_k", gas_d.get("polytropic_k", 1.2)),
        r_j_per_kg_k=_finite("gas.r_j_per_kg_k", gas_d.get("r_j_per_kg_k", 287.0)),
        supply_temperature_k=_finite(
            "gas.supply_temperature_k", gas_d.get("supply_temperature_k", 293.15)
        ),
    )
    valves = _get(d, "valves", "description")
    sensor_d = d.get("position_sensor", {})
    if not isinstance(sensor_d, Mapping):
        raise ParameterError("description.position_sensor must be an object")
    ps_d = d.get("pressure_sensors", {})
    if not isinstance(ps_d, Mapping):
        raise ParameterError("description.pressure_sensors must be an object")
    pressure_sensors = PressureSensorParams(
        span_uncertainty_rel=_opt_nonneg(
            "pressure_sensors.span_uncertainty_rel",
            ps_d.get("span_uncertainty_rel"),
            DEFAULT_SPAN_UNCERTAINTY_REL,
        ),
        offset_uncertainty_pa=_opt_nonneg(
            "pressure_sensors.offset_uncertainty_pa",
            ps_d.get("offset_uncertainty_pa"),
            DEFAULT_OFFSET_UNCERTAINTY_PA,
        ),
        drift_uncertainty_pa_s=_opt_nonneg(
            "pressure_sensors.drift_uncertainty_pa_s",
            ps_d.get("drift_uncertainty_pa_s"),
            DEFAULT_DRIFT_UNCERTAINTY_PA_S,
        ),
    )
    protocol = d.get("protocol", 1)
    if isinstance(protocol, bool) or not isinstance(protocol, int):
        raise ParameterError(f"protocol must be an integer, got {protocol!r}")
    return ActuatorParams(
        aid=_get(d, "aid", "description"),
        cylinder=cylinder,
        valve_p=_valve_from(_get(valves, "p", "valves"), "valves.p"),
        valve_n=_valve_from(_get(valves, "n", "valves"), "valves.n"),
        gas=gas,
        sample_rate_hz=_finite("sample_rate_hz", d.get("sample_rate_hz", 1000.0)),
        supply_pressure_pa=_finite(
            "supply_pressure_pa", _get(d, "supply_pressure_pa", "description")
        ),
        exhaust_pressure_pa=_finite(
            "exhaust_pressure_pa", _get(d, "exhaust_pressure_pa", "description")
        ),
        position_sensor=PositionSensorParams(
            kind=sensor_d.get("kind", "incremental"),
            resolution_m=_finite(
                "position_sensor.resolution_m", sensor_d.get("resolution_m", 1e-6)
            ),
        ),
        protocol=protocol,
        pressure_sensors=pressure_sensors,
    )
