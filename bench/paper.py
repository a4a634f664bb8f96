"""Reproduce the paper's experiments on the simulated reference bench.

Test 1 (seed §7.1): piston at −10 mm, chambers vented, observer on at t = 0.5 s.
Test 2 (seed §7.2): four positions across the stroke, estimate reset to 0 each time.
Both for eq. 50 and eq. 58, with Table 2's settings exactly and with the
project's tuning. The checks run unguarded (``GuardSettings.enforce=False``) and
for a fixed excitation time so that what each law does to the piston is seen,
not cut short; the guarded service would abort where the table says so.

Writes ``bench/out/paper.json``, a table on stdout, and per setting and form
``test1_<preset>_<form>.png`` (the paper's figs. 5–11) and
``test2_<preset>_<form>.png`` (fig. 12).

    python -m bench.paper [--out bench/out] [--excite-s 5] [--seed 3]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from plant_adapter.sim.config import reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.check import CheckReport
from service.core.observer import ObserverForm
from service.core.presets import preset
from service.runner import run_check

BAND_M = 0.25e-3
TEST1_Y = -10e-3
TEST2_Y = (-15e-3, -5e-3, 5e-3, 15e-3)
BEYOND_Y = (-20e-3, 20e-3)  # reported, not part of the paper's test
REQ = {
    "test1_conv_s": 2.0,
    "test2_conv_s": 3.0,
    "steady_m": 0.25e-3,
    "force_n": 70.0,
    "disp_m": 10e-6,
}


def run_case(
    preset_name: str,
    form: ObserverForm,
    y0: float,
    seed: int,
    excite_s: float,
    baseline_s: float = 0.5,
) -> tuple[dict[str, Any], CheckReport, np.ndarray]:
    cfg = preset(preset_name, form)
    cfg = cfg.with_(
        baseline_s=baseline_s,
        stop_on_convergence=False,
        max_excite_s=excite_s,
        restore=False,
        guards=replace(cfg.guards, enforce=False, timeout_s=excite_s + 10.0),
    )
    link = SimLink(reference_bench(), y0=y0, seed=seed)
    truth: list[float] = []
    rep = run_check(
        link,
        cfg,
        "self_check",
        check_id=f"{preset_name}-{form}-{y0 * 1e3:+.0f}",
        on_step=lambda c: truth.append(link.true_y),
    )
    tr = rep.trace
    t = np.asarray(tr["t"]) - tr["t"][0]
    y_hat = np.asarray(tr["y_hat"])
    y = np.asarray(truth)
    err = y_hat - y
    act = t >= baseline_s
    t_end = t[-1]
    outside = np.nonzero(act & (np.abs(err) > BAND_M))[0]
    if outside.size == 0:
        conv: float | None = 0.0
    elif outside[-1] == len(t) - 1:
        conv = None
    else:
        conv = float(t[outside[-1] + 1] - baseline_s)
    last = t >= t_end - 1.0
    f = np.asarray(tr["force_n"])
    f0 = float(np.mean(f[t < baseline_s]))
    m = {
        "preset": preset_name,
        "form": form,
        "y_true_m": float(y[0]),
        "convergence_s": conv,
        "steady_error_max_m": float(np.max(np.abs(err[last]))),
        "steady_error_mean_m": float(np.mean(err[last])),
        "max_abs_force_n": float(np.max(np.abs(f[act] - f0))),
        "max_displacement_m": float(np.max(np.abs(y - y[0]))),
        "guard_would_abort": rep.max_abs_force_n > 0.9 * 120.0,
    }
    return m, rep, y


def _fig_test1(rep: CheckReport, truth: np.ndarray, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = rep.trace
    t = np.asarray(tr["t"]) - tr["t"][0]
    y_hat = np.asarray(tr["y_hat"]) * 1e3
    fig, ax = plt.subplots(4, 2, figsize=(13, 12))
    a = ax.ravel()
    a[0].plot(t, y_hat, label="ŷ")
    a[0].plot(t, truth * 1e3, "k--", label="y (truth)")
    a[0].set_title("Fig. 5: estimate of the piston position (mm)")
    a[0].legend()
    a[1].plot(t, y_hat - truth * 1e3)
    a[1].axhline(0.25, color="r", lw=0.8)
    a[1].axhline(-0.25, color="r", lw=0.8)
    a[1].set_ylim(-1, 1)
    a[1].set_title("Fig. 6: estimation error, zoom (mm)")
    a[2].plot(t, np.asarray(tr["p_t"]) / 1e5, label="p_T")
    a[2].plot(t, np.asarray(tr["p_t_d"]) / 1e5, "k--", label="p_T^d")
    a[2].set_title("Fig. 7: mean pressure tracking (bar)")
    a[2].legend()
    f = np.asarray(tr["force_n"])
    a[3].plot(t, f - f[0])
    a[3].set_title("Fig. 8: pneumatic force F − F0 (N)")
    a[4].plot(t, np.asarray(tr["dforce_dt"]) / 1e3)
    a[4].set_title("Fig. 9: dF/dt (kN/s)")
    a[5].plot(t, np.asarray(tr["dpt_dt"]) / 1e5)
    a[5].set_title("Fig. 10: dp_T/dt (bar/s)")
    a[6].plot(t, tr["criterion_n"], label="(q̂_A² − q̂_T²)/q_ref²")
    a6 = a[6].twinx()
    a6.plot(t, y_hat, "C1", lw=0.8)
    a[6].set_title("Fig. 11: observability criterion (blue) vs ŷ in mm (orange)")
    a[7].plot(t, np.asarray(tr["u_p"]), lw=0.8, label="u_P")
    a[7].plot(t, np.asarray(tr["u_n"]), lw=0.8, label="u_N")
    a[7].set_title("valve commands (V)")
    a[7].legend()
    for x in a:
        x.grid(alpha=0.3)
        x.set_xlabel("t (s)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _fig_test2(runs: list[tuple[CheckReport, np.ndarray]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 1, figsize=(11, 5))
    offset = 0.0
    for rep, truth in runs:
        t = np.asarray(rep.trace["t"]) - rep.trace["t"][0] + offset
        ax.plot(t, np.asarray(rep.trace["y_hat"]) * 1e3, "C0")
        ax.plot(t, truth * 1e3, "k--")
        offset = t[-1] + 0.5
    ax.set_title(f"Fig. 12: successive estimations (ŷ blue, truth dashed), mm — {title}")
    ax.set_xlabel("t (s, runs concatenated)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _s(v: float | None, scale: float = 1.0, fmt: str = ".2f") -> str:
    return "never" if v is None else format(v * scale, fmt)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default="bench/out")
    ap.add_argument("--excite-s", type=float, default=5.0)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--presets", default="paper,tuned")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    wall0 = time.perf_counter()
    forms: tuple[ObserverForm, ...] = ("eq50", "eq58")
    for pname in args.presets.split(","):
        for form in forms:
            m, rep, truth = run_case(pname, form, TEST1_Y, args.seed, args.excite_s)
            m["test"] = 1
            rows.append(m)
            _fig_test1(
                rep, truth, out / f"test1_{pname}_{form}.png", f"Test 1, {pname} settings, {form}"
            )
            runs = []
            for k, y0 in enumerate(TEST2_Y):
                m2, rep2, truth2 = run_case(pname, form, y0, args.seed + 1 + k, args.excite_s)
                m2["test"] = 2
                rows.append(m2)
                runs.append((rep2, truth2))
            _fig_test2(runs, out / f"test2_{pname}_{form}.png", f"{pname}, {form}")
            for k, y0 in enumerate(BEYOND_Y):
                m3, _, _ = run_case(pname, form, y0, args.seed + 11 + k, args.excite_s)
                m3["test"] = "2+"
                rows.append(m3)
    wall = time.perf_counter() - wall0

    hdr = (
        f"{'test':>4} {'preset':<6} {'form':<5} {'y (mm)':>7} {'conv (s)':>8} "
        f"{'steady max (mm)':>15} {'steady mean (mm)':>16} {'max|F| (N)':>10} "
        f"{'max disp (µm)':>13}  verdict"
    )
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        lim = REQ["test1_conv_s"] if r["test"] == 1 else REQ["test2_conv_s"]
        ok = (
            r["convergence_s"] is not None
            and r["convergence_s"] <= lim
            and r["steady_error_max_m"] <= REQ["steady_m"]
            and r["max_abs_force_n"] <= REQ["force_n"]
            and r["max_displacement_m"] <= REQ["disp_m"]
        )
        r["meets_issue_targets"] = ok
        print(
            f"{r['test']:>4} {r['preset']:<6} {r['form']:<5} {r['y_true_m'] * 1e3:>7.1f} "
            f"{_s(r['convergence_s']):>8} {r['steady_error_max_m'] * 1e3:>15.3f} "
            f"{r['steady_error_mean_m'] * 1e3:>16.3f} {r['max_abs_force_n']:>10.1f} "
            f"{r['max_displacement_m'] * 1e6:>13.1f}  {'meets' if ok else 'short'}"
        )
    print(f"wall time {wall:.1f} s; figures and JSON in {out}/")
    (out / "paper.json").write_text(
        json.dumps(
            {
                "targets": REQ,
                "band_m": BAND_M,
                "excite_s": args.excite_s,
                "wall_s": wall,
                "rows": rows,
            },
            indent=2,
            default=lambda x: None if isinstance(x, float) and math.isnan(x) else x,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
