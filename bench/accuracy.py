"""Monte-Carlo accuracy study on the simulated plant.

Two studies, on seeded random draws:

* **nominal:** positions uniform over ±22 mm at nominal conditions (fresh noise per
  check). The paper's eq. 50 and eq. 58 (tuned settings), an EKF baseline
  (``service.core.ekf``, same control and excitation as the project's) and the project's
  pycnometer each run on the same plant draw: same position, same seed.
* **sweep:** the error sources of SCENARIO.md drawn at random per check, for the project's
  estimator:
  - pressure noise ×0.3–×3;
  - static sensor offsets ±500 Pa;
  - valve gain ±3 % per valve;
  - dead-volume error ±2 cm³ per side;
  - supply and wall temperature 283–313 K;
  - sample rate 500 Hz–2 kHz;
  - 0–5 % lost samples.

For every check it reports:

- the time from the first valve command until ŷ stays within ±0.25 mm of the plant's
  true position;
- the final error;
- max |F − F0|;
- the piston's true displacement;
- whether the reported 95 % interval covers the truth.

It prints a table, writes ``bench/out/accuracy.json`` and PNG plots of the error against
the position and against each error source.

    python -m bench.accuracy [--nominal 140] [--sweep 200] [--calibrated 50] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

BAND = 0.25e-3
TARGETS = {"time_s": 0.8, "p95_m": 0.10e-3, "force_n": 50.0, "disp_m": 5e-6, "coverage": 0.93}


def _one(job: dict[str, Any]) -> dict[str, Any]:
    from plant_adapter.sim.characterise import describe
    from plant_adapter.sim.config import reference_bench
    from plant_adapter.sim.inprocess import LinkSettings, SimLink
    from service.core.presets import preset
    from service.runner import run_check

    nominal = reference_bench(sample_rate_hz=job.get("sample_rate_hz", 1000.0))
    cfg = nominal.with_changes(**job["plant"]) if job["plant"] else nominal
    link = SimLink(
        cfg,
        y0=job["y0"],
        seed=job["seed"],
        settings=LinkSettings(
            lost_sample_fraction=job.get("lost", 0.0),
            active_integration_dt_s=job.get("substep_s"),
            idle_integration_dt_s=1e-3 if job.get("substep_s") else None,
        ),
        description=describe(cfg, nominal=nominal),
    )
    config = preset(job["preset"], job["form"])
    params = None
    t0 = time.perf_counter()
    cal_info: dict[str, Any] = {}
    if job.get("calibrate"):
        from service.core.calibration import CalibrationPoint, apply_calibration, calibrate
        from service.core.params import actuator_from_description

        enc_cfg = cfg.with_changes(
            sensors__position_kind="incremental", sensors__incremental_offset_m=0.0031
        )
        pts = []
        for k, yc in enumerate((-0.019, 0.001, 0.019)):
            cl = SimLink(
                enc_cfg,
                y0=yc,
                seed=job["seed"] + 17 + k,
                description=describe(enc_cfg, nominal=nominal),
            )
            r = run_check(cl, config, "homing", "cal")
            if r.y_hat_m is None or r.uncertainty_m is None or r.sensor_value_m is None:
                continue
            pts.append(CalibrationPoint(r.y_hat_m, r.uncertainty_m, r.sensor_value_m))
        base_params = actuator_from_description(describe(cfg, nominal=nominal))
        cal = calibrate(pts, base_params.cylinder)
        params, config = apply_calibration(base_params, config, cal)
        cal_info = {
            "cal_ratio_error": cal.ratio_error,
            "cal_sigma_ratio": cal.sigma_ratio,
            "cal_dead_volume_m3": cal.dead_volume_error_m3,
        }
    truth: list[float] = []
    rep = run_check(
        link,
        config,
        "self_check",
        "mc",
        params=params,
        on_step=lambda c: truth.append(link.true_y),
    )
    wall = time.perf_counter() - t0
    tr = rep.trace
    keep = np.asarray(tr["phase"]) <= 2  # baseline, pressurise, excite: until ŷ is final
    t = np.asarray(tr["t"])[keep]
    y_hat = np.asarray(tr["y_hat"])[keep]
    y = np.asarray(truth[: len(tr["t"])])[keep]
    first_cmd = t[0] + 0.1  # the baseline holds for 0.1 s, then the first flow command
    err_t = np.abs(y_hat - y)
    out = np.nonzero(err_t > BAND)[0]
    if rep.y_hat_m is None:
        conv = None
    elif out.size == 0:
        conv = 0.0
    elif out[-1] == len(t) - 1:
        conv = None
    else:
        conv = float(t[out[-1] + 1] - first_cmd)
    err = (
        None if rep.y_hat_m is None or rep.outcome.value == "aborted" else rep.y_hat_m - link.true_y
    )
    covered = None
    if err is not None and rep.uncertainty_m is not None:
        covered = abs(err) <= rep.uncertainty_m
    return {
        **{k: v for k, v in job.items() if k != "plant"},
        **{f"p_{k}": v for k, v in job["plant"].items()},
        "outcome": rep.outcome.value,
        "reason": rep.reason,
        "error_m": err,
        "u95_m": rep.uncertainty_m,
        "covered": covered,
        "time_s": conv,
        "max_abs_force_n": rep.max_abs_force_n,
        "displacement_m": float(np.max(np.abs(y - job["y0"]))) if y.size else 0.0,
        "wall_s": wall,
        **cal_info,
        "sim_s": rep.duration_s,
    }


def _jobs(n_nom: int, n_sweep: int, seed: int, n_cal: int = 0) -> list[dict[str, Any]]:
    rng = np.random.default_rng(seed)
    jobs: list[dict[str, Any]] = []
    for _i in range(n_nom):
        y0 = float(rng.uniform(-0.022, 0.022))
        s = int(rng.integers(1 << 30))
        for name, form in (
            ("tuned", "eq50"),
            ("tuned", "eq58"),
            ("ekf", "eq58"),
            ("project", "eq58"),
        ):
            est = name if name in ("project", "ekf") else form
            jobs.append(
                {
                    "study": "nominal",
                    "estimator": est,
                    "preset": name,
                    "form": form,
                    "y0": y0,
                    "seed": s,
                    "plant": {},
                }
            )
    for _i in range(n_sweep):
        y0 = float(rng.uniform(-0.022, 0.022))
        temp = float(rng.uniform(283.0, 313.0))
        plant = {
            "sensors__pressure_noise_sigma_pa": 300.0
            * float(np.exp(rng.uniform(np.log(0.3), np.log(3.0)))),
            "sensors__offset_p_pa": float(rng.uniform(-500, 500)),
            "sensors__offset_n_pa": float(rng.uniform(-500, 500)),
            "valve_p__gain_error": float(rng.uniform(-0.03, 0.03)),
            "valve_n__gain_error": float(rng.uniform(-0.03, 0.03)),
            "cylinder__dead_volume_p_m3": 2e-5 + float(rng.uniform(-2e-6, 2e-6)),
            "cylinder__dead_volume_n_m3": 2e-5 + float(rng.uniform(-2e-6, 2e-6)),
            "gas__supply_temperature_k": temp,
            "gas__wall_temperature_k": temp,
        }
        jobs.append(
            {
                "study": "sweep",
                "estimator": "project",
                "preset": "project",
                "form": "eq58",
                "y0": y0,
                "seed": int(rng.integers(1 << 30)),
                "plant": plant,
                "sample_rate_hz": float(rng.choice([500.0, 1000.0, 2000.0])),
                "lost": float(rng.uniform(0.0, 0.05)),
            }
        )
    for _i in range(n_cal):
        y0 = float(rng.uniform(-0.022, 0.022))
        sgn = float(rng.choice([-1.0, 1.0]))
        plant = {"valve_p__gain_error": 0.03 * sgn, "valve_n__gain_error": -0.03 * sgn}
        s = int(rng.integers(1 << 30))
        for calib in (False, True):
            jobs.append(
                {
                    "study": "valve ±3 %",
                    "estimator": "project",
                    "preset": "project",
                    "form": "eq58",
                    "y0": y0,
                    "seed": s,
                    "plant": plant,
                    "calibrate": calib,
                }
            )
    return jobs


def _cost(job: dict[str, Any]) -> float:
    """Relative wall time of a job, for scheduling."""
    if job.get("calibrate"):
        return 4.0
    return 1.6 if job["preset"] == "tuned" else 1.0


def _stats(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if r["error_m"] is not None]
    e = np.abs(np.array([r["error_m"] for r in ok])) if ok else np.array([np.nan])
    times = [r["time_s"] for r in ok]
    tt = np.array([x if x is not None else np.inf for x in times]) if times else np.array([np.inf])
    cov = [r["covered"] for r in ok if r["covered"] is not None]
    return {
        "n": len(rows),
        "completed": len(ok),
        "aborted": sum(r["outcome"] == "aborted" for r in rows),
        "time_median_s": float(np.median(tt)),
        "time_p95_s": float(np.percentile(tt, 95)),
        "err_median_m": float(np.median(e)),
        "err_p95_m": float(np.percentile(e, 95)),
        "err_max_m": float(np.max(e)),
        "max_force_n": float(max(r["max_abs_force_n"] for r in rows)),
        "max_disp_m": float(max(r["displacement_m"] for r in rows)),
        "coverage": float(np.mean(cov)) if cov else math.nan,
    }


def _plots(rows: list[dict[str, Any]], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 5))
    for est, mk in (("eq50", "x"), ("eq58", "+"), ("ekf", "s"), ("project", "o")):
        rs = [
            r
            for r in rows
            if r["study"] == "nominal" and r["estimator"] == est and r["error_m"] is not None
        ]
        ax.scatter(
            [r["y0"] * 1e3 for r in rs],
            [r["error_m"] * 1e3 for r in rs],
            marker=mk,
            label=est,
            s=18,
        )
    ax.axhline(0.25, color="r", lw=0.7)
    ax.axhline(-0.25, color="r", lw=0.7)
    ax.set_xlabel("true position (mm)")
    ax.set_ylabel("final error ŷ − y (mm)")
    ax.set_title("nominal conditions: error vs position")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "accuracy_error_vs_position.png", dpi=80)
    plt.close(fig)
    sweep = [r for r in rows if r["study"] == "sweep" and r["error_m"] is not None]
    if not sweep:
        return
    keys = [
        ("p_sensors__pressure_noise_sigma_pa", "pressure noise σ (Pa)"),
        ("p_sensors__offset_p_pa", "offset p_P (Pa)"),
        ("p_valve_p__gain_error", "valve P gain error"),
        ("p_valve_n__gain_error", "valve N gain error"),
        ("p_cylinder__dead_volume_p_m3", "dead volume P (m³)"),
        ("p_gas__supply_temperature_k", "supply temperature (K)"),
        ("sample_rate_hz", "sample rate (Hz)"),
        ("lost", "lost sample fraction"),
        ("y0", "position (m)"),
    ]
    fig, axs = plt.subplots(3, 3, figsize=(13, 10))
    for a, (k, label) in zip(axs.ravel(), keys, strict=True):
        a.scatter([r[k] for r in sweep], [r["error_m"] * 1e3 for r in sweep], s=10)
        a.set_xlabel(label)
        a.set_ylabel("error (mm)")
        a.grid(alpha=0.3)
    fig.suptitle("project estimator, error sources swept (uncalibrated)")
    fig.tight_layout()
    fig.savefig(out / "accuracy_error_vs_sources.png", dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--nominal", type=int, default=140, help="plant draws at nominal conditions")
    ap.add_argument("--sweep", type=int, default=200, help="plant draws with error sources")
    ap.add_argument(
        "--calibrated",
        type=int,
        default=50,
        help="plant draws with ±3 %% differential valve error, uncal. and calibrated",
    )
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--substep",
        type=float,
        default=2e-4,
        help="plant integration step during a check, s (0: the plant's own 0.1 ms); 0.2 ms "
        "gives the same estimates to 1 µm (docs/adapter.md) at 60 %% of the cost",
    )
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", default="bench/out")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = _jobs(args.nominal, args.sweep, args.seed, args.calibrated)
    for j in jobs:
        j["substep_s"] = args.substep if args.substep > 0 else None
    t0 = time.perf_counter()
    # longest jobs first (calibrated draws run four checks), one at a time: no idle tail
    order = sorted(range(len(jobs)), key=lambda i: -_cost(jobs[i]))
    with ProcessPoolExecutor(max_workers=args.workers) as ex:
        done = list(ex.map(_one, [jobs[i] for i in order], chunksize=1))
    rows = [done[order.index(i)] for i in range(len(jobs))]
    wall = time.perf_counter() - t0
    groups = {
        "nominal eq50 (tuned)": [
            r for r in rows if r["study"] == "nominal" and r["estimator"] == "eq50"
        ],
        "nominal eq58 (tuned)": [
            r for r in rows if r["study"] == "nominal" and r["estimator"] == "eq58"
        ],
        "nominal EKF baseline": [
            r for r in rows if r["study"] == "nominal" and r["estimator"] == "ekf"
        ],
        "nominal project": [
            r for r in rows if r["study"] == "nominal" and r["estimator"] == "project"
        ],
        "sweep project (uncal.)": [r for r in rows if r["study"] == "sweep"],
        "±3 % valves, uncal.": [
            r for r in rows if r["study"] == "valve ±3 %" and not r.get("calibrate")
        ],
        "±3 % valves, 3-pt cal.": [
            r for r in rows if r["study"] == "valve ±3 %" and r.get("calibrate")
        ],
    }
    stats = {k: _stats(v) for k, v in groups.items() if v}
    hdr = (
        f"{'group':<24} {'n':>4} {'abort':>5} {'t med (s)':>9} {'t p95 (s)':>9} "
        f"{'err med (mm)':>12} {'err p95 (mm)':>12} {'err max (mm)':>12} {'max|F| (N)':>10} "
        f"{'disp (µm)':>9} {'coverage':>8}"
    )
    print(hdr)
    print("-" * len(hdr))
    for k, s in stats.items():
        print(
            f"{k:<24} {s['n']:>4} {s['aborted']:>5} {s['time_median_s']:>9.2f} "
            f"{s['time_p95_s']:>9.2f} {s['err_median_m'] * 1e3:>12.3f} "
            f"{s['err_p95_m'] * 1e3:>12.3f} {s['err_max_m'] * 1e3:>12.3f} "
            f"{s['max_force_n']:>10.1f} {s['max_disp_m'] * 1e6:>9.2f} {s['coverage']:>8.2f}"
        )
    sim_s = sum(r["sim_s"] for r in rows)
    n_cal = 3 * sum(1 for j in jobs if j.get("calibrate"))
    print(
        f"{len(rows)} checks (+{n_cal} calibration checks), {sim_s:.0f} s simulated, "
        f"wall {wall:.1f} s on {args.workers} workers"
    )
    _plots(rows, out)
    (out / "accuracy.json").write_text(
        json.dumps(
            {
                "targets": TARGETS,
                "wall_s": wall,
                "checks": len(rows),
                "calibration_checks": n_cal,
                "stats": stats,
                "rows": rows,
            },
            indent=1,
            default=str,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
