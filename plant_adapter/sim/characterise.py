"""Valve characterisation and the PROTOCOL.md actuator description of the simulated plant.

:func:`characterise_valve` measures a simulated valve as a flow bench would
(seed §2.3): the chamber port feeds a regulated reservoir held at pressure p and
at the supply temperature; the command steps from neutral to u; after the spool
has settled the mass flow is averaged over a window. The result is the
``table`` of the actuator description: ``qm_kg_s[i][j]`` is the mass flow into
the chamber (kg/s, negative out of it) at ``u_v[i]``, ``p_pa[j]``.

:func:`describe` writes the whole description. The valve tables come from the
*nominal* valves (gain errors removed): the table is what a characterisation of
the catalogue valve measured, and the plant's own valves may differ from it.
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ._ops import VECTOR, FloatArray
from .config import PlantConfig, ValveConfig
from .valve import ValvePhysics, spool_transition

__all__ = [
    "default_u_grid",
    "default_p_grid",
    "characterise_valve",
    "characterisation_run",
    "describe",
]


def default_u_grid(valve: ValveConfig) -> FloatArray:
    """Command axis: 0.01 V steps within ±0.2 V of neutral (the underlap, where the centre
    leakage and the opening edges meet), 0.05 V within ±1 V, 0.5 V outside (89 points).

    Generalised to any range: ``u_min … u_neutral − 1`` and
    ``u_neutral + 1 … u_max`` in at most 0.5 V steps, ``u_neutral ± 1`` in 0.05 V
    steps (the metering edges open there and the centre leakage lives there).
    """
    lo, mid, hi = valve.u_min_v, valve.u_neutral_v, valve.u_max_v
    a, b = max(lo, mid - 1.0), min(hi, mid + 1.0)
    c, d = max(lo, mid - 0.2), min(hi, mid + 0.2)
    parts = [
        np.linspace(lo, a, max(2, math.ceil((a - lo) / 0.5) + 1)) if a > lo else np.array([lo]),
        np.linspace(a, b, max(2, round((b - a) / 0.05) + 1)),
        np.linspace(c, d, max(2, round((d - c) / 0.01) + 1)),
        np.linspace(b, hi, max(2, math.ceil((hi - b) / 0.5) + 1)) if hi > b else np.array([hi]),
    ]
    u = np.unique(np.round(np.concatenate(parts), 12))
    return u.astype(np.float64)


def default_p_grid(
    exhaust_pressure_pa: float, supply_pressure_pa: float, n: int = 41
) -> FloatArray:
    """Pressure axis from exhaust to supply, both included, denser near both ends.

    Cosine (Chebyshev–Lobatto) spacing ``p_j = p_e + (p_s − p_e)·(1 − cos(πj/(n−1)))/2``:
    the flow changes fastest near the ends, where one edge's Δp vanishes.
    """
    j = np.arange(n, dtype=np.float64)
    frac = 0.5 * (1.0 - np.cos(np.pi * j / (n - 1)))
    p = exhaust_pressure_pa + (supply_pressure_pa - exhaust_pressure_pa) * frac
    p[0], p[-1] = exhaust_pressure_pa, supply_pressure_pa
    return p


def characterise_valve(
    valve_config: ValveConfig,
    supply_pressure_pa: float,
    exhaust_pressure_pa: float,
    supply_temperature_k: float,
    u_grid: Sequence[float] | FloatArray | None = None,
    p_grid: Sequence[float] | FloatArray | None = None,
    *,
    settle_s: float = 0.05,
    average_s: float = 0.02,
    dt_s: float = 1e-4,
) -> dict[str, Any]:
    """Measure a valve's steady flow map on a simulated flow bench.

    For every command u the spool starts at rest at neutral and the command
    steps to u; the spool dynamics (exact discretisation, step ``dt_s``) run for
    ``settle_s``, then the flow into the reservoir at each p is averaged over
    ``average_s``. The reservoir gas is at the supply temperature (outflow leaves
    at that temperature; any flow drawn back from the exhaust too).

    Parameters
    ----------
    valve_config : ValveConfig
        The valve measured, gain errors included (pass ``valve.nominal()`` for the
        catalogue valve).
    supply_pressure_pa, exhaust_pressure_pa : float, Pa abs
    supply_temperature_k : float, K
    u_grid : sequence of float, V, optional
        Strictly increasing commands; :func:`default_u_grid` by default.
    p_grid : sequence of float, Pa abs, optional
        Strictly increasing reservoir pressures; :func:`default_p_grid` by default.

    Returns
    -------
    dict
        ``{"u_v": [...], "p_pa": [...], "qm_kg_s": [[...], ...]}`` (JSON-ready),
        ``qm_kg_s[i][j]`` in kg/s into the chamber at ``u_v[i]``, ``p_pa[j]``.
    """
    u = default_u_grid(valve_config) if u_grid is None else np.asarray(u_grid, dtype=np.float64)
    p = (
        default_p_grid(exhaust_pressure_pa, supply_pressure_pa)
        if p_grid is None
        else np.asarray(p_grid, dtype=np.float64)
    )
    for name, axis in (("u_grid", u), ("p_grid", p)):
        if axis.ndim != 1 or axis.size < 2 or not np.all(np.diff(axis) > 0):
            raise ValueError(f"{name} must be strictly increasing with at least 2 points")
    if np.any(p <= 0):
        raise ValueError("p_grid must hold absolute pressures > 0")
    model = ValvePhysics.from_config(valve_config)
    f11, f12, f21, f22, g1, g2 = spool_transition(
        valve_config.spool_frequency_hz, valve_config.spool_damping, dt_s
    )
    s_cmd = model.command_to_spool(u)
    if model.play_half_width > 0.0:  # each step starts from neutral: hysteresis towards it
        s0 = model.command_to_spool(valve_config.u_neutral_v)
        s_cmd = model.play(s_cmd, np.full_like(s_cmd, float(s0)))
    s = np.zeros_like(s_cmd)
    w = np.zeros_like(s_cmd)
    n_settle = max(1, round(settle_s / dt_s))
    n_avg = max(1, round(average_s / dt_s))
    trajectory = np.empty((n_avg, u.size))
    for i in range(n_settle + n_avg):
        s, w = f11 * s + f12 * w + g1 * s_cmd, f21 * s + f22 * w + g2 * s_cmd
        if i >= n_settle:
            trajectory[i - n_settle] = s
    sg = np.broadcast_to(trajectory[:, :, None], (n_avg, u.size, p.size)).reshape(-1)
    pg = np.broadcast_to(p[None, None, :], (n_avg, u.size, p.size)).reshape(-1)
    sg = np.ascontiguousarray(sg, dtype=np.float64)
    pg = np.ascontiguousarray(pg, dtype=np.float64)
    q_s, _, _, q_e, _, _ = model.flows_into(
        VECTOR,
        sg,
        pg,
        np.full_like(pg, supply_temperature_k),
        supply_pressure_pa,
        supply_temperature_k,
        exhaust_pressure_pa,
        supply_temperature_k,
    )
    qm = (q_s + q_e).reshape(n_avg, u.size, p.size).mean(axis=0)
    return {"u_v": u.tolist(), "p_pa": p.tolist(), "qm_kg_s": qm.tolist()}


@functools.lru_cache(maxsize=64)
def _default_table(
    valve: ValveConfig, supply_pa: float, exhaust_pa: float, temperature_k: float
) -> dict[str, Any]:
    """:func:`characterise_valve` on the default grids, cached: a simulated bench measures
    the same valve the same way every time (0.2 s a table)."""
    return characterise_valve(valve, supply_pa, exhaust_pa, temperature_k)


def describe(
    config: PlantConfig,
    nominal: PlantConfig | None = None,
    *,
    polytropic_k: float = 1.2,
    u_grid: Sequence[float] | FloatArray | None = None,
    p_grid: Sequence[float] | FloatArray | None = None,
    own_valves: bool = False,
) -> dict[str, Any]:
    """The PROTOCOL.md actuator description (``plant/<aid>/info``) of a simulated plant.

    Parameters
    ----------
    config : PlantConfig
        The plant: its ``aid``, ``sample_rate_hz`` and position sensor (kind,
        resolution) are stated as they are.
    nominal : PlantConfig, optional
        What the description states about the physics (defaults to ``config``):
        cylinder geometry and dead volumes, ``static_friction_min_n``, gas
        constant and supply temperature, supply and exhaust pressures, and the
        valves, characterised without their gain errors. Pass a separate nominal
        configuration to make the plant's true values differ from the stated ones.
    polytropic_k : float
        The observer's polytropic index (seed eq. 1), not the plant's γ.
    u_grid, p_grid : optional
        Table axes (see :func:`characterise_valve`).
    own_valves : bool
        Characterise the plant's own valves, deviations included (a flow bench run on
        each of them), instead of their type.

    Returns
    -------
    dict
        JSON-ready description, accepted by
        ``service.core.params.actuator_from_description``.

    Notes
    -----
    Without ``nominal`` this is the **exact** description, the named case of a plant
    described by its own truth (the reference bench of SCENARIO.md): it says so in the
    optional quality fields of ``docs/protocol.md`` (no dead-volume uncertainty, the
    sensors' own errors) and states the bore and rod; it claims exact tables only when
    they are (``own_valves``, or valves that are their type), and otherwise leaves the
    valves' quality to the service's safe defaults.
    With a separate ``nominal`` it states nothing about its quality (the service's safe
    defaults apply). A plant described as an integrator would describe it is
    :func:`plant_adapter.sim.mismatch.datasheet_description`.
    """
    exact = nominal is None
    nom = config if nominal is None else nominal
    cyl, gas = nom.cylinder, nom.gas

    def valve(v: ValveConfig) -> dict[str, Any]:
        measured = v if own_valves else v.nominal()
        if u_grid is None and p_grid is None:  # the default grids: measured once per valve
            table = copy.deepcopy(
                _default_table(
                    measured,
                    nom.supply_pressure_pa,
                    nom.exhaust_pressure_pa,
                    gas.supply_temperature_k,
                )
            )
        else:
            table = characterise_valve(
                measured,
                nom.supply_pressure_pa,
                nom.exhaust_pressure_pa,
                gas.supply_temperature_k,
                u_grid,
                p_grid,
            )
        out = {
            "u_neutral_v": v.u_neutral_v,
            "u_min_v": v.u_min_v,
            "u_max_v": v.u_max_v,
            "table": table,
        }
        if exact and measured == v:
            out["flow_uncertainty_rel"] = 0.0
            out["flow_uncertainty_kg_s"] = 0.0
            out["null_flow_uncertainty_kg_s"] = 0.0
            out["flow_uncertainty_small_rel"] = 0.0
        return out

    desc: dict[str, Any] = {
        "protocol": 1,
        "aid": config.aid,
        "sample_rate_hz": config.sample_rate_hz,
        "cylinder": {
            "piston_area_m2": cyl.piston_area_m2,
            "half_stroke_m": cyl.half_stroke_m,
            "dead_volume_p_m3": cyl.dead_volume_p_m3,
            "dead_volume_n_m3": cyl.dead_volume_n_m3,
            "static_friction_min_n": nom.static_friction_min_n,
        },
        "gas": {
            "polytropic_k": polytropic_k,
            "r_j_per_kg_k": gas.r,
            "supply_temperature_k": gas.supply_temperature_k,
        },
        "supply_pressure_pa": nom.supply_pressure_pa,
        "exhaust_pressure_pa": nom.exhaust_pressure_pa,
        "valves": {"p": valve(nom.valve_p), "n": valve(nom.valve_n)},
        "position_sensor": {
            "kind": config.sensors.position_kind,
            "resolution_m": config.sensors.position_resolution_m,
        },
    }
    if exact:
        sc = config.sensors
        desc["cylinder"]["dead_volume_uncertainty_rel"] = 0.0
        desc["cylinder"]["bore_m"] = cyl.bore_m
        desc["cylinder"]["rod_m"] = cyl.rod_m
        desc["pressure_sensors"] = {
            "span_uncertainty_rel": max(abs(sc.span_error_p), abs(sc.span_error_n)),
            "offset_uncertainty_pa": max(abs(sc.offset_p_pa), abs(sc.offset_n_pa)),
            "drift_uncertainty_pa_s": max(abs(sc.offset_drift_p_pa_s), abs(sc.offset_drift_n_pa_s)),
        }
    return desc


def characterisation_run(
    valve_config: ValveConfig,
    supply_pressure_pa: float,
    exhaust_pressure_pa: float,
    supply_temperature_k: float,
    *,
    repeats: int = 3,
    flow_noise_rel: float = 0.005,
    flow_noise_abs_kg_s: float = 2e-6,
    seed: int = 0,
    u_grid: Sequence[float] | FloatArray | None = None,
    p_grid: Sequence[float] | FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Raw samples (u, p, q) of a characterisation run on the simulated flow bench.

    The valve as it is, gain errors included. Each grid cell is read ``repeats`` times
    by a flow meter with relative and absolute white noise (seeded).
    """
    tab = characterise_valve(
        valve_config,
        supply_pressure_pa,
        exhaust_pressure_pa,
        supply_temperature_k,
        u_grid,
        p_grid,
    )
    u = np.asarray(tab["u_v"])
    p = np.asarray(tab["p_pa"])
    q = np.asarray(tab["qm_kg_s"])
    rng = np.random.default_rng(seed)
    uu, pp = np.meshgrid(u, p, indexing="ij")
    reps = []
    for _ in range(repeats):
        noise = rng.normal(0.0, 1.0, q.shape) * (flow_noise_rel * np.abs(q) + flow_noise_abs_kg_s)
        reps.append((uu.ravel(), pp.ravel(), (q + noise).ravel()))
    return (
        np.concatenate([r[0] for r in reps]),
        np.concatenate([r[1] for r in reps]),
        np.concatenate([r[2] for r in reps]),
    )
