"""Tests of service.core.valve_model (the servovalve inverse model, paper §2.3).

A realistic table is generated here from an analytical ISO 6358 valve: a 5/3 proportional
spool valve whose sonic conductance to supply (u > 5 V) or to exhaust (u < 5 V) grows as
|u − 5|, C = 2.7e-8 m³/(s·Pa) at full opening, critical ratio b = 0.3, supply 7e5 Pa,
exhaust 1.013e5 Pa, plus a small centre leakage to both (1 % of full C). The plant
package is deliberately not imported.
"""

from __future__ import annotations

import bisect
import math
import time
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from service.core.errors import ParameterError, SampleError
from service.core.params import ValveParams, ValveTable
from service.core.valve_model import ValveModel

Array = NDArray[np.floating[Any]]

P_SUPPLY = 7.0e5
P_EXHAUST = 1.013e5
C_MAX = 2.7e-8  # m³/(s·Pa), full opening
C_LEAK = 0.01 * C_MAX
B_CRIT = 0.3
B_LAM = 0.999
RHO0 = 1.185  # kg/m³, ISO 8778 reference air


def iso6358(c: float, p_up: float, p_down: float) -> float:
    """Mass flow (kg/s) from p_up to p_down through conductance c (ISO 6358, T = T0).

    Choked for r = p_down/p_up ≤ b, subsonic ellipse above, and linearised for
    r ≥ b_lam so that the flow is Lipschitz at Δp → 0. Signed: negative if p_down > p_up.
    """
    if p_down > p_up:
        return -iso6358(c, p_down, p_up)
    r = p_down / p_up
    if r <= B_CRIT:
        phi = 1.0
    elif r < B_LAM:
        phi = math.sqrt(1.0 - ((r - B_CRIT) / (1.0 - B_CRIT)) ** 2)
    else:
        phi_lam = math.sqrt(1.0 - ((B_LAM - B_CRIT) / (1.0 - B_CRIT)) ** 2)
        phi = phi_lam * (1.0 - r) / (1.0 - B_LAM)
    return c * RHO0 * p_up * phi


def iso_valve_flow(u: float, p: float) -> float:
    """Flow into the chamber at command u (V) and chamber pressure p (Pa), kg/s."""
    c_sup = C_LEAK + C_MAX * max(u - 5.0, 0.0) / 5.0
    c_exh = C_LEAK + C_MAX * max(5.0 - u, 0.0) / 5.0
    return iso6358(c_sup, P_SUPPLY, p) - iso6358(c_exh, p, P_EXHAUST)


def iso_table(n_u: int = 41, n_p: int = 25) -> ValveParams:
    u = np.linspace(0.0, 10.0, n_u)
    p = np.linspace(P_EXHAUST, P_SUPPLY, n_p)
    q = np.array([[iso_valve_flow(ui, pj) for pj in p] for ui in u])
    return ValveParams(table=ValveTable(u_v=u, p_pa=p, qm_kg_s=q))


def band_table(
    band: tuple[float, float] = (4.6, 5.4), u_neutral: float = 5.0, band_hi_p: float = 0.0
) -> ValveParams:
    """Hand-built table with a closed-centre overlap band where flow = leakage.

    ``band_hi_p`` > 0 narrows the band at the highest pressure to [5 − x, 5 + x].
    """
    lo, hi = band
    u = [0.0, 2.0, 4.0, lo, hi, 6.0, 8.0, 10.0]
    p = [1.0e5, 4.0e5, 7.0e5]
    cols = []
    for pj in p:
        leak = -1.0e-4 * (pj - 1.0e5) / 6.0e5  # kg/s, slightly out of the chamber
        col = [-0.02, -0.012, -0.004, leak, leak, 0.004, 0.012, 0.02]
        cols.append(col)
    q = np.array(cols).T
    if band_hi_p > 0.0:
        # At 7e5 Pa the flat run only spans [5 − x, 5 + x]: insert those nodes.
        x = band_hi_p
        u2 = sorted({*u, 5.0 - x, 5.0 + x})
        q2 = np.empty((len(u2), len(p)))
        for j in range(len(p)):
            q2[:, j] = np.interp(u2, u, q[:, j])
        j = len(p) - 1
        leak = q[3, j]
        for i, ui in enumerate(u2):
            if lo <= ui < 5.0 - x:
                q2[i, j] = leak - 1e-3 * (5.0 - x - ui)
            elif 5.0 + x < ui <= hi:
                q2[i, j] = leak + 1e-3 * (ui - 5.0 - x)
        return ValveParams(
            table=ValveTable(u_v=np.array(u2), p_pa=np.array(p), qm_kg_s=q2),
            u_neutral_v=u_neutral,
        )
    return ValveParams(
        table=ValveTable(u_v=np.array(u), p_pa=np.array(p), qm_kg_s=q), u_neutral_v=u_neutral
    )


@pytest.fixture(scope="module")
def iso_model() -> ValveModel:
    return ValveModel(iso_table())


# --------------------------------------------------------------------------- the table
def test_iso_table_is_realistic(iso_model: ValveModel) -> None:
    # Choked inflow below b·p_s = 2.1 bar, full opening: (C + C_leak)·ρ0·p_s = 22.6 g/s
    # less the leak to exhaust (at the table node 1.26 bar, p_T-ish low pressure).
    p_node = float(iso_model.valve.table.p_pa[4])
    assert p_node < B_CRIT * P_SUPPLY
    assert iso_model.max_flow_in(p_node) == pytest.approx(
        (C_MAX + C_LEAK) * RHO0 * P_SUPPLY - iso6358(C_LEAK, p_node, P_EXHAUST), rel=1e-12
    )
    # At 3 bar (r = 0.43 > b) the inflow is subsonic: 22.1 g/s.
    assert iso_model.max_flow_in(3.0e5) == pytest.approx(iso_valve_flow(10.0, 3.0e5), rel=2e-3)
    assert 0.0218 < iso_model.max_flow_in(3.0e5) < 0.0224
    # Outflow at 3 bar to atmosphere is subsonic (r = 0.34 > b): 9.5 g/s.
    assert 0.0090 < iso_model.max_flow_out(3.0e5) < 0.0096
    # Centre leakage at 3 bar: net 0.12 g/s into the chamber.
    assert 0.0 < iso_model.neutral_flow(3.0e5) < 2e-4
    lo, hi = iso_model.flow_range(3.0e5)
    assert lo == -iso_model.max_flow_out(3.0e5) and hi == iso_model.max_flow_in(3.0e5)
    # The table nodes are reproduced exactly.
    t = iso_model.valve.table
    for i in (0, 7, 20, 33, 40):
        for j in (0, 5, 12, 24):
            assert iso_model.flow(float(t.u_v[i]), float(t.p_pa[j])) == float(t.qm_kg_s[i, j])


def test_flow_is_bilinear(iso_model: ValveModel) -> None:
    t = iso_model.valve.table
    i, j = 17, 9
    u0, u1 = float(t.u_v[i]), float(t.u_v[i + 1])
    p0, p1 = float(t.p_pa[j]), float(t.p_pa[j + 1])
    q = t.qm_kg_s
    a, w = 0.3, 0.7
    expected = (
        (1 - a) * (1 - w) * q[i, j]
        + a * (1 - w) * q[i + 1, j]
        + (1 - a) * w * q[i, j + 1]
        + a * w * q[i + 1, j + 1]
    )
    got = iso_model.flow(u0 + a * (u1 - u0), p0 + w * (p1 - p0))
    assert got == pytest.approx(float(expected), rel=1e-12, abs=1e-18)


# --------------------------------------------------------------------------- round trips
def test_round_trip_flow_of_command(iso_model: ValveModel) -> None:
    """flow(command(q, p), p) = q to round-off over the achievable range, 200 pressures."""
    rng = np.random.default_rng(1)
    worst = 0.0
    for p in np.concatenate(([P_EXHAUST, P_SUPPLY], rng.uniform(P_EXHAUST, P_SUPPLY, 198))):
        lo, hi = iso_model.flow_range(float(p))
        for q in np.linspace(lo, hi, 101):
            u = iso_model.command(float(q), float(p))
            assert iso_model.u_min <= u <= iso_model.u_max
            worst = max(worst, abs(iso_model.flow(u, float(p)) - q))
    assert worst < 1e-17  # kg/s (flows are ~1e-2: relative 1e-15)


def test_round_trip_command_of_flow(iso_model: ValveModel) -> None:
    """command(flow(u, p), p) = u wherever the flow is strictly increasing in u."""
    rng = np.random.default_rng(2)
    ps = rng.uniform(P_EXHAUST * 1.001, P_SUPPLY * 0.999, 200)
    us = rng.uniform(0.0, 10.0, 200)
    worst = 0.0
    for p in ps.tolist():
        for u in us.tolist():
            u_back = iso_model.command(iso_model.flow(u, p), p)
            worst = max(worst, abs(u_back - u))
    assert worst < 1e-9  # V


def test_flat_columns_at_supply_and_exhaust(iso_model: ValveModel) -> None:
    """At p = p_supply no inflow is possible: u ≥ 5 V is a flat run; nearest neutral is 5 V."""
    q5 = iso_model.flow(5.0, P_SUPPLY)
    assert iso_model.flow(9.0, P_SUPPLY) == q5
    assert iso_model.command(q5, P_SUPPLY) == 5.0
    assert iso_model.command_interval(q5, P_SUPPLY) == (5.0, 10.0)
    assert iso_model.command(q5 + 1e-12, P_SUPPLY) == 10.0  # beyond: saturates
    # Same at exhaust pressure for u ≤ 5 V.
    q5e = iso_model.flow(5.0, P_EXHAUST)
    assert iso_model.command(q5e, P_EXHAUST) == 5.0
    assert iso_model.command_interval(q5e, P_EXHAUST) == (0.0, 5.0)


# --------------------------------------------------------------------------- saturation etc.
def test_saturation(iso_model: ValveModel) -> None:
    for p in (1.5e5, 3.0e5, 6.0e5):
        lo, hi = iso_model.flow_range(p)
        assert iso_model.command(hi * 1.0001, p) == 10.0
        assert iso_model.command(1.0, p) == 10.0
        assert iso_model.command(lo * 1.0001, p) == 0.0
        assert iso_model.command(-1.0, p) == 0.0
        assert iso_model.command(hi, p) == pytest.approx(10.0, abs=1e-12)
        assert iso_model.command(lo, p) == pytest.approx(0.0, abs=1e-12)


def test_monotone_in_q(iso_model: ValveModel) -> None:
    for p in (P_EXHAUST, 1.3e5, 3.0e5, 5.55e5, P_SUPPLY):
        lo, hi = iso_model.flow_range(p)
        span = hi - lo
        qs = np.linspace(lo - 0.05 * span, hi + 0.05 * span, 4001)
        us = np.array([iso_model.command(float(q), p) for q in qs])
        assert np.all(np.diff(us) >= 0.0)
        assert us[0] == 0.0 and us[-1] == 10.0


def test_pressure_clamps_to_table(iso_model: ValveModel) -> None:
    assert iso_model.pressure_range == (P_EXHAUST, P_SUPPLY)
    for q in (-0.005, 0.0, 0.003):
        assert iso_model.command(q, 0.5e5) == iso_model.command(q, P_EXHAUST)
        assert iso_model.command(q, 9.0e5) == iso_model.command(q, P_SUPPLY)
    assert iso_model.flow(7.5, 1.0) == iso_model.flow(7.5, P_EXHAUST)
    assert iso_model.flow(2.5, 1e7) == iso_model.flow(2.5, P_SUPPLY)
    assert iso_model.max_flow_in(1e7) == iso_model.max_flow_in(P_SUPPLY)
    # Commands are clamped too.
    assert iso_model.flow(-3.0, 3e5) == iso_model.flow(0.0, 3e5)
    assert iso_model.flow(12.0, 3e5) == iso_model.flow(10.0, 3e5)


def test_command_range_narrower_than_table() -> None:
    """u_min/u_max inside the table: the model is restricted to them, the map unchanged."""
    full = ValveModel(iso_table())
    v = iso_table()
    narrow = ValveModel(ValveParams(table=v.table, u_neutral_v=5.0, u_min_v=1.3, u_max_v=8.7))
    assert (narrow.u_min, narrow.u_max) == (1.3, 8.7)
    for u in (1.3, 2.0, 5.0, 7.77, 8.7):
        assert narrow.flow(u, 3.3e5) == pytest.approx(full.flow(u, 3.3e5), rel=1e-12)
    lo, hi = narrow.flow_range(3.3e5)
    assert hi == pytest.approx(full.flow(8.7, 3.3e5), rel=1e-12)
    assert narrow.command(hi * 1.01, 3.3e5) == 8.7
    assert narrow.command(lo * 1.01, 3.3e5) == 1.3


def test_command_range_wider_than_table() -> None:
    """Table over [2, 8] V, commands [0, 10] V: flow is held flat outside the table."""
    u = np.linspace(2.0, 8.0, 13)
    p = np.array([1.0e5, 7.0e5])
    q = np.outer(u - 5.0, [1e-3, 2e-3])
    m = ValveModel(ValveParams(table=ValveTable(u_v=u, p_pa=p, qm_kg_s=q)))
    assert m.flow(9.5, 1.0e5) == m.flow(8.0, 1.0e5) == pytest.approx(3e-3)
    assert m.command(3e-3, 1.0e5) == pytest.approx(8.0)  # flat [8, 10]: nearest neutral
    assert m.command(3.0001e-3, 1.0e5) == 10.0  # beyond what the valve gives
    assert m.command(-3e-3, 1.0e5) == pytest.approx(2.0)


# --------------------------------------------------------------------------- dead band
def test_dead_band_returns_neutral_and_jumps() -> None:
    m = ValveModel(band_table())
    p = 4.0e5
    leak = m.flow(5.0, p)
    assert m.flow(4.6, p) == leak == m.flow(5.4, p)
    assert m.command(leak, p) == 5.0
    assert m.command_interval(leak, p) == pytest.approx((4.6, 5.4), abs=1e-12)
    # Just beyond the flat level: the band's edge on that side, no creeping through it.
    # Slope beside the band: (0.004 − leak)/0.6 V ≈ 6.7e-3 kg/(s·V).
    up = m.command(leak + 1e-9, p)
    down = m.command(leak - 1e-9, p)
    assert 5.4 < up < 5.4 + 2e-7
    assert 4.6 - 2e-7 < down < 4.6
    assert m.flow(up, p) == pytest.approx(leak + 1e-9, abs=1e-17)
    # Sweep through the band: commands jump from < 4.6 straight to 5.0 then to > 5.4.
    qs = leak + np.linspace(-1e-4, 1e-4, 2001)
    us = np.array([m.command(float(q), p) for q in qs])
    assert np.all(np.diff(us) >= 0.0)
    inside = us[(us > 4.6 + 1e-12) & (us < 5.4 - 1e-12)]
    assert np.all(inside == 5.0)


def test_dead_band_not_containing_neutral() -> None:
    m = ValveModel(band_table(band=(5.2, 5.8)))
    p = 2.0e5
    leak = m.flow(5.5, p)
    assert m.command(leak, p) == pytest.approx(5.2)  # nearest edge to u_neutral = 5 V
    m2 = ValveModel(band_table(band=(4.0001, 4.7), u_neutral=3.0))
    assert m2.command(m2.flow(4.3, p), p) == pytest.approx(4.0001)
    m3 = ValveModel(band_table(u_neutral=7.0))
    assert m3.command(m3.flow(5.0, p), p) == pytest.approx(5.4)


def test_dead_band_varying_with_pressure() -> None:
    """Band [4.6, 5.4] at 1 and 4 bar, [4.9, 5.1] at 7 bar: in between it is [4.9, 5.1]."""
    m = ValveModel(band_table(band_hi_p=0.1))
    p = 5.5e5
    leak = m.flow(5.0, p)
    ua, ub = m.command_interval(leak, p)
    assert (ua, ub) == pytest.approx((4.9, 5.1), abs=1e-12)
    assert m.command(leak, p) == 5.0
    assert 5.1 < m.command(leak + 1e-9, p) < 5.1 + 1e-5


def test_flat_tolerance_for_a_noisy_dead_band() -> None:
    """A measured band that rises by 2e-7 kg/s: with tol = 1e-6 it acts as a dead band."""
    u = np.array([0.0, 4.0, 4.6, 4.8, 5.0, 5.2, 5.4, 6.0, 10.0])
    col = np.array([-0.02, -0.004, 0.0, 0.5e-7, 1.0e-7, 1.5e-7, 2.0e-7, 0.004, 0.02])
    p = np.array([1.0e5, 7.0e5])
    table = ValveTable(u_v=u, p_pa=p, qm_kg_s=np.column_stack([col, col]))
    exact = ValveModel(ValveParams(table=table))
    tol = ValveModel(ValveParams(table=table), flat_tolerance_kg_s=1e-6)
    assert exact.command(0.3e-7, 3e5) == pytest.approx(4.72)  # creeps through the band
    assert tol.command(0.3e-7, 3e5) == 5.0
    assert tol.command(1.9e-7, 3e5) == 5.0
    # Beyond tolerance it leaves the band at its edge, errs by at most tol in flow.
    rng = np.random.default_rng(3)
    for q in rng.uniform(-0.02, 0.02, 500).tolist() + [-1.1e-6, 1.3e-6, 5e-6]:
        uq = tol.command(q, 3e5)
        assert abs(tol.flow(uq, 3e5) - q) <= 1e-6 * (1 + 1e-9)
    assert tol.command(2.0e-7 + 1.0e-6 + 1e-9, 3e5) == pytest.approx(5.4, abs=1e-6)


# --------------------------------------------------------------------------- arrays
def test_vectorised_matches_scalar() -> None:
    rng = np.random.default_rng(4)
    for model in (ValveModel(iso_table()), ValveModel(band_table(band_hi_p=0.1))):
        n = 3000
        p = rng.uniform(0.9e5, 7.5e5, n)
        u = rng.uniform(-1.0, 11.0, n)
        q = model.flow_array(u, p)
        q_scalar = np.array([model.flow(a, b) for a, b in zip(u.tolist(), p.tolist(), strict=True)])
        np.testing.assert_allclose(q, q_scalar, rtol=0, atol=1e-18)
        # Wanted flows: random, exact flat levels, exact nodes, beyond saturation.
        qw = np.concatenate(
            (
                rng.uniform(-0.03, 0.03, n),
                model.flow_array(np.full(50, 5.0), p[:50]),
                model.flow_array(np.full(50, 10.0), p[:50]),
            )
        )
        pw = np.concatenate((p, p[:50], p[:50]))
        uc = model.command_array(qw, pw)
        uc_scalar = np.array(
            [model.command(a, b) for a, b in zip(qw.tolist(), pw.tolist(), strict=True)]
        )
        np.testing.assert_allclose(uc, uc_scalar, rtol=0, atol=1e-12)
    # Broadcasting and shape.
    m = ValveModel(iso_table())
    out = m.command_array(np.zeros((3, 4)), 3e5)
    assert out.shape == (3, 4)
    assert m.flow_array(5.0, [2e5, 3e5]).shape == (2,)


# --------------------------------------------------------------------------- errors
def test_bad_inputs_raise(iso_model: ValveModel) -> None:
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(SampleError):
            iso_model.command(bad, 3e5)
        with pytest.raises(SampleError):
            iso_model.command(0.0, bad)
        with pytest.raises(SampleError):
            iso_model.flow(bad, 3e5)
        with pytest.raises(SampleError):
            iso_model.flow(5.0, bad)
        with pytest.raises(SampleError):
            iso_model.command_array([0.0, bad], 3e5)
        with pytest.raises(SampleError):
            iso_model.flow_array([5.0], [bad])
    with pytest.raises(SampleError):
        iso_model.command(0.0, 0.0)
    with pytest.raises(SampleError):
        iso_model.max_flow_in(-1.0)
    with pytest.raises(ParameterError):
        ValveModel(iso_table(), flat_tolerance_kg_s=-1.0)
    with pytest.raises(ParameterError):
        ValveModel(iso_table().table)  # type: ignore[arg-type]


def test_round_off_decreases_in_the_table_become_flat() -> None:
    """The table validator tolerates −1e-12·max|q| decreases; the model makes them flat."""
    u = np.array([0.0, 4.0, 5.0, 6.0, 10.0])
    col = np.array([-0.01, -1e-5, -1e-5 - 1e-15, 1e-3, 0.01])
    table = ValveTable(u_v=u, p_pa=np.array([1e5, 7e5]), qm_kg_s=np.column_stack([col, col]))
    m = ValveModel(ValveParams(table=table))
    assert m.flow(5.0, 3e5) == m.flow(4.0, 3e5) == -1e-5
    assert m.command(-1e-5, 3e5) == 5.0
    assert m.command_interval(-1e-5, 3e5) == (4.0, 5.0)


# --------------------------------------------------------------------------- cost
def test_cost_per_call(iso_model: ValveModel) -> None:
    """Budget 15 µs per inverse; measured ≈ 1.2 µs (command) and 0.7 µs (flow) on these
    uncorrelated inputs (41 × 25); in a check, where flows and pressures move little from
    one sample to the next, ≈ 0.7 and 0.4 µs (``python -m bench.core_speed``)."""
    rng = np.random.default_rng(5)
    n = 5000
    ps = rng.uniform(1.2e5, 6.8e5, n).tolist()
    qs = rng.uniform(-0.009, 0.02, n).tolist()
    us = rng.uniform(0.0, 10.0, n).tolist()
    best_c = best_f = math.inf
    cmd = iso_model.command
    flw = iso_model.flow
    for _ in range(5):
        t0 = time.perf_counter()
        for q, p in zip(qs, ps, strict=True):
            cmd(q, p)
        t1 = time.perf_counter()
        for u, p in zip(us, ps, strict=True):
            flw(u, p)
        t2 = time.perf_counter()
        best_c = min(best_c, (t1 - t0) / n * 1e6)
        best_f = min(best_f, (t2 - t1) / n * 1e6)
    assert best_c < 15.0
    assert best_f < 15.0


# --------------------------------------------------------------------------- equivalence
def _ref_locate(m: ValveModel, p: float) -> tuple[list[float], list[float], float]:
    """The first implementation's scalar path (a bisection per call, no caches), on the
    model's own precomputed columns: the reference the fast path must equal bit for bit."""
    pp = m._p
    if p <= pp[0]:
        j, w = 0, 0.0
    elif p >= pp[-1]:
        j, w = len(pp) - 1, 0.0
    else:
        j = bisect.bisect_right(pp, p) - 1
        w = (p - pp[j]) * m._inv_dp[j]
    return m._cols[j], m._dcols[j], w


def _ref_flow(m: ValveModel, u: float, p: float) -> float:
    c0, d, w = _ref_locate(m, p)
    uu = m._u
    if u <= uu[0]:
        return c0[0] + w * d[0]
    if u >= uu[-1]:
        return c0[-1] + w * d[-1]
    i = bisect.bisect_right(uu, u) - 1
    a = (u - uu[i]) * m._inv_du[i]
    q0 = c0[i] + w * d[i]
    q1 = c0[i + 1] + w * d[i + 1]
    return q0 + a * (q1 - q0)


def _ref_command(m: ValveModel, q: float, p: float) -> float:
    c0, d, w = _ref_locate(m, p)
    uu, last, tol = m._u, len(m._u) - 1, m.flat_tolerance_kg_s
    q_lo, q_hi = c0[0] + w * d[0], c0[last] + w * d[last]
    if q > q_hi + tol:
        return uu[last]
    if q < q_lo - tol:
        return uu[0]
    if tol == 0.0 and q_lo < q < q_hi:
        lo, hi = 0, last
        while hi - lo > 1:
            mid = (lo + hi) >> 1
            if c0[mid] + w * d[mid] < q:
                lo = mid
            else:
                hi = mid
        qa, qb = c0[lo] + w * d[lo], c0[hi] + w * d[hi]
        if q < qb:
            return uu[lo] + (q - qa) / (qb - qa) * (uu[hi] - uu[lo])
    ua, ub = m.command_interval(q, p)  # flat band (or q on a node): unchanged code
    un = m.u_neutral
    if un <= ua or ub <= ua:
        return ua
    return ub if un >= ub else un


@pytest.mark.parametrize("tol", [0.0, 2e-5])
def test_fast_scalar_path_equals_the_reference(tol: float) -> None:
    """As a check calls them (command, then the flow of that command at the same pressure,
    slowly moving flows and pressures) and at random: the numbers of the first
    implementation exactly, also on exact flat levels and nodes."""
    rng = np.random.default_rng(17)
    for params in (iso_table(), band_table(band_hi_p=0.1), band_table((4.2, 5.6), 4.5)):
        m = ValveModel(params, flat_tolerance_kg_s=tol)
        n = 4000
        walk_q = 0.012 * np.sin(np.cumsum(rng.normal(0.0, 0.02, n)))
        walk_p = 4e5 + 2.5e5 * np.sin(np.cumsum(rng.normal(0.0, 0.01, n)))
        jump_q = rng.uniform(-0.03, 0.03, n)
        jump_p = rng.uniform(0.9e5, 7.5e5, n)
        u_lv = [5.0, 0.0, 10.0] * 30  # neutral (a flat band) and both saturations
        levels = [_ref_flow(m, u, p) for u, p in zip(u_lv, jump_p[:90].tolist(), strict=True)]
        # Flows at command nodes, and each such flow and level right after a flow just
        # above it: the search then starts next to a node, where an exact node flow must
        # still get the reference's segment (and a flat band the band's answer).
        u_nodes = rng.choice(m._u[1:-1], 90).tolist()
        nodes = [_ref_flow(m, u, p) for u, p in zip(u_nodes, jump_p[:90].tolist(), strict=True)]
        exact = levels + nodes
        above = [q + 1e-9 for q in exact]
        pairs = [x for pair in zip(above, exact, strict=True) for x in pair]
        qs = np.concatenate((walk_q, jump_q, exact, pairs)).tolist()
        p_exact = np.tile(jump_p[:90], 2)
        ps = np.concatenate((walk_p, jump_p, p_exact, np.repeat(p_exact, 2))).tolist()
        for q, p in zip(qs, ps, strict=True):
            u = m.command(q, p)
            assert u == _ref_command(m, q, p)
            assert m.flow(u, p) == _ref_flow(m, u, p)
        us = rng.uniform(-1.0, 11.0, n).tolist()
        for u, p in zip(us, ps, strict=False):
            assert m.flow(u, p) == _ref_flow(m, u, p)
