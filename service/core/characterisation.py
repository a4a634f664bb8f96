"""Rebuild a valve's flow table (paper §2.3) from a characterisation run.

A characterisation run holds the chamber (or a regulated reservoir) at a pressure, steps
the command and reads a flow meter, over a grid of (u, p), often several times per cell.
:func:`table_from_run` turns those raw (u, p, q) samples into the table of the actuator
description:

- one cell per distinct commanded (u, p), averaged;
- cells the run missed filled by interpolation along u;
- each pressure column made non-decreasing in u by pool-adjacent-violators, the
  least-squares monotone fit: a valve passes more flow into the chamber the higher its
  command, and the inverse model needs it.

Deploying a rebuilt table removes the valves' own gain errors from the estimate, which is
the calibration that no standstill check can do alone.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from .errors import ParameterError
from .params import ValveTable

__all__ = ["table_from_run", "isotonic_increasing"]

FloatArray = NDArray[np.float64]


def isotonic_increasing(
    y: Sequence[float] | FloatArray, w: Sequence[float] | FloatArray | None = None
) -> FloatArray:
    """Least-squares non-decreasing fit of ``y`` (pool adjacent violators)."""
    vals = [float(v) for v in y]
    wts = [1.0] * len(vals) if w is None else [float(v) for v in w]
    blocks: list[list[float]] = []  # [mean, weight, count]
    for v, wt in zip(vals, wts, strict=True):
        blocks.append([v, wt, 1.0])
        while len(blocks) > 1 and blocks[-2][0] > blocks[-1][0]:
            m2, w2, n2 = blocks.pop()
            m1, w1, n1 = blocks.pop()
            blocks.append([(m1 * w1 + m2 * w2) / (w1 + w2), w1 + w2, n1 + n2])
    out: list[float] = []
    for m, _, n in blocks:
        out.extend([m] * int(n))
    return np.asarray(out, dtype=np.float64)


def table_from_run(
    u: Sequence[float] | FloatArray,
    p: Sequence[float] | FloatArray,
    q: Sequence[float] | FloatArray,
    decimals_u: int = 4,
    decimals_p: int = 0,
) -> ValveTable:
    """The valve table of a characterisation run's samples.

    Parameters
    ----------
    u, p, q : sequences of equal length
        Command (V), chamber pressure (Pa abs) and measured flow into the chamber (kg/s)
        of every sample; the commanded grid values are recovered by rounding to
        ``decimals_u`` / ``decimals_p``.

    Raises
    ------
    ParameterError
        Mismatched lengths, non-finite samples, fewer than 2 distinct commands or
        pressures, or a pressure column with no sample at all.
    """
    ua, pa, qa = (np.asarray(x, dtype=np.float64) for x in (u, p, q))
    if not (ua.shape == pa.shape == qa.shape) or ua.ndim != 1:
        raise ParameterError("u, p and q must be 1-D and of equal length")
    if not (np.all(np.isfinite(ua)) and np.all(np.isfinite(pa)) and np.all(np.isfinite(qa))):
        raise ParameterError("the run contains a non-finite sample")
    ur, pr = np.round(ua, decimals_u), np.round(pa, decimals_p)
    u_axis, ui = np.unique(ur, return_inverse=True)
    p_axis, pi = np.unique(pr, return_inverse=True)
    if u_axis.size < 2 or p_axis.size < 2:
        raise ParameterError("a run needs at least 2 distinct commands and 2 pressures")
    sums = np.zeros((u_axis.size, p_axis.size))
    counts = np.zeros_like(sums)
    np.add.at(sums, (ui, pi), qa)
    np.add.at(counts, (ui, pi), 1.0)
    table = np.full_like(sums, np.nan)
    seen = counts > 0
    table[seen] = sums[seen] / counts[seen]
    for j in range(p_axis.size):
        col, have = table[:, j], seen[:, j]
        if not np.any(have):
            raise ParameterError(f"no sample at p = {p_axis[j]:.0f} Pa")
        if not np.all(have):
            col[~have] = np.interp(u_axis[~have], u_axis[have], col[have])
        table[:, j] = isotonic_increasing(col, np.maximum(counts[:, j], 1.0))
    return ValveTable(u_v=u_axis, p_pa=p_axis, qm_kg_s=table)
