"""Servovalve model of the simulated plant: ISO 6358 edges and spool dynamics.

Edge flow (ISO 6358, Sanville's form, with a laminar branch; SCENARIO.md and
domain research §2.2). With ``r = p_down/p_up``, ``x = (r − b)/(1 − b)`` and the
reference conditions ρ0 = 1.185 kg/m³, T0 = 293.15 K (ISO 8778, ANR)::

    choked     r ≤ b:          q_m = C·ρ0·p_up·√(T0/T_up)
    subsonic   b < r < b_lam:  q_m = C·ρ0·p_up·√(T0/T_up)·√(1 − x²)
    laminar    r ≥ b_lam:      q_m = C·ρ0·√(T0/T_up)·K_lam·(p_up − p_down),
                               K_lam = √(1 − x_lam²)/(1 − b_lam),  x_lam = (b_lam − b)/(1 − b)

The branches join continuously at r = b and r = b_lam; the laminar branch keeps
dq_m/dΔp finite at Δp → 0. Units: p in Pa abs, T in K, C in m³/(s·Pa), q_m in kg/s.

The valve (one per chamber) has two such edges, supply → chamber and
chamber → exhaust, with conductances set by the spool position (see
:class:`plant_adapter.sim.config.ValveConfig`). The spool is a second-order
system integrated exactly for a command held over a step (:func:`spool_transition`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ._ops import SCALAR, VECTOR, Cond, FloatArray, Ops, X
from .config import LeakConfig, ValveConfig

__all__ = [
    "RHO0_ANR",
    "T0_ANR",
    "l_min_anr_to_kg_s",
    "kg_s_to_l_min_anr",
    "iso6358_mass_flow",
    "bidirectional_mass_flow",
    "edge_flow_into",
    "spool_transition",
    "blocked_port_leakage",
    "ValvePhysics",
    "LeakPhysics",
]

RHO0_ANR = 1.185
"""Air density at the ANR reference atmosphere (ISO 8778), kg/m³."""
T0_ANR = 293.15
"""ANR reference temperature, K."""


def l_min_anr_to_kg_s(q_l_min: float) -> float:
    """Volume flow in l/min (ANR) → mass flow in kg/s: ``q·1e-3/60·ρ0``."""
    return q_l_min * 1e-3 / 60.0 * RHO0_ANR


def kg_s_to_l_min_anr(q_kg_s: float) -> float:
    """Mass flow in kg/s → volume flow in l/min (ANR)."""
    return q_kg_s / RHO0_ANR * 60.0 * 1e3


def _laminar_constants(b: float, b_lam: float) -> tuple[float, float]:
    """``(x_lam, K_lam)`` of the laminar branch for critical ratio b and laminar ratio b_lam."""
    x_lam = (b_lam - b) / (1.0 - b)
    return x_lam, math.sqrt(1.0 - x_lam * x_lam) / (1.0 - b_lam)


def _iso_g(
    xp: Ops[X], p_up: X, p_dn: X, b: float, b_lam: float, x_lam: float, k_lam: float
) -> tuple[X, X, X]:
    """Pressure part g of the ISO 6358 flow, ``q_m = C·ρ0·√(T0/T_up)·g``, and its partials.

    Requires ``0 < p_dn ≤ p_up``. Returns ``(g, ∂g/∂p_up, ∂g/∂p_dn)`` (Pa, 1, 1).
    In the choked region x is clipped to 0, so the subsonic expression already
    gives ``g = p_up`` there, with ``∂g/∂p_up = 1`` and ``∂g/∂p_dn = 0``. x is
    clipped to x_lam from above so that no division by zero occurs in the
    (unselected) subsonic expressions of the laminar region.
    """
    r = p_dn / p_up
    x = xp.clip((r - b) / (1.0 - b), 0.0, x_lam)
    root = xp.sqrt(1.0 - x * x)
    k = x / ((1.0 - b) * root)
    laminar: Cond = r >= b_lam
    g = xp.where(laminar, k_lam * (p_up - p_dn), p_up * root)
    dg_dup = xp.where(laminar, k_lam, root + k * r)
    dg_ddn = xp.where(laminar, -k_lam, -k)
    return g, dg_dup, dg_ddn


def iso6358_mass_flow(
    p_up: ArrayLike,
    p_down: ArrayLike,
    T_up: ArrayLike,
    C: ArrayLike,
    b: float,
    b_lam: float = 0.99,
    rho0: float = RHO0_ANR,
    T0: float = T0_ANR,
) -> FloatArray:
    """Forward ISO 6358 mass flow through a restriction, vectorised (broadcasting).

    Parameters
    ----------
    p_up, p_down : array_like, Pa abs
        Upstream and downstream pressures; where ``p_down ≥ p_up`` the flow is 0
        (use :func:`bidirectional_mass_flow` for either direction).
    T_up : array_like, K
        Upstream stagnation temperature.
    C : array_like, m³/(s·Pa)
        Sonic conductance.
    b : float
        Critical pressure ratio.
    b_lam : float
        Laminar transition ratio, b < b_lam < 1.
    rho0, T0 : float
        Reference density (kg/m³) and temperature (K).

    Returns
    -------
    NDArray[np.float64], kg/s
        ``q_m ≥ 0`` from the module docstring's three branches.
    """
    if not 0.0 <= b < b_lam < 1.0:
        raise ValueError("need 0 <= b < b_lam < 1")
    pu = np.asarray(p_up, dtype=np.float64)
    pd = np.minimum(np.asarray(p_down, dtype=np.float64), pu)
    pu, pd = np.broadcast_arrays(pu, pd)
    x_lam, k_lam = _laminar_constants(b, b_lam)
    g, _, _ = _iso_g(VECTOR, pu.astype(np.float64), pd.astype(np.float64), b, b_lam, x_lam, k_lam)
    t = np.asarray(T_up, dtype=np.float64)
    c = np.asarray(C, dtype=np.float64)
    out: FloatArray = c * rho0 * np.sqrt(T0 / t) * g
    return out


def bidirectional_mass_flow(
    p_a: ArrayLike,
    T_a: ArrayLike,
    p_b: ArrayLike,
    T_b: ArrayLike,
    C: ArrayLike,
    b: float,
    b_lam: float = 0.99,
    rho0: float = RHO0_ANR,
    T0: float = T0_ANR,
) -> FloatArray:
    """Signed ISO 6358 mass flow from side a to side b, vectorised.

    The higher pressure is upstream and its temperature is the upstream one:
    ``q = +f(p_a, p_b, T_a)`` when ``p_a ≥ p_b``, else ``−f(p_b, p_a, T_b)``
    (kg/s, positive from a to b).
    """
    pa = np.asarray(p_a, dtype=np.float64)
    pb = np.asarray(p_b, dtype=np.float64)
    fwd = pa >= pb
    up = np.where(fwd, pa, pb)
    dn = np.where(fwd, pb, pa)
    t_up = np.where(fwd, np.asarray(T_a, dtype=np.float64), np.asarray(T_b, dtype=np.float64))
    q = iso6358_mass_flow(up, dn, t_up, C, b, b_lam, rho0, T0)
    out: FloatArray = np.where(fwd, q, -q)
    return out


def edge_flow_into(
    xp: Ops[X],
    p_r: X | float,
    t_r: X | float,
    p_c: X,
    t_c: X,
    c: X,
    b: float,
    b_lam: float,
    x_lam: float,
    k_lam: float,
    rho0_sqrt_t0: float,
) -> tuple[X, X, X]:
    """Flow into a chamber through one edge from a reservoir, with its chamber-pressure slope.

    Parameters
    ----------
    xp : Ops
        Arithmetic back end.
    p_r, t_r : Pa, K
        Reservoir (supply or exhaust) pressure and temperature.
    p_c, t_c : Pa, K
        Chamber pressure and temperature.
    c : m³/(s·Pa)
        Edge sonic conductance.
    b, b_lam, x_lam, k_lam : float
        ISO 6358 constants (see :func:`_iso_g`).
    rho0_sqrt_t0 : float
        ``ρ0·√T0``.

    Returns
    -------
    q : kg/s
        Mass flow into the chamber (negative out of it).
    dq_dpc : kg/(s·Pa)
        ``∂q/∂p_c ≤ 0`` at fixed temperatures (used by the semi-implicit step).
    t_flow : K
        Temperature of the gas crossing the edge (upstream side): the
        reservoir's for inflow, the chamber's for outflow.
    """
    fwd: Cond = p_r >= p_c
    up = xp.where(fwd, p_r, p_c)
    dn = xp.where(fwd, p_c, p_r)
    t_up = xp.where(fwd, t_r, t_c)
    g, dg_dup, dg_ddn = _iso_g(xp, up, dn, b, b_lam, x_lam, k_lam)
    scale = c * rho0_sqrt_t0 / xp.sqrt(t_up)
    q = xp.where(fwd, scale * g, -scale * g)
    dq = xp.where(fwd, scale * dg_ddn, -scale * dg_dup)
    return q, dq, t_up


def spool_transition(
    frequency_hz: float, damping: float, h: float
) -> tuple[float, float, float, float, float, float]:
    """Exact discretisation of the spool over a step h with the command held.

    The spool obeys ``s̈ = ω²(s_cmd − s) − 2ζω·ṡ``. Over a step with constant
    ``s_cmd``::

        s⁺ = φ11·s + φ12·ṡ + γ1·s_cmd
        ṡ⁺ = φ21·s + φ22·ṡ + γ2·s_cmd

    with, for σ = ζω and E = exp(−σh), β = ω√|1 − ζ²|::

        ζ < 1:  c = cos βh, σ_n = sin(βh)/β
        ζ = 1:  c = 1,      σ_n = h
        ζ > 1:  c = cosh βh, σ_n = sinh(βh)/β
        φ11 = E(c + σ·σ_n), φ12 = E·σ_n, φ21 = −E·ω²·σ_n, φ22 = E(c − σ·σ_n),
        γ1 = 1 − φ11,  γ2 = −φ21

    Returns ``(φ11, φ12, φ21, φ22, γ1, γ2)``; exact for any h, so the spool is
    stable whatever the substep.
    """
    if frequency_hz <= 0 or damping <= 0 or h < 0:
        raise ValueError("need frequency_hz > 0, damping > 0, h >= 0")
    w = 2.0 * math.pi * frequency_hz
    sigma = damping * w
    e = math.exp(-sigma * h)
    disc = 1.0 - damping * damping
    if abs(disc) < 1e-12:
        c, sn = 1.0, h
    elif disc > 0:
        beta = w * math.sqrt(disc)
        c, sn = math.cos(beta * h), math.sin(beta * h) / beta
    else:
        beta = w * math.sqrt(-disc)
        c, sn = math.cosh(beta * h), math.sinh(beta * h) / beta
    f11 = e * (c + sigma * sn)
    f12 = e * sn
    f21 = -e * w * w * sn
    f22 = e * (c - sigma * sn)
    return f11, f12, f21, f22, 1.0 - f11, -f21


def blocked_port_leakage(
    conductance: float,
    supply_pressure_pa: float,
    exhaust_pressure_pa: float,
    b: float,
    b_lam: float,
    temperature_k: float = T0_ANR,
) -> tuple[float, float]:
    """Steady leakage through two equal edges in series (chamber port blocked).

    Solves ``q(p_s → p*) = q(p* → p_e)`` for the intermediate pressure ``p*`` by
    bisection, isothermal at ``temperature_k``.

    Returns
    -------
    (p_star, q) : (Pa abs, kg/s)
    """
    x_lam, k_lam = _laminar_constants(b, b_lam)
    k = RHO0_ANR * math.sqrt(T0_ANR / temperature_k)

    def net(p: float) -> float:
        g_in, _, _ = _iso_g(SCALAR, supply_pressure_pa, p, b, b_lam, x_lam, k_lam)
        g_out, _, _ = _iso_g(SCALAR, p, exhaust_pressure_pa, b, b_lam, x_lam, k_lam)
        return g_in - g_out

    lo, hi = exhaust_pressure_pa, supply_pressure_pa
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if net(mid) > 0.0:
            lo = mid
        else:
            hi = mid
        if hi - lo < 1e-9 * supply_pressure_pa:
            break
    p_star = 0.5 * (lo + hi)
    g, _, _ = _iso_g(SCALAR, p_star, exhaust_pressure_pa, b, b_lam, x_lam, k_lam)
    return p_star, conductance * k * g


@dataclass(frozen=True)
class ValvePhysics:
    """Run-time constants of one simulated valve's physics, derived from a :class:`ValveConfig`.

    The plant's forward model (edges, underlap, spool); not the service's inverse
    map from its measured table (:class:`service.core.valve_model.ValveModel`).

    Attributes
    ----------
    config : ValveConfig
    underlap : float
        δ, in units of the normalised spool stroke, from the centre leakage.
    k_supply, k_exhaust : float, m³/(s·Pa)
        Edge conductance per unit of opening, ``C·gain/(1 + δ)``.
    x_lam, k_lam : float
        Laminar-branch constants.
    b, b_lam : float
        Critical and laminar pressure ratios.
    rho0_sqrt_t0 : float
        ``ρ0·√T0`` of the ANR reference.
    """

    config: ValveConfig
    underlap: float
    k_supply: float
    k_exhaust: float
    x_lam: float
    k_lam: float
    b: float
    b_lam: float
    rho0_sqrt_t0: float = RHO0_ANR * math.sqrt(T0_ANR)

    @classmethod
    def from_config(cls, config: ValveConfig) -> ValvePhysics:
        """Build the model; δ solves the blocked-port leakage of the nominal valve.

        With both edges at conductance ``c_l = C·δ/(1+δ)`` the blocked-port
        leakage is linear in ``c_l``, so ``c_l = q_spec/q(c = 1)`` and
        ``δ = (c_l/C)/(1 − c_l/C)``.
        """
        b, b_lam = config.critical_ratio_b, config.laminar_ratio
        x_lam, k_lam = _laminar_constants(b, b_lam)
        q_spec = l_min_anr_to_kg_s(config.centre_leakage_l_min_anr)
        if q_spec > 0:
            _, q_unit = blocked_port_leakage(
                1.0,
                config.leakage_reference_supply_pa,
                config.leakage_reference_exhaust_pa,
                b,
                b_lam,
            )
            frac = q_spec / q_unit / config.sonic_conductance_m3_s_pa
            if not frac < 0.5:
                raise ValueError("centre leakage too large for this valve's conductance")
            delta = frac / (1.0 - frac)
        else:
            delta = 0.0
        c = config.sonic_conductance_m3_s_pa
        return cls(
            config=config,
            underlap=delta,
            k_supply=c * config.supply_gain / (1.0 + delta),
            k_exhaust=c * config.exhaust_gain / (1.0 + delta),
            x_lam=x_lam,
            k_lam=k_lam,
            b=b,
            b_lam=b_lam,
        )

    def command_to_spool(self, u_v: ArrayLike) -> FloatArray:
        """Spool set point s* (normalised, ≈ [−1, 1]) of a command (V), after clamping, before
        the hysteresis (:meth:`play`): the command normalised about this instance's null
        ``u_neutral + null_offset_v``, with the flow gain near neutral changed by κ
        (:class:`~plant_adapter.sim.config.ValveConfig`)::

            x = (u − u₀)/(u_max − u_neutral)  (u ≥ u₀),   (u − u₀)/(u_neutral − u_min)  (u < u₀)
            s* = x + κ·b·tanh(x/b)
        """
        cfg = self.config
        u = np.clip(np.asarray(u_v, dtype=np.float64), cfg.u_min_v, cfg.u_max_v)
        u0 = cfg.u_neutral_v + cfg.null_offset_v if cfg.null_offset_v else cfg.u_neutral_v
        out: FloatArray = np.where(
            u >= u0,
            (u - u0) / (cfg.u_max_v - cfg.u_neutral_v),
            (u - u0) / (cfg.u_neutral_v - cfg.u_min_v),
        )
        kappa = cfg.neutral_gain_error
        if kappa:
            b = cfg.neutral_band_v / (cfg.u_max_v - cfg.u_neutral_v)
            out = out + kappa * b * np.tanh(out / b)
        return out

    def command_to_spool_scalar(self, u_v: float) -> float:
        """:meth:`command_to_spool` for one float command (no NumPy overhead)."""
        cfg = self.config
        u = min(max(u_v, cfg.u_min_v), cfg.u_max_v)
        u0 = cfg.u_neutral_v + cfg.null_offset_v if cfg.null_offset_v else cfg.u_neutral_v
        if u >= u0:
            x = (u - u0) / (cfg.u_max_v - cfg.u_neutral_v)
        else:
            x = (u - u0) / (cfg.u_neutral_v - cfg.u_min_v)
        kappa = cfg.neutral_gain_error
        if kappa:
            b = cfg.neutral_band_v / (cfg.u_max_v - cfg.u_neutral_v)
            x = x + kappa * b * math.tanh(x / b)
        return x

    @property
    def play_half_width(self) -> float:
        """Half the hysteresis band in normalised spool units (0: no hysteresis)."""
        cfg = self.config
        return 0.5 * cfg.hysteresis_v / (cfg.u_max_v - cfg.u_neutral_v)

    def play(self, target: X, previous: X) -> X:
        """The spool set point after the hysteresis (a play operator): ``previous`` moved
        only as far as needed to lie within ``play_half_width`` of ``target``."""
        w = self.play_half_width
        if w == 0.0:
            return target
        if isinstance(target, float) and isinstance(previous, float):
            return min(max(previous, target - w), target + w)
        out: X = np.minimum(np.maximum(previous, target - w), target + w)
        return out

    def conductances(self, xp: Ops[X], s: X) -> tuple[X, X]:
        """Edge conductances ``(C_supply, C_exhaust)`` (m³/(s·Pa)) at spool position s."""
        d = self.underlap
        return (
            self.k_supply * xp.clip(s + d, 0.0, 1.0 + d),
            self.k_exhaust * xp.clip(d - s, 0.0, 1.0 + d),
        )

    def flows_into(
        self,
        xp: Ops[X],
        s: X,
        p_c: X,
        t_c: X,
        supply_pressure_pa: float,
        supply_temperature_k: float,
        exhaust_pressure_pa: float,
        exhaust_temperature_k: float,
    ) -> tuple[X, X, X, X, X, X]:
        """Both edges' flows into the chamber: ``(q_s, dq_s, T_s, q_e, dq_e, T_e)``.

        See :func:`edge_flow_into` for each triple (kg/s, kg/(s·Pa), K).
        """
        d = self.underlap
        c_s = self.k_supply * xp.clip(s + d, 0.0, 1.0 + d)
        c_e = self.k_exhaust * xp.clip(d - s, 0.0, 1.0 + d)
        b, bl, xl, kl, k0 = self.b, self.b_lam, self.x_lam, self.k_lam, self.rho0_sqrt_t0
        # A closed edge carries no flow: skip it (the result would be exactly 0 anyway).
        if xp.all_zero(c_s):
            q_s, dq_s, t_s = c_s, c_s, t_c
        else:
            q_s, dq_s, t_s = edge_flow_into(
                xp, supply_pressure_pa, supply_temperature_k, p_c, t_c, c_s, b, bl, xl, kl, k0
            )
        if xp.all_zero(c_e):
            q_e, dq_e, t_e = c_e, c_e, t_c
        else:
            q_e, dq_e, t_e = edge_flow_into(
                xp, exhaust_pressure_pa, exhaust_temperature_k, p_c, t_c, c_e, b, bl, xl, kl, k0
            )
        return q_s, dq_s, t_s, q_e, dq_e, t_e

    def steady_flow_into(
        self,
        u_v: ArrayLike,
        p_chamber_pa: ArrayLike,
        supply_pressure_pa: float,
        exhaust_pressure_pa: float,
        supply_temperature_k: float,
        chamber_temperature_k: float | None = None,
        exhaust_temperature_k: float | None = None,
    ) -> FloatArray:
        """Steady-state flow into the chamber (kg/s) with the spool settled at the command.

        ``u_v`` and ``p_chamber_pa`` broadcast. The chamber gas (outflow) is at
        ``chamber_temperature_k`` (default: the supply temperature), air drawn
        back from the exhaust at ``exhaust_temperature_k`` (default: the supply
        temperature).
        """
        s = self.command_to_spool(u_v)
        p = np.asarray(p_chamber_pa, dtype=np.float64)
        s, p = np.broadcast_arrays(s, p)
        s = s.astype(np.float64)
        p = p.astype(np.float64)
        tc = supply_temperature_k if chamber_temperature_k is None else chamber_temperature_k
        te = supply_temperature_k if exhaust_temperature_k is None else exhaust_temperature_k
        q_s, _, _, q_e, _, _ = self.flows_into(
            VECTOR,
            s,
            p,
            np.full_like(p, tc),
            supply_pressure_pa,
            supply_temperature_k,
            exhaust_pressure_pa,
            te,
        )
        out: FloatArray = q_s + q_e
        return out


@dataclass(frozen=True)
class LeakPhysics:
    """Run-time constants of the plant's leaks (:class:`~plant_adapter.sim.config.LeakConfig`).

    Attributes
    ----------
    c_fit_p, c_fit_n : float, m³/(s·Pa)
        ISO 6358 sonic conductance of each chamber's fitting leak to the atmosphere.
    g_rod_p, g_rod_n : float, kg/(s·Pa)
        Laminar conductance of each rod seal to the atmosphere.
    g_piston : float, kg/(s·Pa)
        Laminar conductance of the piston seal between the chambers.
    b, b_lam, x_lam, k_lam : float
        ISO 6358 constants of the fitting orifices.
    """

    c_fit_p: float
    c_fit_n: float
    g_rod_p: float
    g_rod_n: float
    g_piston: float
    b: float
    b_lam: float
    x_lam: float
    k_lam: float
    rho0_sqrt_t0: float = RHO0_ANR * math.sqrt(T0_ANR)

    @classmethod
    def from_config(
        cls, leaks: LeakConfig, exhaust_pressure_pa: float, wall_t: float
    ) -> LeakPhysics:
        """Size each leak so that it passes its stated flow at the stated condition.

        A fitting passes ``q = C·ρ0·√(T0/T_w)·g(p_ref, p_atm)`` (ISO 6358, module
        docstring), so ``C = q_ref/(ρ0·√(T0/T_w)·g)``; a laminar seal ``q = G·Δp``, so
        ``G = q_ref/Δp_ref``.
        """
        b, b_lam = leaks.fitting_critical_ratio_b, 0.99
        x_lam, k_lam = _laminar_constants(b, b_lam)
        p_ref = leaks.reference_pressure_pa
        if not p_ref > exhaust_pressure_pa:
            raise ValueError("leaks.reference_pressure_pa must exceed the exhaust pressure")
        g, _, _ = _iso_g(SCALAR, p_ref, exhaust_pressure_pa, b, b_lam, x_lam, k_lam)
        per_c = RHO0_ANR * math.sqrt(T0_ANR / wall_t) * g  # kg/s per unit conductance
        dp = p_ref - exhaust_pressure_pa
        return cls(
            c_fit_p=l_min_anr_to_kg_s(leaks.fitting_p_l_min) / per_c,
            c_fit_n=l_min_anr_to_kg_s(leaks.fitting_n_l_min) / per_c,
            g_rod_p=l_min_anr_to_kg_s(leaks.rod_p_l_min) / dp,
            g_rod_n=l_min_anr_to_kg_s(leaks.rod_n_l_min) / dp,
            g_piston=l_min_anr_to_kg_s(leaks.piston_l_min) / leaks.piston_reference_dp_pa,
            b=b,
            b_lam=b_lam,
            x_lam=x_lam,
            k_lam=k_lam,
        )

    @property
    def any(self) -> bool:
        """At least one leak is open."""
        return (
            self.c_fit_p > 0.0
            or self.c_fit_n > 0.0
            or self.g_rod_p > 0.0
            or self.g_rod_n > 0.0
            or self.g_piston > 0.0
        )

    def chamber_flows(
        self,
        xp: Ops[X],
        p_c: X,
        t_c: X,
        p_o: X,
        t_o: X,
        c_fit: float,
        g_rod: float,
        p_atm: float,
        t_atm: float,
    ) -> tuple[X, X, X, X]:
        """Leak flows into one chamber (pressure ``p_c``, temperature ``t_c``; the other
        chamber at ``p_o``, ``t_o``): ``(Q, ∂Q/∂p_c, H, ∂H/∂p_c)``, kg/s, kg/(s·Pa),
        K·kg/s, K·kg/(s·Pa), with ``H = Σ T_flow·q`` over the leaks.

        ``T_flow`` is the upstream temperature: the chamber's for outflow, the wall's for
        air drawn in from the atmosphere, the other chamber's across the piston seal.
        The other chamber's pressure is held over the substep (explicit coupling).
        """
        zero = 0.0 * p_c
        q, dq, hh, dh = zero, zero, zero, zero
        if c_fit > 0.0:
            qf, dqf, tf = edge_flow_into(
                xp, p_atm, t_atm, p_c, t_c, c_fit + zero, self.b, self.b_lam, self.x_lam,
                self.k_lam, self.rho0_sqrt_t0,
            )  # fmt: skip
            q, dq, hh, dh = q + qf, dq + dqf, hh + tf * qf, dh + tf * dqf
        if g_rod > 0.0:
            qr = g_rod * (p_atm - p_c)
            tr = xp.where(qr > 0.0, t_atm + zero, t_c)
            q, dq, hh, dh = q + qr, dq - g_rod, hh + tr * qr, dh - tr * g_rod
        if self.g_piston > 0.0:
            g = self.g_piston
            qs = g * (p_o - p_c)
            ts = xp.where(qs > 0.0, t_o, t_c)
            q, dq, hh, dh = q + qs, dq - g, hh + ts * qs, dh - ts * g
        return q, dq, hh, dh
