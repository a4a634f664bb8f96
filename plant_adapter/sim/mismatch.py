"""A simulator that does not know the answer: plants drawn around what their description says.

The reference bench (:func:`~plant_adapter.sim.config.reference_bench`) is described
exactly: its tables are its own valves', its dead volumes and temperatures are the true
ones (``describe(config)``, the *exact* case). A real plant is not. Here a plant is drawn
from a :class:`CylinderFamily` with a :class:`Mismatch`, and its description is what an
integrator would write for it (:func:`datasheet_description`):

* **valves**: each of the plant's two valves is an *instance* of its :class:`ValveType`,
  with its own gain spread (whole valve and per metering edge), null offset, hysteresis,
  flow-gain nonlinearity near neutral and centre leakage; the description's tables come
  from a noisy characterisation run (flow meter noise, repeated reads, rebuilt as
  :func:`service.core.characterisation.table_from_run` does) of *other* instances of the
  same type;
* **cylinder**: the true dead volumes are off the declared ones by up to
  ``dead_volume_tolerance_rel`` (±10 %);
* **sensors**: span and offset errors and a slow drift of each pressure sensor; noise
  of 300–500 Pa;
* **gas**: the supply at 290–303 K (declared 293.15 K), the wall at 290–300 K, the gas
  starting up to 5 K away from the wall, and a wall heat-transfer coefficient drawn
  over 10–40 W/(m²·K), unknown to the estimator;
* **leaks** when asked for (:class:`~plant_adapter.sim.config.LeakConfig`).

The description also states its own quality, in the optional fields of
``docs/protocol.md`` (standard uncertainties, 1 σ): each valve's
``flow_uncertainty_rel``, the cylinder's ``dead_volume_uncertainty_rel`` and the pressure
sensors' ``span_uncertainty_rel``, ``offset_uncertainty_pa`` and ``drift_uncertainty_pa_s``.
Those are the spreads the draws really have (a uniform ±a has σ = a/√3), and the valve
type's declaration is measured on its own instances (:func:`measure_flow_quality`,
checked in ``tests/sim``), so the stated uncertainty is honest.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from service.core.characterisation import table_from_run

from .characterise import characterisation_run, describe
from .config import (
    CylinderConfig,
    FrictionConfig,
    LeakConfig,
    PlantConfig,
    ValveConfig,
    reference_bench,
)

__all__ = [
    "ValveType",
    "CylinderFamily",
    "FAMILIES",
    "Mismatch",
    "MismatchedPlant",
    "draw_plant",
    "datasheet_description",
    "measure_flow_quality",
]

_SQRT3 = math.sqrt(3.0)


@dataclass(frozen=True)
class ValveType:
    """A catalogue valve and the spread of its instances (all uniform, seeded draws).

    Parameters
    ----------
    nominal : ValveConfig
        The type (the MPYE-5-1/8-HF of SCENARIO.md by default).
    gain_spread : float
        Whole-valve conductance error, uniform in ±this.
    edge_spread : float
        Extra error of each metering edge, uniform in ±this.
    null_offset_spread_v : float, V
        Null offset, uniform in ±this (0.1 % of the 10 V range).
    hysteresis_max_v : float, V
        Hysteresis band width, uniform in [0, this] (0.1 % of the range).
    neutral_gain_spread : float
        κ, the flow-gain deviation near neutral, uniform in ±this.
    leakage_spread : float
        Centre leakage (hence the lap), nominal × (1 + uniform in ±this).

    Together: an instance's flow at a check's working openings is within ≈ ±3 % of
    another instance's table (the datasheet-like spread of issue 12), and far more near
    neutral, where the small chamber's valve works near the end stops.
    """

    nominal: ValveConfig = field(default_factory=ValveConfig)
    gain_spread: float = 0.025
    edge_spread: float = 0.005
    null_offset_spread_v: float = 0.01
    hysteresis_max_v: float = 0.01
    neutral_gain_spread: float = 0.03
    leakage_spread: float = 0.08

    def instance(self, rng: np.random.Generator) -> ValveConfig:
        """One valve of this type, drawn."""
        u = rng.uniform
        return dataclasses.replace(
            self.nominal,
            gain_error=float(u(-self.gain_spread, self.gain_spread)),
            gain_error_supply=float(u(-self.edge_spread, self.edge_spread)),
            gain_error_exhaust=float(u(-self.edge_spread, self.edge_spread)),
            null_offset_v=float(u(-self.null_offset_spread_v, self.null_offset_spread_v)),
            hysteresis_v=float(u(0.0, self.hysteresis_max_v)),
            neutral_gain_error=float(u(-self.neutral_gain_spread, self.neutral_gain_spread)),
            centre_leakage_l_min_anr=self.nominal.centre_leakage_l_min_anr
            * (1.0 + float(u(-self.leakage_spread, self.leakage_spread))),
        )

    declared_flow_uncertainty_rel: float = 0.025
    """What a description of this type states (``flow_uncertainty_rel``, 1 σ): an
    instance's flow gain against another instance's table, the large-signal part.
    :func:`measure_flow_quality` measures it (``tests/sim``)."""
    declared_flow_uncertainty_kg_s: float = 4.0e-5
    """The near-neutral part (``flow_uncertainty_kg_s``, a): with
    ``flow_uncertainty_small_rel`` (κ_n) a flow of amplitude Q is uncertain by
    ``√(rel² + (a/(Q + a/κ_n))²)`` relative (null offset, lap, hysteresis)."""
    declared_flow_uncertainty_small_rel: float = 0.25
    """κ_n: the relative uncertainty of the smallest flows."""
    declared_null_flow_uncertainty_kg_s: float = 6.5e-5
    """The flow at the table's zero-flow command (``null_flow_uncertainty_kg_s``), ≈ 3.3 l/min:
    what the leak check cannot tell from a leak without a baseline."""


def measure_flow_quality(
    vt: ValveType, pairs: int = 60, seed: int = 1
) -> tuple[dict[float, float], float]:
    """How far an instance's flows are from another instance's table, measured.

    For ``pairs`` seeded pairs (a, b): the command that makes b's steady flow follow a
    sinusoidal demand of amplitude Q at 2 ± 0.35 bar (the table's inverse), applied to a
    (with its hysteresis); the relative error of a's fundamental against b's own, for
    Q = 1e-4 … 4e-3 kg/s; and a's flow at b's zero-flow command at 2 bar.

    Returns
    -------
    (rms, null_rms)
        The RMS relative error per amplitude Q (kg/s) and the null flow's RMS (kg/s).
    """
    from ._ops import VECTOR
    from .valve import ValvePhysics

    rng = np.random.default_rng(seed)
    ug = np.linspace(1.0, 9.0, 8001)
    amps = (1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 4e-3)
    n = 400
    t = np.arange(2 * n) / n * 2.0 * math.pi
    ps, pe, ts = 7.0e5, 1.013e5, 293.15
    p = 2.0e5 - 0.35e5 * np.cos(t)

    def response(v: ValvePhysics, u: np.ndarray) -> np.ndarray:
        target = v.command_to_spool(u)
        spool = np.empty_like(target)
        prev = float(target[0])
        for i in range(target.size):
            prev = v.play(float(target[i]), prev)
            spool[i] = prev
        qs, _, _, qe, _, _ = v.flows_into(VECTOR, spool, p, np.full_like(p, ts), ps, ts, pe, ts)
        out: np.ndarray = qs + qe
        return out

    rel: dict[float, list[float]] = {q: [] for q in amps}
    nulls = []
    e = np.exp(-1j * t[n:])
    for _ in range(pairs):
        a = ValvePhysics.from_config(vt.instance(rng))
        b = ValvePhysics.from_config(vt.instance(rng))
        u0 = float(np.interp(0.0, b.steady_flow_into(ug, 2.0e5, ps, pe, ts), ug))
        nulls.append(float(a.steady_flow_into(u0, 2.0e5, ps, pe, ts)))
        for q in amps:
            demand = q * np.sin(t)
            u = np.empty_like(t)
            for j in range(0, t.size, 20):
                qb = b.steady_flow_into(ug, p[j], ps, pe, ts)
                u[j : j + 20] = np.interp(demand[j : j + 20], qb, ug)
            fa = np.sum(response(a, u)[n:] * e)
            fb = np.sum(response(b, u)[n:] * e)
            rel[q].append(float(abs(fa / fb) - 1.0))
    rms = {q: float(np.sqrt(np.mean(np.square(v)))) for q, v in rel.items()}
    return rms, float(np.sqrt(np.mean(np.square(nulls))))


@dataclass(frozen=True)
class CylinderFamily:
    """A cylinder size with its valves and friction (the nominal, declared values).

    ``bore_m``/``rod_m`` give the piston area ``π/4·(bore² − rod²)`` (a through rod).
    """

    name: str
    bore_m: float
    rod_m: float
    half_stroke_m: float
    dead_volume_p_m3: float
    dead_volume_n_m3: float
    static_friction_n: float
    coulomb_friction_n: float
    stated_min_friction_n: float
    moving_mass_kg: float
    valve_type: ValveType = field(default_factory=ValveType)

    @property
    def piston_area_m2(self) -> float:
        return math.pi / 4.0 * (self.bore_m**2 - self.rod_m**2)

    def config(self, **changes: Any) -> PlantConfig:
        """The nominal plant of this family (what its description declares)."""
        base = reference_bench()
        cyl = CylinderConfig(
            piston_area_m2=self.piston_area_m2,
            half_stroke_m=self.half_stroke_m,
            dead_volume_p_m3=self.dead_volume_p_m3,
            dead_volume_n_m3=self.dead_volume_n_m3,
            bore_m=self.bore_m,
            rod_m=self.rod_m,
            moving_mass_kg=self.moving_mass_kg,
        )
        fr = FrictionConfig(
            static_n=self.static_friction_n,
            coulomb_n=self.coulomb_friction_n,
            stribeck_m_s=base.friction.stribeck_m_s,
        )
        cfg = dataclasses.replace(
            base,
            cylinder=cyl,
            friction=fr,
            static_friction_min_n=self.stated_min_friction_n,
            valve_p=self.valve_type.nominal,
            valve_n=self.valve_type.nominal,
            aid=f"sim-{self.name}",
        )
        return cfg.with_changes(**changes) if changes else cfg


FAMILIES: dict[str, CylinderFamily] = {
    "reference": CylinderFamily(
        "reference", 0.100, 0.028, 0.025, 2.0e-5, 2.0e-5, 150.0, 100.0, 120.0, 5.0
    ),
    # the plant: 63/20 mm, 80 mm stroke, unequal dead volumes
    "c63": CylinderFamily("c63", 0.063, 0.020, 0.040, 8.0e-6, 1.4e-5, 110.0, 70.0, 90.0, 4.0),
    # kept out of every tuning: the benchmark's held-out family
    "c80": CylinderFamily("c80", 0.080, 0.025, 0.050, 1.5e-5, 1.0e-5, 130.0, 85.0, 100.0, 8.0),
}
"""The cylinder families of the tests and the benchmark."""


@dataclass(frozen=True)
class Mismatch:
    """How far a plant is from its description (uniform draws; see the module docstring).

    The ranges are bounds ``(lo, hi)`` or half-widths ``±a``.
    """

    dead_volume_tolerance_rel: float = 0.10
    sensor_offset_pa: float = 500.0
    sensor_span_rel: float = 0.003
    sensor_drift_pa_s: float = 20.0
    noise_pa: tuple[float, float] = (300.0, 500.0)
    supply_temperature_k: tuple[float, float] = (290.0, 303.0)
    wall_temperature_k: tuple[float, float] = (290.0, 300.0)
    gas_start_k: float = 5.0
    heat_transfer_w_m2k: tuple[float, float] = (10.0, 40.0)
    declared_temperature_k: float = 293.15
    characterisation_noise_rel: float = 0.005
    characterisation_repeats: int = 3
    table_pool: int = 16
    """Characterised instances of the type that tables are taken from."""


DEFAULT_MISMATCH = Mismatch()


@dataclass(frozen=True)
class MismatchedPlant:
    """A drawn plant: the truth, and what its description says."""

    family: str
    config: PlantConfig
    description: dict[str, Any]
    truth: Mapping[str, float]
    """The drawn quantities, for reports (true dead volumes, valve deviations, ...)."""


@functools.lru_cache(maxsize=16)
def _pooled_table(
    vt: ValveType, index: int, supply_pa: float, exhaust_pa: float, temperature_k: float,
    noise_rel: float, repeats: int,
) -> dict[str, Any]:  # fmt: skip
    """The table of the type's ``index``-th characterised instance (seeded by the index)."""
    rng = np.random.default_rng(7_000_003 + index)
    inst = vt.instance(rng)
    u, p, q = characterisation_run(
        inst,
        supply_pa,
        exhaust_pa,
        temperature_k,
        repeats=repeats,
        flow_noise_rel=noise_rel,
        seed=int(rng.integers(1 << 30)),
    )
    return table_from_run(u, p, q).to_dict()


def datasheet_description(
    config: PlantConfig,
    rng: np.random.Generator | int = 0,
    mismatch: Mismatch = DEFAULT_MISMATCH,
    *,
    declared: PlantConfig | None = None,
    valve_type: ValveType | None = None,
) -> dict[str, Any]:
    """The description an integrator writes for ``config`` (module docstring).

    Parameters
    ----------
    config : PlantConfig
        The plant (the truth).
    rng : Generator or int
        Which characterised instances the tables come from, and (without ``declared``)
        the dead-volume error of the description.
    mismatch : Mismatch
        The tolerances stated.
    declared : PlantConfig, optional
        The declared geometry (dead volumes); by default ``config``'s dead volumes off by
        a uniform ±``dead_volume_tolerance_rel`` each.
    valve_type : ValveType, optional
        The valve type; by default the type of ``config``'s valves (``nominal()``), with
        the default spreads.
    """
    g = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    vt = valve_type or ValveType(nominal=config.valve_p.nominal())
    tol = mismatch.dead_volume_tolerance_rel
    if declared is None:
        cyl = config.cylinder
        declared = config.with_changes(
            cylinder__dead_volume_p_m3=cyl.dead_volume_p_m3 * (1.0 + float(g.uniform(-tol, tol))),
            cylinder__dead_volume_n_m3=cyl.dead_volume_n_m3 * (1.0 + float(g.uniform(-tol, tol))),
        )
    declared = declared.with_changes(gas__supply_temperature_k=mismatch.declared_temperature_k)
    desc = describe(config, nominal=declared)
    pool = max(2, mismatch.table_pool)
    i_p, i_n = (int(i) for i in g.choice(pool, size=2, replace=False))
    for side, idx in (("p", i_p), ("n", i_n)):
        desc["valves"][side]["table"] = _pooled_table(
            vt,
            idx,
            declared.supply_pressure_pa,
            declared.exhaust_pressure_pa,
            mismatch.declared_temperature_k,
            mismatch.characterisation_noise_rel,
            mismatch.characterisation_repeats,
        )
        desc["valves"][side]["flow_uncertainty_rel"] = vt.declared_flow_uncertainty_rel
        desc["valves"][side]["flow_uncertainty_kg_s"] = vt.declared_flow_uncertainty_kg_s
        desc["valves"][side]["flow_uncertainty_small_rel"] = (
            vt.declared_flow_uncertainty_small_rel
        )
        desc["valves"][side]["null_flow_uncertainty_kg_s"] = (
            vt.declared_null_flow_uncertainty_kg_s
        )
    desc["cylinder"]["dead_volume_uncertainty_rel"] = tol / _SQRT3
    desc["cylinder"]["bore_m"] = config.cylinder.bore_m
    desc["cylinder"]["rod_m"] = config.cylinder.rod_m
    desc["pressure_sensors"] = {
        "span_uncertainty_rel": mismatch.sensor_span_rel / _SQRT3,
        "offset_uncertainty_pa": mismatch.sensor_offset_pa / _SQRT3,
        "drift_uncertainty_pa_s": mismatch.sensor_drift_pa_s / _SQRT3,
    }
    return desc


def draw_plant(
    family: str | CylinderFamily,
    rng: np.random.Generator | int,
    mismatch: Mismatch = DEFAULT_MISMATCH,
    *,
    leaks: LeakConfig | None = None,
    **changes: Any,
) -> MismatchedPlant:
    """A plant of ``family`` drawn with ``mismatch``, and its datasheet description.

    Parameters
    ----------
    family : str or CylinderFamily
        A key of :data:`FAMILIES`, or a family.
    rng : Generator or int
        The draw (seeded).
    mismatch : Mismatch
        The spreads.
    leaks : LeakConfig, optional
        Leaks of the plant (none by default).
    **changes
        :meth:`PlantConfig.with_changes` applied to the drawn plant last (sensor kind,
        offsets, ...).
    """
    fam = FAMILIES[family] if isinstance(family, str) else family
    g = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)
    u = g.uniform
    nominal = fam.config()
    tol = mismatch.dead_volume_tolerance_rel
    e_p, e_n = float(u(-tol, tol)), float(u(-tol, tol))
    wall = float(u(*mismatch.wall_temperature_k))
    supply = float(u(*mismatch.supply_temperature_k))
    lo, hi = mismatch.heat_transfer_w_m2k
    htc = float(math.exp(u(math.log(lo), math.log(hi))))
    vt = fam.valve_type
    cfg = nominal.with_changes(
        cylinder__dead_volume_p_m3=fam.dead_volume_p_m3 * (1.0 + e_p),
        cylinder__dead_volume_n_m3=fam.dead_volume_n_m3 * (1.0 + e_n),
        gas__supply_temperature_k=supply,
        gas__wall_temperature_k=wall,
        gas__initial_temperature_k=wall + float(u(-mismatch.gas_start_k, mismatch.gas_start_k)),
        gas__heat_transfer_w_m2k=htc,
        sensors__pressure_noise_sigma_pa=float(u(*mismatch.noise_pa)),
        sensors__offset_p_pa=float(u(-mismatch.sensor_offset_pa, mismatch.sensor_offset_pa)),
        sensors__offset_n_pa=float(u(-mismatch.sensor_offset_pa, mismatch.sensor_offset_pa)),
        sensors__span_error_p=float(u(-mismatch.sensor_span_rel, mismatch.sensor_span_rel)),
        sensors__span_error_n=float(u(-mismatch.sensor_span_rel, mismatch.sensor_span_rel)),
        sensors__offset_drift_p_pa_s=float(
            u(-mismatch.sensor_drift_pa_s, mismatch.sensor_drift_pa_s)
        ),
        sensors__offset_drift_n_pa_s=float(
            u(-mismatch.sensor_drift_pa_s, mismatch.sensor_drift_pa_s)
        ),
    )
    cfg = dataclasses.replace(
        cfg,
        valve_p=vt.instance(g),
        valve_n=vt.instance(g),
        leaks=leaks if leaks is not None else LeakConfig(),
    )
    if changes:
        cfg = cfg.with_changes(**changes)
    desc = datasheet_description(cfg, g, mismatch, declared=nominal.with_changes(
        sensors=cfg.sensors, aid=cfg.aid, sample_rate_hz=cfg.sample_rate_hz,
    ), valve_type=vt)  # fmt: skip
    truth = {
        "dead_volume_p_err_rel": e_p,
        "dead_volume_n_err_rel": e_n,
        "heat_transfer_w_m2k": htc,
        "supply_temperature_k": supply,
        "wall_temperature_k": wall,
        "valve_p_gain": cfg.valve_p.gain_error,
        "valve_n_gain": cfg.valve_n.gain_error,
        "valve_p_null_v": cfg.valve_p.null_offset_v,
        "valve_n_null_v": cfg.valve_n.null_offset_v,
    }
    return MismatchedPlant(fam.name, cfg, desc, truth)
