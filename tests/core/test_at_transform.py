"""The paper's equations against hand-derived values."""

from __future__ import annotations

import numpy as np
import pytest

from service.core import at_transform as at

S = 7.238e-3
V0 = S * 0.025 + 2e-5
KRT = 1.2 * 287.0 * 293.15


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def test_det_and_inverse_identity() -> None:
    for y in (-0.025, -0.01, 0.0, 0.013, 0.025):
        lam = at.at_matrix(y, S, V0)
        vp, vn = V0 + S * y, V0 - S * y
        # eq. 16 carries V0 in front: det Λ = V0² · 2/(V_P V_N); eq. 17 drops one V0.
        assert np.linalg.det(lam) == pytest.approx(V0**2 * 2.0 / (vp * vn), rel=1e-12)
        inv = np.array([[vp, vp], [-vn, vn]]) / (2 * V0)  # eq. 24's matrix
        np.testing.assert_allclose(lam @ inv, np.eye(2), atol=1e-12)


def test_forward_inverse_round_trip(rng: np.random.Generator) -> None:
    q = rng.normal(0, 3e-3, size=(2, 100))
    y = rng.uniform(-0.025, 0.025, size=100)
    qa, qt = at.at_transform(q[0], q[1], y, S, V0)
    qp, qn = at.at_inverse(qa, qt, y, S, V0)
    np.testing.assert_allclose(qp, q[0], rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(qn, q[1], rtol=1e-12, atol=1e-18)


def test_eq26_matches_direct_composition(rng: np.random.Generator) -> None:
    """q = Λ(y) Λ(ŷ)⁻¹ q̂ computed with matrices equals the closed form of eq. 26."""
    for _ in range(50):
        y, y_hat = rng.uniform(-0.025, 0.025, size=2)
        qah, qth = rng.normal(0, 3e-3, size=2)
        qp, qn = at.at_inverse(qah, qth, y_hat, S, V0)
        direct = at.at_matrix(y, S, V0) @ np.array([qp, qn])
        qa, qt = at.actual_virtual_flows(qah, qth, y, y_hat, S, V0)
        np.testing.assert_allclose([qa, qt], direct, rtol=1e-10, atol=1e-15)


def test_zero_error_passes_flows_through() -> None:
    qa, qt = at.actual_virtual_flows(1e-3, 2e-3, 0.01, 0.01, S, V0)
    assert (qa, qt) == pytest.approx((1e-3, 2e-3), rel=1e-14)


def test_eq18_19_pressurisation_flow_does_not_change_force() -> None:
    """With y known, q_T alone raises both pressures without a force (eqs. 18, 19)."""
    y = -0.01
    qp, qn = at.at_inverse(0.0, 4e-3, y, S, V0)
    vp, vn = V0 + S * y, V0 - S * y
    dpp, dpn = KRT * qp / vp, KRT * qn / vn  # eq. 1 at v = 0
    assert S * (dpp - dpn) == pytest.approx(0.0, abs=1e-9)
    b1, b2 = at.b_coefficients(KRT, S, V0)
    assert 0.5 * (dpp + dpn) == pytest.approx(b2 * 4e-3, rel=1e-12)
    _, dpt = at.zero_speed_model(0.0, 4e-3, b1, b2)
    assert dpt == pytest.approx(b2 * 4e-3)


def test_w_from_derivatives_equals_eq31(rng: np.random.Generator) -> None:
    """W computed from the zero-speed model's derivatives (eq. 30) equals eq. 31."""
    b1, b2 = at.b_coefficients(KRT, S, V0)
    for _ in range(50):
        y, y_hat = rng.uniform(-0.024, 0.024, size=2)
        qah, qth = rng.normal(0, 3e-3, size=2)
        qa, qt = at.actual_virtual_flows(qah, qth, y, y_hat, S, V0)
        df, dpt = at.zero_speed_model(qa, qt, b1, b2)
        w = at.virtual_measurement_w(df, dpt, qah, qth, b1, b2)
        w31 = at.w_model(y_hat - y, y, qah, qth, S, V0)
        assert w == pytest.approx(w31, rel=1e-8, abs=1e-30)
        # eq. 31: W = ȳ · (positive): the sign of W is the sign of the error (eq. 51)
        if abs(qah) != abs(qth):
            assert np.sign(w) == np.sign(y_hat - y)


def test_observability_criterion_and_j31() -> None:
    assert at.observability_criterion(1e-3, 1e-3) == 0.0
    assert at.observability_criterion(0.0, 2e-3) == pytest.approx(-4e-6)
    # J31 (eq. 35) vs a finite difference of eq. 31 in y at fixed ŷ
    y, y_hat, qa, qt = 0.004, -0.006, 1e-3, 3e-3
    h = 1e-7
    fd = (
        at.w_model(y_hat - (y + h), y + h, qa, qt, S, V0)
        - at.w_model(y_hat - (y - h), y - h, qa, qt, S, V0)
    ) / (2 * h)
    assert at.observability_jacobian_j31(y_hat, y, qa, qt, S, V0) == pytest.approx(fd, rel=1e-5)
    # eq. 39 never vanishes inside the stroke: J31 < 0 whenever q̂_A² ≠ q̂_T²
    ys = np.linspace(-0.025, 0.025, 51)
    assert np.all(at.observability_jacobian_j31(ys[:, None], ys[None, :], qa, qt, S, V0) < 0)
