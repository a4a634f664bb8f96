"""The A-T transformation and the zero-speed model (paper §3–§5).

Positions here are *centred*: ``y`` is measured from the point ``y_c`` where
``V_P = V_N`` (``y_c = 0`` for equal dead volumes, see
:class:`service.core.params.CylinderParams`), so that ``V_P = V0 + S·y`` and
``V_N = V0 − S·y`` exactly as in eq. 2. Every function broadcasts over numpy
arrays and also takes plain floats.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "at_matrix",
    "at_transform",
    "at_inverse",
    "actual_virtual_flows",
    "b_coefficients",
    "zero_speed_model",
    "observability_criterion",
    "virtual_measurement_w",
    "w_model",
    "observability_jacobian_j31",
]

Num = TypeVar("Num", float, NDArray[np.float64])


def at_matrix(y: float, s: float, v0: float) -> NDArray[np.float64]:
    r"""The A-T transformation matrix Λ(y) (eq. 16).

    .. math:: \Lambda(y) = V_0 \begin{bmatrix} 1/V_P & -1/V_N \\ 1/V_P & 1/V_N \end{bmatrix},
              \quad \det\Lambda = 2V_0/(V_P V_N) \ne 0 \ (eq. 17)
    """
    vp, vn = v0 + s * y, v0 - s * y
    m: NDArray[np.float64] = v0 * np.array([[1.0 / vp, -1.0 / vn], [1.0 / vp, 1.0 / vn]])
    return m


def at_transform(q_p: Num, q_n: Num, y: Num, s: float, v0: float) -> tuple[Num, Num]:
    """Active and pressurisation flows (q_A, q_T) from chamber flows at position y (eq. 15)."""
    vp, vn = v0 + s * y, v0 - s * y
    return v0 * (q_p / vp - q_n / vn), v0 * (q_p / vp + q_n / vn)


def at_inverse(q_a: Num, q_t: Num, y_hat: Num, s: float, v0: float) -> tuple[Num, Num]:
    """Chamber flows (q_P, q_N) that realise (q̂_A, q̂_T) if y = ŷ (eq. 24)."""
    vp, vn = v0 + s * y_hat, v0 - s * y_hat
    return vp * (q_a + q_t) / (2.0 * v0), vn * (q_t - q_a) / (2.0 * v0)


def actual_virtual_flows(
    q_a_hat: Num, q_t_hat: Num, y: Num, y_hat: Num, s: float, v0: float
) -> tuple[Num, Num]:
    """The flows (q_A, q_T) the plant really receives when (q̂_A, q̂_T) are applied at ŷ (eq. 26).

    With ȳ = ŷ − y (eq. 27)::

        q_A = q̂_A + ȳ (S V0 q̂_T − S² y q̂_A) / (V_P V_N)
        q_T = q̂_T + ȳ (S V0 q̂_A − S² y q̂_T) / (V_P V_N)
    """
    e = y_hat - y
    vpvn = (v0 + s * y) * (v0 - s * y)
    q_a = q_a_hat + e * (s * v0 * q_t_hat - s * s * y * q_a_hat) / vpvn
    q_t = q_t_hat + e * (s * v0 * q_a_hat - s * s * y * q_t_hat) / vpvn
    return q_a, q_t


def b_coefficients(krt: float, s: float, v0: float) -> tuple[float, float]:
    """B1 = k r T S / V0 (N/kg) and B2 = k r T / (2 V0) (Pa/kg) of eq. 21."""
    return krt * s / v0, krt / (2.0 * v0)


def zero_speed_model(q_a: Num, q_t: Num, b1: float, b2: float) -> tuple[Num, Num]:
    """dF_pneu/dt = B1 q_A and dp_T/dt = B2 q_T at v = 0 (eq. 22, with eq. 26: eq. 29)."""
    return b1 * q_a, b2 * q_t


def observability_criterion(q_a_hat: Num, q_t_hat: Num) -> Num:
    """q̂_A² − q̂_T² (eq. 38); y is locally weakly observable iff it is non-zero (eq. 41)."""
    return q_a_hat * q_a_hat - q_t_hat * q_t_hat


def virtual_measurement_w(
    dforce_dt: Num, dpt_dt: Num, q_a_hat: Num, q_t_hat: Num, b1: float, b2: float
) -> Num:
    """The virtual measurement W from measured derivatives (eq. 30).

    ``W = (Ḟ q̂_T / B1 − ṗ_T q̂_A / B2)(q̂_T² − q̂_A²)``, in (kg/s)⁴ when computed in SI.
    """
    return (dforce_dt * q_t_hat / b1 - dpt_dt * q_a_hat / b2) * (q_t_hat**2 - q_a_hat**2)


def w_model(y_err: Num, y: Num, q_a_hat: Num, q_t_hat: Num, s: float, v0: float) -> Num:
    """W as the model predicts it: ȳ · S V0 / (V_P V_N) · (q̂_T² − q̂_A²)² (eq. 31)."""
    vpvn = (v0 + s * y) * (v0 - s * y)
    return y_err * s * v0 / vpvn * (q_t_hat**2 - q_a_hat**2) ** 2


def observability_jacobian_j31(
    y_hat: Num, y: Num, q_a_hat: Num, q_t_hat: Num, s: float, v0: float
) -> Num:
    """J31 = ∂W/∂y (eq. 35); non-zero iff the system is locally weakly observable (eq. 36)."""
    vpvn = (v0 + s * y) * (v0 - s * y)
    return (
        -s
        * v0
        * (q_t_hat**2 - q_a_hat**2) ** 2
        * (v0**2 + y**2 * s**2 - 2.0 * y_hat * y * s**2)
        / vpvn**2
    )
