"""The simulated plant: cylinder, two servovalves, sensors; n independent runs at once.

Physics (SCENARIO.md; seed §2.2 and refs [11, 12]; domain research §2.2–2.5).
Per chamber i ∈ {P, N}, with the mass m_i and the pressure p_i as states and the
temperature derived from the ideal gas law, ``T_i = p_i·V_i/(m_i·r)``:

* mass conservation: ``dm/dt = Σ_edges q``, q > 0 into the chamber;
* energy conservation (ideal gas, kinetic energy neglected)::

      dp/dt = [γ·r·Σ_edges T_flow·q + (γ − 1)·Q̇ − γ·p·dV/dt] / V

  where ``T_flow`` is the supply (or ambient, for air drawn back from the
  exhaust) temperature for inflow and the chamber temperature for outflow, and
  ``Q̇ = h·A_wall(V)·(T_wall − T)`` is the convective wall heat flow;
* volumes ``V_P = S·half_stroke + dead_p + S·y``, ``V_N = S·half_stroke + dead_n − S·y``;
* mechanics: ``M·dv/dt = S(p_P − p_N) + F_ext − b·v − F_dry`` with Tustin dry
  friction and true stiction (seed eq. 6, Karnopp-style): a piston at rest stays
  exactly at rest while ``|ΣF| < F_s`` (ΣF = pneumatic + external force) and breaks
  away above; a sliding piston re-sticks when its velocity reaches or crosses
  zero with ``|ΣF| < F_s``; inelastic end stops at ±half_stroke;
* valves: ISO 6358 edges and second-order spools (:mod:`plant_adapter.sim.valve`).

Numerical scheme, per substep h (≤ ``integration_dt_s``):

1. mechanics, semi-implicit (symplectic) Euler with the pressures at the start of
   the step: v⁺ = v + h·a, y⁺ = y + h·v⁺, then stiction and end stops;
2. the piston-work term integrated exactly: ``p ← p·(V/V⁺)^γ`` (a sealed adiabatic
   chamber keeps p·V^γ to rounding);
3. flows and heat, linearly implicit Euler in p:
   ``Δp = h·f/(1 + h·λ)``, ``λ = −∂f/∂p ≥ 0`` from the analytic ISO 6358 slopes and
   the heat term; the mass step uses the same linearised flows,
   ``Δm = h·Σ(q + ∂q/∂p·Δp)``, so mass and energy stay consistent. This is
   L-stable for the stiff vented chamber (an open edge on a dead volume has a
   time constant of a few 0.1 ms). A limiter, inactive at the default substep,
   keeps very coarse substeps from overshooting the exhaust or supply pressure
   (:func:`_chamber_step`);
4. spools advanced with their exact discretisation for the held command.

One run (``n = 1``) is integrated with Python floats (NumPy call overhead would
dominate), several runs with NumPy arrays; both use the same code
(:mod:`plant_adapter.sim._ops`) and give the same trajectories.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from typing import Any, Generic, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._ops import SCALAR, VECTOR, Cond, FloatArray, Ops, X
from .config import PlantConfig, reference_bench
from .valve import LeakPhysics, ValvePhysics, spool_transition

__all__ = ["SimulatedPlant", "real_time_factor", "thermal_time_constant_s"]

_Z = tuple[float, float, float, float, float, float]


@dataclass
class _State(Generic[X]):
    """Integrated state of the runs (floats for one run, (n,) arrays otherwise)."""

    y: X
    v: X
    stuck: Cond
    m_p: X
    p_p: X
    m_n: X
    p_n: X
    s_p: X
    w_p: X
    s_n: X
    w_n: X


@dataclass
class _Inputs(Generic[X]):
    """Inputs held over an :meth:`SimulatedPlant.advance` call."""

    s_cmd_p: X
    s_cmd_n: X
    f_ext: X


@dataclass(frozen=True)
class _Consts:
    """Constants of the equations, unpacked once per advance."""

    area: float
    half_stroke: float
    v_p0: float
    v_n0: float
    mass: float
    viscous: float
    f_static: float
    f_coulomb: float
    v_stribeck: float
    r: float
    gamma: float
    gamma_r: float
    gamma_m1: float
    supply_p: float
    supply_t: float
    exhaust_p: float
    ambient_t: float
    wall_t: float
    ha0: float
    ha1: float
    valve_p: ValvePhysics
    valve_n: ValvePhysics
    leaks: LeakPhysics | None = None
    """The leaks' constants; None when the plant has none (the common case: no cost)."""

    @classmethod
    def from_config(cls, cfg: PlantConfig) -> _Consts:
        cyl, fr, gas = cfg.cylinder, cfg.friction, cfg.gas
        a0, a1 = cyl.wall_area_coefficients
        return cls(
            area=cyl.piston_area_m2,
            half_stroke=cyl.half_stroke_m,
            v_p0=cyl.v_p0,
            v_n0=cyl.v_n0,
            mass=cyl.moving_mass_kg,
            viscous=cyl.viscous_n_s_per_m,
            f_static=fr.static_n,
            f_coulomb=fr.coulomb_n,
            v_stribeck=fr.stribeck_m_s,
            r=gas.r,
            gamma=gas.gamma,
            gamma_r=gas.gamma * gas.r,
            gamma_m1=gas.gamma - 1.0,
            supply_p=cfg.supply_pressure_pa,
            supply_t=gas.supply_temperature_k,
            exhaust_p=cfg.exhaust_pressure_pa,
            ambient_t=gas.wall_temperature_k,
            wall_t=gas.wall_temperature_k,
            ha0=gas.heat_transfer_w_m2k * a0,
            ha1=gas.heat_transfer_w_m2k * a1,
            valve_p=ValvePhysics.from_config(cfg.valve_p),
            valve_n=ValvePhysics.from_config(cfg.valve_n),
            leaks=(
                LeakPhysics.from_config(cfg.leaks, cfg.exhaust_pressure_pa, gas.wall_temperature_k)
                if cfg.leaks.any
                else None
            ),
        )


def _chamber_step(
    xp: Ops[X],
    k: _Consts,
    vm: ValvePhysics,
    s: X,
    m: X,
    p: X,
    vol: X,
    h: float,
    leak: tuple[X, X, X, X] | None = None,
) -> tuple[X, X]:
    """Flows and heat over one substep for one chamber at fixed volume: new (m, p).

    Linearly implicit Euler in p::

        f  = [γr(T_s·q_s + T_e·q_e + H_l) + (γ−1)·h_w·A(V)·(T_w − T)]/V
        λ  = [(γ−1)·h_w·A·T/p − γr(T_s·∂q_s/∂p + T_e·∂q_e/∂p + ∂H_l/∂p)]/V   (∂T/∂p = T/p)
        Δp* = h·f/(1 + h·λ),   Δm* = h·(q_s + q_e + Q_l + (∂q_s/∂p + ∂q_e/∂p + ∂Q_l/∂p)·Δp*)

    ``leak = (Q_l, ∂Q_l/∂p, H_l, ∂H_l/∂p)`` are the leaks' mass flow into the chamber and
    its enthalpy weight ``Σ T_flow·q`` (:meth:`LeakPhysics.chamber_flows`), or None.

    which satisfies ``V·Δp*/(γ−1) = Σ c_p·T_flow·Δm*_edge + Q̇·h`` (energy) with the
    same linearised flows as the mass. Limiter, only active far beyond the
    default substep: flows cannot carry p past the exhaust pressure from above
    nor past the supply pressure from below, nor below p/2; the step is then
    shortened for this chamber, ``Δp = α·Δp*``, ``Δm = α·Δm*``, which keeps mass
    and energy consistent.
    """
    gr, gm1 = k.gamma_r, k.gamma_m1
    t = p * vol / (m * k.r)
    q_s, dq_s, t_s, q_e, dq_e, t_e = vm.flows_into(
        xp, s, p, t, k.supply_p, k.supply_t, k.exhaust_p, k.ambient_t
    )
    ha = k.ha0 + k.ha1 * vol
    if leak is None:
        f = (gr * (t_s * q_s + t_e * q_e) + gm1 * ha * (k.wall_t - t)) / vol
        lam = (gm1 * ha * t / p - gr * (t_s * dq_s + t_e * dq_e)) / vol
    else:
        q_l, dq_l, h_l, dh_l = leak
        f = (gr * (t_s * q_s + t_e * q_e + h_l) + gm1 * ha * (k.wall_t - t)) / vol
        lam = (gm1 * ha * t / p - gr * (t_s * dq_s + t_e * dq_e + dh_l)) / vol
        q_s = q_s + q_l  # the mass step below carries the leak with the valve's flows
        dq_s = dq_s + dq_l
    dp_lin = h * f / (1.0 + h * lam)
    lo = xp.where(p > k.exhaust_p, k.exhaust_p - p, -0.5 * p)
    hi = xp.where(p < k.supply_p, k.supply_p - p, math.inf)
    dp = xp.minimum(xp.maximum(dp_lin, lo), hi)
    zero: Cond = dp_lin == 0.0
    alpha = xp.where(zero, 1.0, dp / xp.where(zero, 1.0, dp_lin))
    m_new = m + (alpha * h) * (q_s + q_e + (dq_s + dq_e) * dp_lin)
    return m_new, p + dp


def _integrate(
    xp: Ops[X],
    k: _Consts,
    st: _State[X],
    inp: _Inputs[X],
    n_steps: int,
    h: float,
    zp: _Z,
    zn: _Z,
) -> None:
    """Advance ``st`` in place by ``n_steps`` substeps of ``h`` seconds (module docstring)."""
    y, v, stuck = st.y, st.v, st.stuck
    m_p, p_p, m_n, p_n = st.m_p, st.p_p, st.m_n, st.p_n
    s_p, w_p, s_n, w_n = st.s_p, st.w_p, st.s_n, st.w_n
    c_p, c_n, f_ext = inp.s_cmd_p, inp.s_cmd_n, inp.f_ext
    area, y_max, vp0, vn0 = k.area, k.half_stroke, k.v_p0, k.v_n0
    fs, fc = k.f_static, k.f_coulomb
    dfs = fs - fc
    inv_vs = 1.0 / k.v_stribeck
    bv = k.viscous
    h_m = h / k.mass
    gam = k.gamma
    vm_p, vm_n = k.valve_p, k.valve_n
    lk, pe, tw = k.leaks, k.exhaust_p, k.wall_t
    vol_p = vp0 + area * y
    vol_n = vn0 - area * y
    for _ in range(n_steps):
        # 1. mechanics with stiction and end stops
        f_app = area * (p_p - p_n) + f_ext
        abs_f = abs(f_app)
        breaks = stuck & (abs_f > fs)
        held = stuck & xp.logical_not(breaks)
        dirn = xp.where(v != 0.0, xp.sign(v), xp.sign(f_app))
        f_dry = dirn * (fc + dfs * xp.exp(-abs(v) * inv_vs))
        v_try = v + h_m * (f_app - bv * v - f_dry)
        crossed = (v_try * v <= 0.0) & xp.logical_not(stuck)
        stuck = held | (crossed & (abs_f < fs))
        v = xp.where(stuck, 0.0, v_try)
        y_try = y + h * v
        hit = (y_try > y_max) | (y_try < -y_max)
        y = xp.clip(y_try, -y_max, y_max)
        v = xp.where(hit, 0.0, v)
        stuck = stuck | hit
        # 2. piston work, exact for the adiabatic part
        vol_p_new = vp0 + area * y
        vol_n_new = vn0 - area * y
        p_p = p_p * (vol_p / vol_p_new) ** gam
        p_n = p_n * (vol_n / vol_n_new) ** gam
        vol_p, vol_n = vol_p_new, vol_n_new
        # 3. flows and heat, linearly implicit (the leaks with the other chamber's state
        #    at the start of the substep)
        if lk is None:
            m_p, p_p = _chamber_step(xp, k, vm_p, s_p, m_p, p_p, vol_p, h)
            m_n, p_n = _chamber_step(xp, k, vm_n, s_n, m_n, p_n, vol_n, h)
        else:
            t_p = p_p * vol_p / (m_p * k.r)
            t_n = p_n * vol_n / (m_n * k.r)
            l_p = lk.chamber_flows(xp, p_p, t_p, p_n, t_n, lk.c_fit_p, lk.g_rod_p, pe, tw)
            l_n = lk.chamber_flows(xp, p_n, t_n, p_p, t_p, lk.c_fit_n, lk.g_rod_n, pe, tw)
            m_p, p_p = _chamber_step(xp, k, vm_p, s_p, m_p, p_p, vol_p, h, l_p)
            m_n, p_n = _chamber_step(xp, k, vm_n, s_n, m_n, p_n, vol_n, h, l_n)
        # 4. spools, exact
        s_p, w_p = (
            zp[0] * s_p + zp[1] * w_p + zp[4] * c_p,
            zp[2] * s_p + zp[3] * w_p + zp[5] * c_p,
        )
        s_n, w_n = (
            zn[0] * s_n + zn[1] * w_n + zn[4] * c_n,
            zn[2] * s_n + zn[3] * w_n + zn[5] * c_n,
        )
    st.y, st.v, st.stuck = y, v, stuck
    st.m_p, st.p_p, st.m_n, st.p_n = m_p, p_p, m_n, p_n
    st.s_p, st.w_p, st.s_n, st.w_n = s_p, w_p, s_n, w_n


class SimulatedPlant:
    """n independent runs of the simulated bench (module docstring for the physics).

    Parameters
    ----------
    config : PlantConfig, optional
        Plant parameters; the reference bench by default.
    n : int
        Number of independent runs; every state is an array of shape (n,).
    y0 : float or array_like, m
        Initial piston position(s), within ±half_stroke. The piston starts at rest
        and stuck.
    seed : int, numpy.random.Generator or None
        Seed of the sensor noise generator.
    p_p0, p_n0 : float or array_like, Pa abs, optional
        Initial chamber pressures; exhaust pressure (vented) by default.
    temperature0_k : float or array_like, K, optional
        Initial gas temperature of both chambers; wall temperature by default.
    u_p0, u_n0 : float or array_like, V, optional
        Initial valve commands, with the spools settled there; neutral by
        default. Note that at neutral the centre leakage slowly fills a vented
        chamber (≈ 1.5 bar/s at mid-stroke); the plant's controller vents with a
        command below neutral.
    vectorised : bool, optional
        Force the NumPy back end (True) or the float back end (False, only for
        n = 1). Default: floats for n = 1, NumPy otherwise.

    Notes
    -----
    Properties return fresh arrays of shape (n,) (true states, SI units);
    ``t`` is the plant time in s.
    """

    def __init__(
        self,
        config: PlantConfig | None = None,
        n: int = 1,
        y0: ArrayLike = 0.0,
        seed: int | np.random.Generator | None = None,
        *,
        p_p0: ArrayLike | None = None,
        p_n0: ArrayLike | None = None,
        temperature0_k: ArrayLike | None = None,
        u_p0: ArrayLike | None = None,
        u_n0: ArrayLike | None = None,
        vectorised: bool | None = None,
    ) -> None:
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        self.config = config if config is not None else reference_bench()
        self.n = n
        self._vector = (n > 1) if vectorised is None else bool(vectorised)
        if n > 1 and not self._vector:
            raise ValueError("the float back end runs one run only (n = 1)")
        self._k = _Consts.from_config(self.config)
        self._rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        cfg = self.config
        k = self._k
        y = self._vec(y0, "y0")
        if np.any(np.abs(y) > k.half_stroke):
            raise ValueError("y0 must lie within ±half_stroke")
        pp = self._vec(cfg.exhaust_pressure_pa if p_p0 is None else p_p0, "p_p0")
        pn = self._vec(cfg.exhaust_pressure_pa if p_n0 is None else p_n0, "p_n0")
        if np.any(pp <= 0) or np.any(pn <= 0):
            raise ValueError("initial pressures must be > 0")
        if temperature0_k is None:
            t_init = cfg.gas.initial_temperature_k
            temperature0_k = cfg.gas.wall_temperature_k if t_init is None else t_init
        temp = self._vec(temperature0_k, "T0")
        if np.any(temp <= 0):
            raise ValueError("initial temperature must be > 0")
        vol_p = k.v_p0 + k.area * y
        vol_n = k.v_n0 - k.area * y
        m_p = pp * vol_p / (k.r * temp)
        m_n = pn * vol_n / (k.r * temp)
        self._u_p = self._vec(cfg.valve_p.u_neutral_v if u_p0 is None else u_p0, "u_p0")
        self._u_n = self._vec(cfg.valve_n.u_neutral_v if u_n0 is None else u_n0, "u_n0")
        self._clamps = np.zeros(n, dtype=np.int64)
        self._u_p, self._u_n = self._clamp(self._u_p, self._u_n)
        sp = k.valve_p.command_to_spool(self._u_p)
        sn = k.valve_n.command_to_spool(self._u_n)
        zeros = np.zeros(n)
        self._f_ext = np.full(n, cfg.external_force_n)
        self._t = 0.0
        self._z_cache: tuple[float, _Z, _Z] | None = None
        if self._vector:
            self._sv: _State[FloatArray] = _State(
                y=y,
                v=zeros.copy(),
                stuck=np.ones(n, dtype=bool),
                m_p=m_p,
                p_p=pp,
                m_n=m_n,
                p_n=pn,
                s_p=sp,
                w_p=zeros.copy(),
                s_n=sn,
                w_n=zeros.copy(),
            )
            self._iv: _Inputs[FloatArray] = _Inputs(sp.copy(), sn.copy(), self._f_ext.copy())
        else:
            self._ss: _State[float] = _State(
                y=float(y[0]),
                v=0.0,
                stuck=True,
                m_p=float(m_p[0]),
                p_p=float(pp[0]),
                m_n=float(m_n[0]),
                p_n=float(pn[0]),
                s_p=float(sp[0]),
                w_p=0.0,
                s_n=float(sn[0]),
                w_n=0.0,
            )
            self._is: _Inputs[float] = _Inputs(float(sp[0]), float(sn[0]), cfg.external_force_n)

    # ------------------------------------------------------------------ helpers
    def _vec(self, value: ArrayLike, name: str) -> FloatArray:
        a = np.asarray(value, dtype=np.float64)
        try:
            out = np.array(np.broadcast_to(a, (self.n,)), dtype=np.float64)
        except ValueError as exc:
            raise ValueError(f"{name} must be a scalar or have shape ({self.n},)") from exc
        if not np.all(np.isfinite(out)):
            raise ValueError(f"{name} must be finite")
        return out

    def _clamp(self, u_p: FloatArray, u_n: FloatArray) -> tuple[FloatArray, FloatArray]:
        vp, vn = self.config.valve_p, self.config.valve_n
        out = (u_p < vp.u_min_v) | (u_p > vp.u_max_v) | (u_n < vn.u_min_v) | (u_n > vn.u_max_v)
        self._clamps += out
        return np.clip(u_p, vp.u_min_v, vp.u_max_v), np.clip(u_n, vn.u_min_v, vn.u_max_v)

    def _get(self, name: str) -> FloatArray:
        if self._vector:
            return np.array(getattr(self._sv, name), dtype=np.float64)
        return np.array([getattr(self._ss, name)], dtype=np.float64)

    # --------------------------------------------------------------------- inputs
    def set_valves(self, u_p: ArrayLike, u_n: ArrayLike) -> None:
        """Command both servovalves (V), held until the next call.

        Commands outside ``[u_min_v, u_max_v]`` are clamped; each call in which a
        run had at least one command clamped adds one to that run's
        :attr:`clamp_count`. Non-finite commands raise ``ValueError``.
        """
        if not self._vector and isinstance(u_p, (int, float)) and isinstance(u_n, (int, float)):
            self._set_valves_scalar(float(u_p), float(u_n))
            return
        up, un = self._clamp(self._vec(u_p, "u_p"), self._vec(u_n, "u_n"))
        self._u_p, self._u_n = up, un
        vp, vn = self._k.valve_p, self._k.valve_n
        sp = vp.command_to_spool(up)
        sn = vn.command_to_spool(un)
        if self._vector:  # the hysteresis moves each set point only as far as it is pushed
            self._iv.s_cmd_p = vp.play(sp, self._iv.s_cmd_p)
            self._iv.s_cmd_n = vn.play(sn, self._iv.s_cmd_n)
        else:
            self._is.s_cmd_p = vp.play(float(sp[0]), self._is.s_cmd_p)
            self._is.s_cmd_n = vn.play(float(sn[0]), self._is.s_cmd_n)

    def _set_valves_scalar(self, u_p: float, u_n: float) -> None:
        """:meth:`set_valves` for one run and float commands, without NumPy overhead."""
        if not (math.isfinite(u_p) and math.isfinite(u_n)):
            raise ValueError("u_p and u_n must be finite")
        vp, vn = self.config.valve_p, self.config.valve_n
        cp = min(max(u_p, vp.u_min_v), vp.u_max_v)
        cn = min(max(u_n, vn.u_min_v), vn.u_max_v)
        if cp != u_p or cn != u_n:
            self._clamps[0] += 1
        self._u_p[0], self._u_n[0] = cp, cn
        vp_, vn_ = self._k.valve_p, self._k.valve_n
        self._is.s_cmd_p = vp_.play(vp_.command_to_spool_scalar(cp), self._is.s_cmd_p)
        self._is.s_cmd_n = vn_.play(vn_.command_to_spool_scalar(cn), self._is.s_cmd_n)

    def set_external_force(self, f: ArrayLike) -> None:
        """External force on the piston (N, positive towards +y), held until changed."""
        fe = self._vec(f, "f")
        self._f_ext = fe
        if self._vector:
            self._iv.f_ext = fe.copy()
        else:
            self._is.f_ext = float(fe[0])

    # ---------------------------------------------------------------- integration
    def advance(self, dt: float) -> None:
        """Integrate ``dt`` seconds in equal substeps no longer than ``integration_dt_s``."""
        dt = float(dt)
        if not math.isfinite(dt) or dt < 0:
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        if dt == 0.0:
            return
        n_steps = max(1, math.ceil(dt / self.config.integration_dt_s - 1e-9))
        h = dt / n_steps
        if self._z_cache is None or self._z_cache[0] != h:
            vp, vn = self.config.valve_p, self.config.valve_n
            self._z_cache = (
                h,
                spool_transition(vp.spool_frequency_hz, vp.spool_damping, h),
                spool_transition(vn.spool_frequency_hz, vn.spool_damping, h),
            )
        _, zp, zn = self._z_cache
        if self._vector:
            _integrate(VECTOR, self._k, self._sv, self._iv, n_steps, h, zp, zn)
        else:
            _integrate(SCALAR, self._k, self._ss, self._is, n_steps, h, zp, zn)
        self._t += dt

    # ------------------------------------------------------------------- sensors
    def measure_pressures(self) -> tuple[FloatArray, FloatArray]:
        """Pressure sensor readings ``(p_p, p_n)`` (Pa abs), arrays of shape (n,).

        ``quantise(clip((1 + span)·p + offset + drift·t + σ·N(0,1), p_min, p_max))`` per
        sensor (see :class:`~plant_adapter.sim.config.SensorConfig`).
        """
        sc = self.config.sensors
        lsb = sc.pressure_lsb_pa
        off_p, off_n = sc.offset_p_pa, sc.offset_n_pa
        g_p = g_n = 1.0
        if not sc.ideal_pressure:
            t = self._t
            off_p = off_p + sc.offset_drift_p_pa_s * t
            off_n = off_n + sc.offset_drift_n_pa_s * t
            g_p, g_n = 1.0 + sc.span_error_p, 1.0 + sc.span_error_n
        if not self._vector:
            # Same draws and arithmetic as below, on floats.
            z0, z1 = self._rng.standard_normal(2)
            sig, lo, hi = sc.pressure_noise_sigma_pa, sc.pressure_min_pa, sc.pressure_max_pa
            pp, pn = self._ss.p_p, self._ss.p_n
            if g_p != 1.0 or g_n != 1.0:
                pp, pn = g_p * pp, g_n * pn
            raw_p = min(max(pp + off_p + float(z0) * sig, lo), hi)
            raw_n = min(max(pn + off_n + float(z1) * sig, lo), hi)
            return (
                np.array([lo + round((raw_p - lo) / lsb) * lsb]),
                np.array([lo + round((raw_n - lo) / lsb) * lsb]),
            )
        noise = self._rng.standard_normal((2, self.n)) * sc.pressure_noise_sigma_pa
        out = []
        for i, (p, off, g) in enumerate(((self.p_p, off_p, g_p), (self.p_n, off_n, g_n))):
            if g != 1.0:
                p = g * p
            raw = np.clip(p + off + noise[i], sc.pressure_min_pa, sc.pressure_max_pa)
            out.append(sc.pressure_min_pa + np.round((raw - sc.pressure_min_pa) / lsb) * lsb)
        return out[0], out[1]

    def measure_position(self) -> FloatArray:
        """Position sensor reading (m), shape (n,), per ``sensors.position_kind``.

        Incremental: ``y − incremental_offset_m``; absolute:
        ``y + absolute_bias_m + absolute_drift_m_per_s·t``; plus noise, rounded
        to ``position_resolution_m``.
        """
        sc = self.config.sensors
        res = sc.position_resolution_m
        if not self._vector:
            y = self._ss.y
            if sc.position_kind == "incremental":
                val = y - sc.incremental_offset_m
            else:
                val = y + sc.absolute_bias_m + sc.absolute_drift_m_per_s * self._t
            if sc.position_noise_sigma_m > 0:
                val = val + float(self._rng.standard_normal(1)[0]) * sc.position_noise_sigma_m
            return np.array([round(val / res) * res])
        if sc.position_kind == "incremental":
            value = self.y - sc.incremental_offset_m
        else:
            value = self.y + sc.absolute_bias_m + sc.absolute_drift_m_per_s * self._t
        if sc.position_noise_sigma_m > 0:
            value = value + self._rng.standard_normal(self.n) * sc.position_noise_sigma_m
        out: FloatArray = np.round(value / res) * res
        return out

    # ---------------------------------------------------------------- true states
    @property
    def t(self) -> float:
        """Plant time, s."""
        return self._t

    @property
    def y(self) -> FloatArray:
        """Piston position, m."""
        return self._get("y")

    @property
    def v(self) -> FloatArray:
        """Piston velocity, m/s."""
        return self._get("v")

    @property
    def stuck(self) -> NDArray[np.bool_]:
        """True where the piston is held by stiction (or against an end stop)."""
        st = self._sv.stuck if self._vector else self._ss.stuck
        return np.array(np.broadcast_to(st, (self.n,)), dtype=bool)

    @property
    def p_p(self) -> FloatArray:
        """Chamber P pressure, Pa abs."""
        return self._get("p_p")

    @property
    def p_n(self) -> FloatArray:
        """Chamber N pressure, Pa abs."""
        return self._get("p_n")

    @property
    def m_p(self) -> FloatArray:
        """Air mass in chamber P, kg."""
        return self._get("m_p")

    @property
    def m_n(self) -> FloatArray:
        """Air mass in chamber N, kg."""
        return self._get("m_n")

    @property
    def volume_p(self) -> FloatArray:
        """Chamber P volume V_P(y), m³."""
        return self._k.v_p0 + self._k.area * self.y

    @property
    def volume_n(self) -> FloatArray:
        """Chamber N volume V_N(y), m³."""
        return self._k.v_n0 - self._k.area * self.y

    @property
    def T_p(self) -> FloatArray:  # noqa: N802 - physics notation
        """Chamber P gas temperature p·V/(m·r), K."""
        out: FloatArray = self.p_p * self.volume_p / (self.m_p * self._k.r)
        return out

    @property
    def T_n(self) -> FloatArray:  # noqa: N802 - physics notation
        """Chamber N gas temperature p·V/(m·r), K."""
        out: FloatArray = self.p_n * self.volume_n / (self.m_n * self._k.r)
        return out

    @property
    def force_n(self) -> FloatArray:
        """True pneumatic force S·(p_P − p_N), N."""
        out: FloatArray = self._k.area * (self.p_p - self.p_n)
        return out

    @property
    def spool_p(self) -> FloatArray:
        """Normalised spool position of valve P (−1 exhaust … +1 supply)."""
        return self._get("s_p")

    @property
    def spool_n(self) -> FloatArray:
        """Normalised spool position of valve N."""
        return self._get("s_n")

    @property
    def u_p(self) -> FloatArray:
        """Applied (clamped) command of valve P, V."""
        return self._u_p.copy()

    @property
    def u_n(self) -> FloatArray:
        """Applied (clamped) command of valve N, V."""
        return self._u_n.copy()

    @property
    def external_force(self) -> FloatArray:
        """External force on the piston, N."""
        return self._f_ext.copy()

    @property
    def clamp_count(self) -> NDArray[np.int64]:
        """Per run, the number of :meth:`set_valves` calls that clamped a command."""
        return self._clamps.copy()


def thermal_time_constant_s(
    config: PlantConfig,
    y: float = 0.0,
    pressure_pa: float = 3.0e5,
    chamber: Literal["p", "n"] = "p",
) -> float:
    """Thermal time constant of a sealed chamber, s.

    ``τ = m·c_v/(h·A_wall) = p·V/((γ − 1)·T_wall·h·A_wall(V))`` at position y and
    pressure p, the gas at wall temperature (linearised about it). Infinite for
    h = 0.
    """
    vol = config.cylinder.volumes(y)[0 if chamber == "p" else 1]
    gas = config.gas
    ha = gas.heat_transfer_w_m2k * config.cylinder.wall_area_m2(vol)
    if ha == 0:
        return math.inf
    return pressure_pa * vol / ((gas.gamma - 1.0) * gas.wall_temperature_k * ha)


def real_time_factor(config: PlantConfig | None = None, n: int = 1, seconds: float = 1.0) -> float:
    """Simulated seconds per wall-clock second of a realistic adapter loop.

    Each sample (``1/sample_rate_hz``) commands both valves (a 3 Hz excitation
    about neutral, as a check does), advances, and reads both pressures and the
    position, for ``n`` runs at once.
    """
    cfg = config if config is not None else reference_bench()
    plant = SimulatedPlant(cfg, n=n, seed=0)
    dt = 1.0 / cfg.sample_rate_hz
    steps = max(1, round(seconds / dt))
    w = 2.0 * math.pi * 3.0
    t0 = time.perf_counter()
    for i in range(steps):
        du = 0.4 * math.sin(w * i * dt)
        plant.set_valves(5.0 + du, 5.0 - du)
        plant.advance(dt)
        plant.measure_pressures()
        plant.measure_position()
    wall = time.perf_counter() - t0
    return steps * dt / wall


def _main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m plant_adapter.sim.plant",
        description="Measure the simulated plant's real-time factor: n runs of this module "
        "in-process, or with --fleet the plant adapter serving N actuators over Zenoh "
        "(plant_adapter.fleet_bench).",
    )
    ap.add_argument("--seconds", type=float, default=3.0, help="simulated seconds per run")
    ap.add_argument("--n", type=int, nargs="*", default=[1, 1000], help="numbers of runs")
    ap.add_argument(
        "--fleet", type=int, nargs="+", metavar="N", help="fleet sizes for the adapter bench"
    )
    ap.add_argument("--load", action="store_true", help="with --fleet: a CPU burner on top")
    ap.add_argument("--idle", action="store_true", help="with --fleet: no checks")
    args: Any = ap.parse_args(argv)
    if args.fleet:
        from plant_adapter.fleet_bench import main as fleet_main

        extra = (["--load"] if args.load else []) + (["--idle"] if args.idle else [])
        return fleet_main(["--n", *map(str, args.fleet), "--seconds", "10", *extra])
    cfg = reference_bench()
    for n in args.n:
        rtf = real_time_factor(cfg, n=n, seconds=args.seconds)
        wall = args.seconds / rtf
        sys.stdout.write(
            f"n={n:5d}: {args.seconds:.1f} s simulated in {wall:.2f} s wall, "
            f"real-time factor {rtf:.2f} (run-seconds per second {rtf * n:.1f}), "
            f"substep {cfg.integration_dt_s:g} s\n"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
