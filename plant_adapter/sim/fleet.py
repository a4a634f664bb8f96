"""Many simulated actuators stepped together, each with its own parameters.

:class:`PlantFleet` integrates the physics of :mod:`plant_adapter.sim.plant`
(energy equation with wall heat exchange, ISO 6358 valves with spool dynamics
and centre leakage, Tustin friction with true stiction, sensor errors) for ``N``
actuators at once. Each actuator has its own :class:`PlantConfig`: geometry,
dead volumes, friction, gas, supply and exhaust pressure, valves (gain errors,
leakage, spool), sensors (offsets, noise, seed), sample rate and substep; and its
own clock, valve commands and external force.

The numerical scheme is exactly the scalar plant's (module docstring of
:mod:`plant_adapter.sim.plant`, steps 1–4), written once more as a loop over
actuators and substeps and compiled with Numba (``@njit``). One actuator-substep
then costs a fraction of a microsecond instead of the ≈ 10 µs of the Python
floats (or the ≈ 0.2 ms of NumPy calls on short arrays, whatever ``N``), so a
fleet of fifty keeps its 0.2 ms substeps in real time on a small host. Without
Numba the same Python function runs uncompiled (correct, slow).

Integration is *lazy*: :meth:`FleetSlot.advance` only records a **segment**
(duration, spool set points, external force, largest substep) for its actuator
and moves that actuator's clock; the first read of a state or a sensor
(:meth:`PlantFleet.flush`) integrates every recorded segment of every actuator
in one compiled call. A segment of length ``dt`` is cut into
``n = ceil(dt/h_max)`` equal substeps, as :meth:`SimulatedPlant.advance` does, so
a :class:`FleetSlot` driven like a one-run :class:`SimulatedPlant` follows the
same trajectory to rounding (``tests/test_sim_fleet.py``).

Sensors: pressure noise is drawn from each actuator's own generator
(``numpy.random.default_rng(seed)``) in blocks, which is the same stream as the
scalar plant's two draws per reading; the position noise (0 by default) comes
from a second generator of the same seed.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ._ops import FloatArray
from .config import PlantConfig
from .plant import _Consts

try:  # Numba compiles the kernel; without it the same code runs as Python (slowly).
    from numba import njit as _njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - numba is a dependency
    HAVE_NUMBA = False

__all__ = ["PlantFleet", "FleetSlot", "HAVE_NUMBA"]


def _jit(fn: Callable[..., Any]) -> Callable[..., Any]:
    if HAVE_NUMBA:
        compiled: Callable[..., Any] = _njit(cache=True, nogil=True)(fn)
        return compiled
    return fn


# Columns of the per-actuator parameter matrix P (N, _NP).
(
    _AREA,
    _YMAX,
    _VP0,
    _VN0,
    _MASS,
    _VISC,
    _FS,
    _FC,
    _VS,
    _R,
    _GAM,
    _GR,
    _GM1,
    _PS,
    _TS,
    _PE,
    _TAMB,
    _TWALL,
    _HA0,
    _HA1,
) = range(20)
_VALVE0 = 20  # then 10 columns per valve, P first, N second
(_DELTA, _KS, _KE, _B, _BLAM, _XLAM, _KLAM, _K0, _FHZ, _ZETA) = range(10)
_NV = 10
_NP = _VALVE0 + 2 * _NV

# Columns of the state matrix S (N, _NS): the scalar plant's _State.
(_Y, _V, _STUCK, _MP, _PP, _MN, _PN, _SP, _WP, _SN, _WN) = range(11)
_NS = 11
_NZ = 13  # spool transition cache per actuator: h, then 6 coefficients per valve


@_jit
def _spool_z(freq_hz: float, damping: float, h: float, z: FloatArray, o: int) -> None:
    """:func:`plant_adapter.sim.valve.spool_transition` into ``z[o:o+6]``."""
    w = 2.0 * math.pi * freq_hz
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
    f21 = -e * w * w * sn
    z[o] = f11
    z[o + 1] = e * sn
    z[o + 2] = f21
    z[o + 3] = e * (c - sigma * sn)
    z[o + 4] = 1.0 - f11
    z[o + 5] = -f21


@_jit
def _edge(
    p_r: float,
    t_r: float,
    p_c: float,
    t_c: float,
    c: float,
    b: float,
    b_lam: float,
    x_lam: float,
    k_lam: float,
    k0: float,
) -> tuple[float, float, float]:
    """:func:`plant_adapter.sim.valve.edge_flow_into` for floats: (q, ∂q/∂p_c, T_flow)."""
    fwd = p_r >= p_c
    up = p_r if fwd else p_c
    dn = p_c if fwd else p_r
    t_up = t_r if fwd else t_c
    # ISO 6358 pressure part g and its partials (valve._iso_g)
    r = dn / up
    x = (r - b) / (1.0 - b)
    x = 0.0 if x < 0.0 else (x_lam if x > x_lam else x)
    root = math.sqrt(1.0 - x * x)
    k = x / ((1.0 - b) * root)
    if r >= b_lam:
        g, dg_dup, dg_ddn = k_lam * (up - dn), k_lam, -k_lam
    else:
        g, dg_dup, dg_ddn = up * root, root + k * r, -k
    scale = c * k0 / math.sqrt(t_up)
    if fwd:
        return scale * g, scale * dg_ddn, t_up
    return -scale * g, -scale * dg_dup, t_up


@_jit
def _chamber(
    prm: FloatArray, v0: int, s: float, m: float, p: float, vol: float, h: float
) -> tuple[float, float]:
    """One chamber's flows and heat over a substep (plant._chamber_step): new (m, p)."""
    gr, gm1 = prm[_GR], prm[_GM1]
    t = p * vol / (m * prm[_R])
    d = prm[v0 + _DELTA]
    o_s = s + d
    o_s = 0.0 if o_s < 0.0 else (1.0 + d if o_s > 1.0 + d else o_s)
    o_e = d - s
    o_e = 0.0 if o_e < 0.0 else (1.0 + d if o_e > 1.0 + d else o_e)
    c_s = prm[v0 + _KS] * o_s
    c_e = prm[v0 + _KE] * o_e
    b, bl, xl, kl, k0 = (
        prm[v0 + _B],
        prm[v0 + _BLAM],
        prm[v0 + _XLAM],
        prm[v0 + _KLAM],
        prm[v0 + _K0],
    )
    if c_s == 0.0:
        q_s, dq_s, t_s = c_s, c_s, t
    else:
        q_s, dq_s, t_s = _edge(prm[_PS], prm[_TS], p, t, c_s, b, bl, xl, kl, k0)
    if c_e == 0.0:
        q_e, dq_e, t_e = c_e, c_e, t
    else:
        q_e, dq_e, t_e = _edge(prm[_PE], prm[_TAMB], p, t, c_e, b, bl, xl, kl, k0)
    ha = prm[_HA0] + prm[_HA1] * vol
    f = (gr * (t_s * q_s + t_e * q_e) + gm1 * ha * (prm[_TWALL] - t)) / vol
    lam = (gm1 * ha * t / p - gr * (t_s * dq_s + t_e * dq_e)) / vol
    dp_lin = h * f / (1.0 + h * lam)
    pe, ps = prm[_PE], prm[_PS]
    lo = pe - p if p > pe else -0.5 * p
    hi = ps - p if p < ps else math.inf
    dp = dp_lin if dp_lin >= lo else lo
    dp = dp if dp <= hi else hi
    alpha = 1.0 if dp_lin == 0.0 else dp / dp_lin
    m_new = m + (alpha * h) * (q_s + q_e + (dq_s + dq_e) * dp_lin)
    return m_new, p + dp


@_jit
def _integrate(
    prm: FloatArray,
    st: FloatArray,
    z: FloatArray,
    n_steps: int,
    h: float,
    c_p: float,
    c_n: float,
    f_ext: float,
) -> None:
    """Advance one actuator's state row ``st`` by ``n_steps`` substeps of ``h`` (plant._integrate).

    A piston held by stiction (``stuck`` and ``|ΣF| ≤ F_s``) keeps y and v
    exactly, so the mechanics and the piston-work term (``(V/V⁺)^γ = 1``) are
    skipped for it: the result is the same, bit for bit.
    """
    area, y_max, vp0, vn0 = prm[_AREA], prm[_YMAX], prm[_VP0], prm[_VN0]
    fs, fc = prm[_FS], prm[_FC]
    dfs = fs - fc
    inv_vs = 1.0 / prm[_VS]
    bv = prm[_VISC]
    h_m = h / prm[_MASS]
    gam = prm[_GAM]
    vp_, vn_ = _VALVE0, _VALVE0 + _NV
    y, v, stuck = st[_Y], st[_V], st[_STUCK] != 0.0
    m_p, p_p, m_n, p_n = st[_MP], st[_PP], st[_MN], st[_PN]
    s_p, w_p, s_n, w_n = st[_SP], st[_WP], st[_SN], st[_WN]
    vol_p = vp0 + area * y
    vol_n = vn0 - area * y
    for _ in range(n_steps):
        # 1. mechanics with stiction and end stops
        f_app = area * (p_p - p_n) + f_ext
        abs_f = abs(f_app)
        if not (stuck and abs_f <= fs):
            breaks = stuck and abs_f > fs
            held = stuck and not breaks
            if v != 0.0:
                dirn = 1.0 if v > 0.0 else -1.0
            else:
                dirn = 1.0 if f_app > 0.0 else (-1.0 if f_app < 0.0 else 0.0)
            f_dry = dirn * (fc + dfs * math.exp(-abs(v) * inv_vs))
            v_try = v + h_m * (f_app - bv * v - f_dry)
            crossed = (v_try * v <= 0.0) and not stuck
            stuck = held or (crossed and abs_f < fs)
            v = 0.0 if stuck else v_try
            y_try = y + h * v
            hit = y_try > y_max or y_try < -y_max
            y = -y_max if y_try < -y_max else (y_max if y_try > y_max else y_try)
            if hit:
                v = 0.0
            stuck = stuck or hit
            # 2. piston work, exact for the adiabatic part
            vol_p_new = vp0 + area * y
            vol_n_new = vn0 - area * y
            p_p = p_p * (vol_p / vol_p_new) ** gam
            p_n = p_n * (vol_n / vol_n_new) ** gam
            vol_p, vol_n = vol_p_new, vol_n_new
        # 3. flows and heat, linearly implicit
        m_p, p_p = _chamber(prm, vp_, s_p, m_p, p_p, vol_p, h)
        m_n, p_n = _chamber(prm, vn_, s_n, m_n, p_n, vol_n, h)
        # 4. spools, exact
        s_p, w_p = (
            z[1] * s_p + z[2] * w_p + z[5] * c_p,
            z[3] * s_p + z[4] * w_p + z[6] * c_p,
        )
        s_n, w_n = (
            z[7] * s_n + z[8] * w_n + z[11] * c_n,
            z[9] * s_n + z[10] * w_n + z[12] * c_n,
        )
    st[_Y], st[_V], st[_STUCK] = y, v, 1.0 if stuck else 0.0
    st[_MP], st[_PP], st[_MN], st[_PN] = m_p, p_p, m_n, p_n
    st[_SP], st[_WP], st[_SN], st[_WN] = s_p, w_p, s_n, w_n


@_jit
def _run_segments(
    prm: FloatArray,
    st: FloatArray,
    zc: FloatArray,
    seg_n: NDArray[np.int64],
    seg: FloatArray,
) -> None:
    """Integrate every recorded segment of every actuator.

    ``seg[i, k] = (dt, s_cmd_p, s_cmd_n, f_ext, h_max)`` for ``k < seg_n[i]``; a
    segment is ``ceil(dt/h_max − 1e-9)`` equal substeps (SimulatedPlant.advance).
    """
    for i in range(st.shape[0]):
        for k in range(seg_n[i]):
            dt = seg[i, k, 0]
            n_steps = max(1, math.ceil(dt / seg[i, k, 4] - 1e-9))
            h = dt / n_steps
            z = zc[i]
            if z[0] != h:
                z[0] = h
                _spool_z(prm[i, _VALVE0 + _FHZ], prm[i, _VALVE0 + _ZETA], h, z, 1)
                _spool_z(prm[i, _VALVE0 + _NV + _FHZ], prm[i, _VALVE0 + _NV + _ZETA], h, z, 7)
            _integrate(prm[i], st[i], z, n_steps, h, seg[i, k, 1], seg[i, k, 2], seg[i, k, 3])
        seg_n[i] = 0


@_jit
def _schedule_to(
    t: FloatArray,
    t_end: float,
    idx: NDArray[np.int64],
    inp: FloatArray,
    hmax: FloatArray,
    seg_n: NDArray[np.int64],
    seg: FloatArray,
    eps: float,
) -> bool:
    """Record for each actuator of ``idx`` behind ``t_end`` the segment up to it; False
    (and nothing recorded) if one of them has no free segment left."""
    cap = seg.shape[1]
    for i in idx:
        if t_end - t[i] > eps and seg_n[i] >= cap:
            return False
    for i in idx:
        lag = t_end - t[i]
        if lag > eps:
            k = seg_n[i]
            seg[i, k, 0] = lag
            seg[i, k, 1] = inp[i, 0]
            seg[i, k, 2] = inp[i, 1]
            seg[i, k, 3] = inp[i, 2]
            seg[i, k, 4] = hmax[i]
            seg_n[i] = k + 1
            t[i] = t_end
    return True


@_jit
def _measure(
    st: FloatArray,
    sens: FloatArray,
    noise: FloatArray,
    noise_i: NDArray[np.int64],
    idx: NDArray[np.int64],
    out: FloatArray,
) -> None:
    """Pressure readings of the actuators ``idx`` into ``out[k] = (p_p, p_n)``
    (SimulatedPlant.measure_pressures); every block in ``idx`` has two draws left."""
    for k in range(idx.shape[0]):
        i = idx[k]
        j = noise_i[i]
        noise_i[i] = j + 2
        off_p, off_n, sig, lo, hi, lsb = (
            sens[i, 0],
            sens[i, 1],
            sens[i, 2],
            sens[i, 3],
            sens[i, 4],
            sens[i, 5],
        )
        raw_p = st[i, _PP] + off_p + noise[i, j] * sig
        raw_p = lo if raw_p < lo else (hi if raw_p > hi else raw_p)
        raw_n = st[i, _PN] + off_n + noise[i, j + 1] * sig
        raw_n = lo if raw_n < lo else (hi if raw_n > hi else raw_n)
        out[k, 0] = lo + np.round((raw_p - lo) / lsb) * lsb
        out[k, 1] = lo + np.round((raw_n - lo) / lsb) * lsb


_WARM = False


def _warm_up() -> None:
    """Compile (or load from Numba's cache) every kernel now, with the argument types of
    the real calls, so that no first call stalls a real-time loop later."""
    global _WARM
    if _WARM:
        return
    _WARM = True
    from .config import reference_bench

    k = _Consts.from_config(reference_bench())
    prm = _params_row(reference_bench(), k)[None, :].copy()
    st = np.zeros((1, _NS))
    st[0, [_MP, _MN]] = 2e-4
    st[0, [_PP, _PN]] = 1e5
    st[0, _STUCK] = 1.0
    zc = np.full((1, _NZ), -1.0)
    seg = np.zeros((1, 2, 5))
    seg_n = np.zeros(1, dtype=np.int64)
    idx = np.zeros(1, dtype=np.int64)
    inp = np.zeros((1, 3))
    _schedule_to(np.zeros(1), 1e-3, idx, inp, np.full(1, 1e-4), seg_n, seg, 1e-12)
    _run_segments(prm, st, zc, seg_n, seg)
    _measure(st, np.ones((1, 6)), np.zeros((1, 2 * _BLOCK)), np.zeros(1, dtype=np.int64), idx,
             np.empty((1, 2)))  # fmt: skip


def _params_row(cfg: PlantConfig, k: _Consts) -> FloatArray:
    """The parameter row of one actuator, from the scalar plant's own constants ``k``."""
    row = np.empty(_NP)
    row[:_VALVE0] = (
        k.area,
        k.half_stroke,
        k.v_p0,
        k.v_n0,
        k.mass,
        k.viscous,
        k.f_static,
        k.f_coulomb,
        k.v_stribeck,
        k.r,
        k.gamma,
        k.gamma_r,
        k.gamma_m1,
        k.supply_p,
        k.supply_t,
        k.exhaust_p,
        k.ambient_t,
        k.wall_t,
        k.ha0,
        k.ha1,
    )
    for o, vm, vc in ((_VALVE0, k.valve_p, cfg.valve_p), (_VALVE0 + _NV, k.valve_n, cfg.valve_n)):
        row[o : o + _NV] = (
            vm.underlap,
            vm.k_supply,
            vm.k_exhaust,
            vm.b,
            vm.b_lam,
            vm.x_lam,
            vm.k_lam,
            vm.rho0_sqrt_t0,
            vc.spool_frequency_hz,
            vc.spool_damping,
        )
    return row


_BLOCK = 512  # pressure readings drawn per actuator at a time


class PlantFleet:
    """``N`` simulated actuators, each with its own configuration and clock.

    Parameters
    ----------
    configs : sequence of PlantConfig
        One per actuator (they may all differ).
    y0 : float or array_like, m
        True initial piston positions; at rest and stuck.
    seeds : int, sequence of int, or None
        Sensor-noise seed of each actuator (an int gives ``seed + i``).
    p_p0, p_n0 : float or array_like, Pa abs, optional
        Initial chamber pressures (exhaust pressure by default).
    temperature0_k : float or array_like, K, optional
        Initial gas temperature (wall temperature by default).
    u_p0, u_n0 : float or array_like, V, optional
        Initial commands with the spools settled there (neutral by default).
    external_force_n : float or array_like, N, optional
        External axial forces (each config's ``external_force_n`` by default).
    segments : int
        Segments an actuator may record between two flushes before one is forced.

    Notes
    -----
    Bulk properties return arrays of shape (N,) after flushing every pending
    segment. :meth:`slot` gives a one-actuator view with the interface of a
    one-run :class:`~plant_adapter.sim.plant.SimulatedPlant`.
    """

    def __init__(
        self,
        configs: Sequence[PlantConfig],
        y0: ArrayLike = 0.0,
        seeds: int | Sequence[int] | None = None,
        *,
        p_p0: ArrayLike | None = None,
        p_n0: ArrayLike | None = None,
        temperature0_k: ArrayLike | None = None,
        u_p0: ArrayLike | None = None,
        u_n0: ArrayLike | None = None,
        external_force_n: ArrayLike | None = None,
        segments: int = 8,
    ) -> None:
        n = len(configs)
        if n < 1:
            raise ValueError("a fleet needs at least one actuator")
        for c in configs:
            missing = [
                what
                for what, on in (("leaks", c.leaks.any), ("pressure-sensor span or drift",
                                                         not c.sensors.ideal_pressure))
                if on
            ]
            if missing:
                raise ValueError(
                    f"{c.aid}: the fleet kernel does not model {' and '.join(missing)}; "
                    "run it on a SimulatedPlant"
                )
        self.n = n
        self.configs = list(configs)
        consts = [_Consts.from_config(c) for c in self.configs]
        self._prm = np.ascontiguousarray(
            np.stack([_params_row(c, k) for c, k in zip(self.configs, consts, strict=True)])
        )
        p = self._prm
        y = self._vec(y0, "y0")
        if np.any(np.abs(y) > p[:, _YMAX]):
            raise ValueError("y0 must lie within ±half_stroke")
        pe = p[:, _PE]
        pp = pe.copy() if p_p0 is None else self._vec(p_p0, "p_p0")
        pn = pe.copy() if p_n0 is None else self._vec(p_n0, "p_n0")
        if np.any(pp <= 0) or np.any(pn <= 0):
            raise ValueError("initial pressures must be > 0")
        if temperature0_k is None:  # each config's initial gas temperature (the wall's)
            temperature0_k = [
                c.gas.wall_temperature_k
                if c.gas.initial_temperature_k is None
                else c.gas.initial_temperature_k
                for c in self.configs
            ]
        temp = self._vec(temperature0_k, "T0")
        if np.any(temp <= 0):
            raise ValueError("initial temperature must be > 0")
        vol_p = p[:, _VP0] + p[:, _AREA] * y
        vol_n = p[:, _VN0] - p[:, _AREA] * y
        self._lim = np.array(
            [
                (
                    c.valve_p.u_min_v,
                    c.valve_p.u_max_v,
                    c.valve_p.u_neutral_v,
                    c.valve_n.u_min_v,
                    c.valve_n.u_max_v,
                    c.valve_n.u_neutral_v,
                )
                for c in self.configs
            ]
        )
        self._lim_t = [tuple(r) for r in self._lim.tolist()]
        self._u = np.empty((n, 2))
        self._u[:, 0] = self._lim[:, 2] if u_p0 is None else self._vec(u_p0, "u_p0")
        self._u[:, 1] = self._lim[:, 5] if u_n0 is None else self._vec(u_n0, "u_n0")
        self._clamps = np.zeros(n, dtype=np.int64)
        self._vm = [(k.valve_p, k.valve_n) for k in consts]
        # inputs held by each actuator: s_cmd_p, s_cmd_n, f_ext
        self._inp = np.zeros((n, 3))
        for i in range(n):
            up, un = self._clamp_one(i, float(self._u[i, 0]), float(self._u[i, 1]))
            self._u[i] = up, un
            self._inp[i, 0] = self._vm[i][0].command_to_spool_scalar(up)
            self._inp[i, 1] = self._vm[i][1].command_to_spool_scalar(un)
        f_ext = (
            np.array([c.external_force_n for c in self.configs])
            if external_force_n is None
            else self._vec(external_force_n, "external_force_n")
        )
        self._inp[:, 2] = f_ext
        self._st = np.zeros((n, _NS))
        self._st[:, _Y] = y
        self._st[:, _STUCK] = 1.0
        self._st[:, _MP] = pp * vol_p / (p[:, _R] * temp)
        self._st[:, _PP] = pp
        self._st[:, _MN] = pn * vol_n / (p[:, _R] * temp)
        self._st[:, _PN] = pn
        self._st[:, _SP] = self._inp[:, 0]
        self._st[:, _SN] = self._inp[:, 1]
        self._zc = np.zeros((n, _NZ))
        self._zc[:, 0] = -1.0
        self._hmax = np.array([c.integration_dt_s for c in self.configs])
        self._seg = np.zeros((n, segments, 5))
        self._seg_n = np.zeros(n, dtype=np.int64)
        self._nseg = segments
        self._pending = False
        self._t = np.zeros(n)
        # sensors
        if seeds is None or isinstance(seeds, (int, np.integer)):
            base = seeds
            seed_list: list[int | None] = [
                None if base is None else int(base) + i for i in range(n)
            ]
        else:
            seed_list = [int(s) for s in seeds]
            if len(seed_list) != n:
                raise ValueError("seeds must have one entry per actuator")
        self._rng = [np.random.default_rng(s) for s in seed_list]
        self._rng_pos = [
            np.random.default_rng(None if s is None else [int(s), 1]) for s in seed_list
        ]
        sc = [c.sensors for c in self.configs]
        self._sens = np.array(
            [
                (
                    s.offset_p_pa,
                    s.offset_n_pa,
                    s.pressure_noise_sigma_pa,
                    s.pressure_min_pa,
                    s.pressure_max_pa,
                    s.pressure_lsb_pa,
                )
                for s in sc
            ]
        )
        self._noise = np.empty((n, 2 * _BLOCK))
        self._noise_i = np.full(n, 2 * _BLOCK, dtype=np.int64)
        _warm_up()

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

    def _clamp_one(self, i: int, u_p: float, u_n: float) -> tuple[float, float]:
        if not (math.isfinite(u_p) and math.isfinite(u_n)):
            raise ValueError("u_p and u_n must be finite")
        lo_p, hi_p, _, lo_n, hi_n, _ = self._lim_t[i]
        cp = min(max(u_p, lo_p), hi_p)
        cn = min(max(u_n, lo_n), hi_n)
        if cp != u_p or cn != u_n:
            self._clamps[i] += 1
        return cp, cn

    # --------------------------------------------------------------------- inputs
    def set_valves_one(self, i: int, u_p: float, u_n: float) -> None:
        """Command actuator ``i``'s valves (V), clamped and counted, held until changed."""
        cp, cn = self._clamp_one(i, float(u_p), float(u_n))
        u, inp = self._u, self._inp
        u[i, 0] = cp
        u[i, 1] = cn
        vp, vn = self._vm[i]
        # the hysteresis (if any) moves each set point only as far as it is pushed
        inp[i, 0] = vp.play(vp.command_to_spool_scalar(cp), float(inp[i, 0]))
        inp[i, 1] = vn.play(vn.command_to_spool_scalar(cn), float(inp[i, 1]))

    def set_valves(self, u_p: ArrayLike, u_n: ArrayLike) -> None:
        """Command every actuator's valves (arrays of shape (N,) or scalars)."""
        up, un = self._vec(u_p, "u_p"), self._vec(u_n, "u_n")
        for i in range(self.n):
            self.set_valves_one(i, float(up[i]), float(un[i]))

    def set_external_force(self, f: ArrayLike) -> None:
        """External forces on the pistons (N, positive towards +y), held until changed."""
        self._inp[:, 2] = self._vec(f, "f")

    def set_external_force_one(self, i: int, f: float) -> None:
        """External force on actuator ``i``'s piston (N)."""
        if not math.isfinite(f):
            raise ValueError("f must be finite")
        self._inp[i, 2] = float(f)

    def set_substep_one(self, i: int, h_max: float) -> None:
        """Largest integration substep of actuator ``i`` for the segments recorded from now on."""
        if not 0.0 < h_max <= 1e-2:
            raise ValueError("h_max must lie in (0, 0.01] s")
        self._hmax[i] = h_max

    # ---------------------------------------------------------------- integration
    def record(self, i: int, dt: float) -> None:
        """Record a segment of ``dt`` s for actuator ``i`` with its current inputs (lazy)."""
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"dt must be finite and >= 0, got {dt!r}")
        if dt == 0.0:
            return
        k = int(self._seg_n[i])
        if k == self._nseg:
            self.flush()
            k = 0
        seg, inp = self._seg, self._inp
        seg[i, k, 0] = dt
        seg[i, k, 1] = inp[i, 0]
        seg[i, k, 2] = inp[i, 1]
        seg[i, k, 3] = inp[i, 2]
        seg[i, k, 4] = self._hmax[i]
        self._seg_n[i] = k + 1
        self._t[i] += dt
        self._pending = True

    def advance(self, dt: float) -> None:
        """Record ``dt`` seconds for every actuator, then integrate (see :meth:`record`)."""
        for i in range(self.n):
            self.record(i, float(dt))
        self.flush()

    def advance_all_to(
        self, t_end: float, idx: NDArray[np.int64] | None = None, eps: float = 1e-12
    ) -> None:
        """Record, for each actuator of ``idx`` (all by default) whose clock is behind
        ``t_end``, the segment up to it with its current inputs (compiled, one call)."""
        ix = np.arange(self.n, dtype=np.int64) if idx is None else idx
        args = (self._t, float(t_end), ix, self._inp, self._hmax, self._seg_n, self._seg, eps)
        if not _schedule_to(*args):
            self.flush()
            _schedule_to(*args)
        self._pending = True

    def flush(self) -> None:
        """Integrate every recorded segment (one compiled call for the whole fleet)."""
        if self._pending:
            _run_segments(self._prm, self._st, self._zc, self._seg_n, self._seg)
            self._pending = False

    # ------------------------------------------------------------------- sensors
    def _refill(self, i: int) -> None:
        self._noise[i] = self._rng[i].standard_normal(2 * _BLOCK)
        self._noise_i[i] = 0

    def measure_pressures_one(self, i: int) -> tuple[float, float]:
        """Pressure readings of actuator ``i`` (SimulatedPlant.measure_pressures), floats."""
        self.flush()
        j = int(self._noise_i[i])
        if j >= 2 * _BLOCK:
            self._refill(i)
            j = 0
        self._noise_i[i] = j + 2
        z0, z1 = self._noise[i, j : j + 2].tolist()
        off_p, off_n, sig, lo, hi, lsb = self._sens[i].tolist()
        raw_p = min(max(float(self._st[i, _PP]) + off_p + z0 * sig, lo), hi)
        raw_n = min(max(float(self._st[i, _PN]) + off_n + z1 * sig, lo), hi)
        return lo + round((raw_p - lo) / lsb) * lsb, lo + round((raw_n - lo) / lsb) * lsb

    def measure_pressures(self, idx: ArrayLike | None = None) -> tuple[FloatArray, FloatArray]:
        """Pressure readings ``(p_p, p_n)`` of the actuators ``idx`` (all by default), Pa abs.

        ``quantise(clip(p + offset + σ·N(0,1), p_min, p_max))`` with each actuator's
        sensor parameters and noise stream (compiled, one call).
        """
        self.flush()
        ix = (
            np.arange(self.n, dtype=np.int64)
            if idx is None
            else np.ascontiguousarray(idx, dtype=np.int64)
        )
        low = self._noise_i[ix] >= 2 * _BLOCK
        if low.any():
            for i in ix[low].tolist():
                self._refill(i)
        out = np.empty((ix.shape[0], 2))
        _measure(self._st, self._sens, self._noise, self._noise_i, ix, out)
        return out[:, 0], out[:, 1]

    def measure_position_one(self, i: int) -> float:
        """Position reading of actuator ``i`` (SimulatedPlant.measure_position), m."""
        self.flush()
        sc = self.configs[i].sensors
        y = float(self._st[i, _Y])
        if sc.position_kind == "incremental":
            val = y - sc.incremental_offset_m
        else:
            val = y + sc.absolute_bias_m + sc.absolute_drift_m_per_s * float(self._t[i])
        if sc.position_noise_sigma_m > 0:
            val = val + float(self._rng_pos[i].standard_normal()) * sc.position_noise_sigma_m
        res = sc.position_resolution_m
        return round(val / res) * res

    def measure_position(self) -> FloatArray:
        """Position readings of every actuator, m."""
        return np.array([self.measure_position_one(i) for i in range(self.n)])

    # ---------------------------------------------------------------- true states
    def slot(self, i: int) -> FleetSlot:
        """A one-actuator view with the one-run :class:`SimulatedPlant` interface."""
        return FleetSlot(self, i)

    def _col(self, c: int) -> FloatArray:
        self.flush()
        return self._st[:, c].copy()

    @property
    def t(self) -> FloatArray:
        """Each actuator's plant time, s."""
        return self._t.copy()

    @property
    def y(self) -> FloatArray:
        """Piston positions, m."""
        return self._col(_Y)

    @property
    def v(self) -> FloatArray:
        """Piston velocities, m/s."""
        return self._col(_V)

    @property
    def stuck(self) -> NDArray[np.bool_]:
        """True where a piston is held by stiction or an end stop."""
        out: NDArray[np.bool_] = self._col(_STUCK) != 0.0
        return out

    @property
    def p_p(self) -> FloatArray:
        """Chamber P pressures, Pa abs."""
        return self._col(_PP)

    @property
    def p_n(self) -> FloatArray:
        """Chamber N pressures, Pa abs."""
        return self._col(_PN)

    @property
    def m_p(self) -> FloatArray:
        """Air masses in chamber P, kg."""
        return self._col(_MP)

    @property
    def m_n(self) -> FloatArray:
        """Air masses in chamber N, kg."""
        return self._col(_MN)

    @property
    def volume_p(self) -> FloatArray:
        """Chamber P volumes, m³."""
        out: FloatArray = self._prm[:, _VP0] + self._prm[:, _AREA] * self.y
        return out

    @property
    def volume_n(self) -> FloatArray:
        """Chamber N volumes, m³."""
        out: FloatArray = self._prm[:, _VN0] - self._prm[:, _AREA] * self.y
        return out

    @property
    def T_p(self) -> FloatArray:  # noqa: N802 - physics notation
        """Chamber P gas temperatures p·V/(m·r), K."""
        out: FloatArray = self.p_p * self.volume_p / (self.m_p * self._prm[:, _R])
        return out

    @property
    def T_n(self) -> FloatArray:  # noqa: N802 - physics notation
        """Chamber N gas temperatures, K."""
        out: FloatArray = self.p_n * self.volume_n / (self.m_n * self._prm[:, _R])
        return out

    @property
    def force_n(self) -> FloatArray:
        """Pneumatic forces S·(p_P − p_N), N."""
        out: FloatArray = self._prm[:, _AREA] * (self.p_p - self.p_n)
        return out

    @property
    def spool_p(self) -> FloatArray:
        """Normalised spool positions of the P valves."""
        return self._col(_SP)

    @property
    def spool_n(self) -> FloatArray:
        """Normalised spool positions of the N valves."""
        return self._col(_SN)

    @property
    def u_p(self) -> FloatArray:
        """Applied (clamped) P commands, V."""
        return self._u[:, 0].copy()

    @property
    def u_n(self) -> FloatArray:
        """Applied (clamped) N commands, V."""
        return self._u[:, 1].copy()

    @property
    def external_force(self) -> FloatArray:
        """External forces, N."""
        return self._inp[:, 2].copy()

    @property
    def clamp_count(self) -> NDArray[np.int64]:
        """Per actuator, the number of valve settings that clamped a command."""
        return self._clamps.copy()


class FleetSlot:
    """Actuator ``i`` of a :class:`PlantFleet`, with the one-run :class:`SimulatedPlant` API.

    ``config`` may be reassigned (the adapter core switches substeps that way);
    its ``integration_dt_s`` applies to the segments recorded afterwards.
    """

    n = 1

    def __init__(self, fleet: PlantFleet, i: int) -> None:
        self.fleet = fleet
        self.i = i
        self._config = fleet.configs[i]

    @property
    def config(self) -> PlantConfig:
        """The actuator's configuration."""
        return self._config

    @config.setter
    def config(self, cfg: PlantConfig) -> None:
        self._config = cfg
        self.fleet.set_substep_one(self.i, cfg.integration_dt_s)

    def set_valves(self, u_p: ArrayLike, u_n: ArrayLike) -> None:
        """Command both valves (V), held until the next call."""
        if type(u_p) is float and type(u_n) is float:
            self.fleet.set_valves_one(self.i, u_p, u_n)
            return
        self.fleet.set_valves_one(
            self.i, float(np.asarray(u_p).reshape(-1)[0]), float(np.asarray(u_n).reshape(-1)[0])
        )

    def set_external_force(self, f: ArrayLike) -> None:
        """External force on the piston (N, positive towards +y)."""
        self.fleet.set_external_force_one(self.i, float(np.asarray(f).reshape(-1)[0]))

    def advance(self, dt: float) -> None:
        """Move this actuator's clock by ``dt`` (integrated at the fleet's next flush)."""
        self.fleet.record(self.i, float(dt))

    def measure_pressures(self) -> tuple[FloatArray, FloatArray]:
        """Pressure readings, arrays of shape (1,)."""
        pp, pn = self.fleet.measure_pressures_one(self.i)
        return np.array([pp]), np.array([pn])

    def read_pressures(self) -> tuple[float, float]:
        """Pressure readings as floats."""
        return self.fleet.measure_pressures_one(self.i)

    def measure_position(self) -> FloatArray:
        """Position reading, shape (1,)."""
        return np.array([self.fleet.measure_position_one(self.i)])

    def _get(self, c: int) -> FloatArray:
        f = self.fleet
        f.flush()
        return np.array([f._st[self.i, c]])

    @property
    def t(self) -> float:
        """Plant time, s."""
        return float(self.fleet._t[self.i])

    @property
    def y(self) -> FloatArray:
        """Piston position, m."""
        return self._get(_Y)

    @property
    def v(self) -> FloatArray:
        """Piston velocity, m/s."""
        return self._get(_V)

    @property
    def stuck(self) -> NDArray[np.bool_]:
        """Held by stiction."""
        out: NDArray[np.bool_] = self._get(_STUCK) != 0.0
        return out

    @property
    def p_p(self) -> FloatArray:
        """Chamber P pressure, Pa abs."""
        return self._get(_PP)

    @property
    def p_n(self) -> FloatArray:
        """Chamber N pressure, Pa abs."""
        return self._get(_PN)

    @property
    def m_p(self) -> FloatArray:
        """Air mass in chamber P, kg."""
        return self._get(_MP)

    @property
    def m_n(self) -> FloatArray:
        """Air mass in chamber N, kg."""
        return self._get(_MN)

    @property
    def force_n(self) -> FloatArray:
        """Pneumatic force S·(p_P − p_N), N."""
        out: FloatArray = self.fleet._prm[self.i, _AREA] * (self.p_p - self.p_n)
        return out

    @property
    def u_p(self) -> FloatArray:
        """Applied P command, V."""
        return np.array([self.fleet._u[self.i, 0]])

    @property
    def u_n(self) -> FloatArray:
        """Applied N command, V."""
        return np.array([self.fleet._u[self.i, 1]])

    @property
    def external_force(self) -> FloatArray:
        """External force, N."""
        return np.array([self.fleet._inp[self.i, 2]])

    @property
    def clamp_count(self) -> NDArray[np.int64]:
        """Valve settings that clamped a command."""
        return np.array([self.fleet._clamps[self.i]])
