"""PNG plots of a check: estimate, pressures, force, observability criterion.

Drawn with matplotlib's object-oriented API (a :class:`~matplotlib.figure.Figure` of its
own on an Agg canvas, no pyplot and so no global figure state): threads may render at once.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .core.check import CheckReport

__all__ = ["plot_check", "render_check_png"]


def plot_check(
    report: CheckReport,
    path: Path,
    truth: Sequence[float] | None = None,
    title: str | None = None,
) -> Path:
    """Four stacked panels sharing the time axis, written to ``path``; returns ``path``."""
    png = render_check_png(report, truth, title)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(png)
    return path


def render_check_png(
    report: CheckReport,
    truth: Sequence[float] | None = None,
    title: str | None = None,
) -> bytes:
    """The PNG bytes of :func:`plot_check`'s figure (thread-safe: no pyplot state)."""
    tr = report.trace
    t = np.asarray(tr["t"]) - (tr["t"][0] if tr["t"] else 0.0)
    fig = Figure(figsize=(9, 10))
    ax = fig.subplots(4, 1, sharex=True)
    ax[0].plot(t, np.asarray(tr["y_hat"]) * 1e3, label="ŷ (estimate)")
    if truth is not None and len(truth) == len(t):
        ax[0].plot(t, np.asarray(truth) * 1e3, "k--", lw=1, label="y (plant truth)")
    if report.y_hat_m is not None:
        ax[0].axhline(report.y_hat_m * 1e3, color="C2", lw=0.8, label="final estimate")
    ax[0].set_ylabel("position (mm)")
    ax[0].legend(loc="best", fontsize=8)
    ax[1].plot(t, np.asarray(tr["p_p"]) / 1e5, lw=0.8, label="p_P")
    ax[1].plot(t, np.asarray(tr["p_n"]) / 1e5, lw=0.8, label="p_N")
    ax[1].plot(t, np.asarray(tr["p_t_d"]) / 1e5, "k--", lw=0.8, label="p_T^d")
    ax[1].set_ylabel("pressure (bar abs)")
    ax[1].legend(loc="best", fontsize=8)
    f = np.asarray(tr["force_n"])
    ax[2].plot(t, f - (f[0] if f.size else 0.0), lw=0.8)
    ax[2].set_ylabel("F − F0 (N)")
    ax[3].plot(t, tr["criterion_n"], lw=0.8)
    ax[3].set_ylabel("(q̂_A² − q̂_T²)/q_ref²")
    ax[3].set_xlabel("time (s)")
    for a in ax:
        a.grid(alpha=0.3)
    outcome = report.outcome.value
    ax[0].set_title(title or f"check {report.check_id} ({report.kind}): {outcome} {report.reason}")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return buf.getvalue()
