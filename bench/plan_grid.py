"""Where should the commissioning checks be? The calibrated p95 of candidate plans, offline.

On each mismatched plant (absolute sensor, :func:`bench.accuracy._draw`) the study runs one
uncalibrated check at each position of a grid of fractions of the half-stroke and a few
test checks at positions uniform over ±95 % of it. A plan is four grid positions (or, for
a *band*, a grid position drawn within the band per plant, averaged over draws): the
service's own fit (:func:`service.core.commissioning.fit`) of those four checks, then each
test check placed by that calibration (:func:`~service.core.commissioning.calibrated_position`,
the inverse of the fit's model) against the truth. The checks are run once; every plan is
fitted from the same checks, so the plans differ only by where their points are.

It prints a table, writes ``bench/out/plan_grid.json`` and ``plan_grid.png`` (calibrated
p95 against the outer point's position, per family).

    python -m bench.plan_grid               # 12 plants per family, ≈ 4 min on 2 cores
    python -m bench.plan_grid --plants 4    # ≈ 1.5 min
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from bench.accuracy import FAMILIES, HELD_OUT, _draw, _run

GRID = (-0.97, -0.9, -0.8, -0.7, -0.55, -0.4, -0.25, 0.25, 0.4, 0.55, 0.7, 0.8, 0.9, 0.97)
"""Fractions of the half-stroke where each plant gets a check."""
TESTS = 8
"""Test checks per plant, uniform over ±95 % of the half-stroke."""
OUTERS = (0.7, 0.8, 0.9, 0.97)
INNERS = (0.25, 0.4, 0.55)
BANDS: tuple[tuple[str, tuple[float, ...], tuple[float, ...]], ...] = (
    ("outer 90–100 %, inner 40–55 % (the plan before)", (0.9, 0.97), (0.4, 0.55)),
    ("outer 80–90 %, inner 25–40 % (the plan now, 82–92 / 30–50)", (0.8, 0.9), (0.25, 0.4)),
    ("outer 80–90 %, inner 40–55 %", (0.8, 0.9), (0.4, 0.55)),
    ("outer 70–90 %, inner 25–55 %", (0.7, 0.8, 0.9), (0.25, 0.4, 0.55)),
)


def _plant(job: dict[str, Any]) -> dict[str, Any]:
    from service.core.commissioning import point_from_result
    from service.core.params import actuator_from_description
    from service.core.presets import project_config

    rng = np.random.default_rng(job["seed"])
    mp = _draw(job["family"], int(rng.integers(1 << 30)), sensors__position_kind="absolute")
    params = actuator_from_description(mp.description)
    cfg = project_config()
    h = mp.config.cylinder.half_stroke_m
    grid = {}
    for g in GRID:
        r = _run(mp, g * h, int(rng.integers(1 << 30)), cfg, params=params)
        grid[g] = point_from_result(r["result"])
    tests = []
    for _ in range(TESTS):
        r = _run(mp, float(rng.uniform(-0.95, 0.95)) * h, int(rng.integers(1 << 30)), cfg,
                 params=params)  # fmt: skip
        p = point_from_result(r["result"])
        if p is not None:
            tests.append((p, r["true_y"]))
    return {"family": job["family"], "params": params, "grid": grid, "tests": tests}


def _errors(plant: dict[str, Any], plan: tuple[float, ...]) -> list[float] | None:
    """|error| of each test check under the calibration fitted from ``plan``'s checks."""
    from service.core.commissioning import calibrated_position, fit

    pts = [plant["grid"][g] for g in plan if plant["grid"][g] is not None]
    try:
        cal = fit(plant["params"], pts)
    except Exception:  # noqa: BLE001 - a refused fit is a result here
        return None
    return [abs(calibrated_position(cal, plant["params"], p) - y) for p, y in plant["tests"]]


def _p95(plants: list[dict[str, Any]], plan_of: Any) -> tuple[float, dict[str, float], int]:
    errs: dict[str, list[float]] = {}
    refused = 0
    for k, pl in enumerate(plants):
        e = _errors(pl, plan_of(k))
        if e is None:
            refused += 1
            continue
        errs.setdefault(pl["family"], []).extend(e)
    every = [x for v in errs.values() for x in v]
    return (
        float(np.percentile(every, 95)),
        {f: float(np.percentile(v, 95)) for f, v in errs.items()},
        refused,
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--plants", type=int, default=12, help="plants per family")
    ap.add_argument("--seed", type=int, default=303)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--draws", type=int, default=20, help="draws of a band plan")
    ap.add_argument("--out", default="bench/out")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    jobs = [{"family": f, "seed": int(rng.integers(1 << 30))}
            for f in FAMILIES for _ in range(args.plants)]  # fmt: skip
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as ex:
        plants = list(ex.map(_plant, jobs, chunksize=1))
    wall = time.perf_counter() - t0
    n_tests = sum(len(p["tests"]) for p in plants)

    fixed: list[dict[str, Any]] = []
    for o in OUTERS:
        for i in INNERS:
            p95, fam, ref = _p95(plants, lambda _k, o=o, i=i: (-o, -i, i, o))
            fixed.append({"outer": o, "inner": i, "p95_m": p95, "by_family": fam, "refused": ref})
    bands: list[dict[str, Any]] = []
    for label, outer, inner in BANDS:
        vals = []
        for d in range(args.draws):
            r = np.random.default_rng(1000 + d)
            picks = [(r.choice(outer), r.choice(inner), r.choice(inner), r.choice(outer))
                     for _ in plants]  # fmt: skip
            vals.append(_p95(plants, lambda k, picks=picks: (
                -picks[k][0], -picks[k][1], picks[k][2], picks[k][3]))[0])  # fmt: skip
        bands.append({
            "plan": label,
            "p95_mean_m": float(np.mean(vals)),
            "p95_min_m": float(np.min(vals)),
            "p95_max_m": float(np.max(vals)),
        })

    print(f"{len(plants)} plants ({args.plants} per family, absolute sensors), {len(GRID)} "
          f"grid and {TESTS} test checks each ({n_tests} tests), {wall:.0f} s\n")  # fmt: skip
    print("Calibrated p95 (mm) of the plan (−outer, −inner, +inner, +outer): all, per family")
    print(f"{'outer':>6} {'inner':>6} {'all':>7}  " + "  ".join(f"{f:>9}" for f in FAMILIES))
    for row in fixed:
        fams = "  ".join(f"{row['by_family'].get(f, float('nan')) * 1e3:9.3f}" for f in FAMILIES)
        print(f"{row['outer']:6.2f} {row['inner']:6.2f} {row['p95_m'] * 1e3:7.3f}  {fams}"
              + (f"  ({row['refused']} refused)" if row["refused"] else ""))  # fmt: skip
    print(f"\nBands (a grid position drawn within each band per plant; {args.draws} draws)")
    for b in bands:
        print(f"  {b['plan']:<60} p95 {b['p95_mean_m'] * 1e3:.3f} mm "
              f"(draws {b['p95_min_m'] * 1e3:.3f}–{b['p95_max_m'] * 1e3:.3f})")  # fmt: skip
    print(f"({HELD_OUT} is the family held out of the accuracy study's tuning)")

    (out / "plan_grid.json").write_text(json.dumps({
        "seed": args.seed, "plants_per_family": args.plants, "grid": GRID, "tests": n_tests,
        "wall_s": wall, "fixed": fixed, "bands": bands}, indent=1))  # fmt: skip
    _plot(fixed, out / "plan_grid.png")
    print(f"\nwrote {out / 'plan_grid.json'} and {out / 'plan_grid.png'}")
    return 0


def _plot(fixed: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, len(INNERS), figsize=(4.2 * len(INNERS), 4), sharey=True)
    for ax, inner in zip(axs, INNERS, strict=True):
        rows = [r for r in fixed if r["inner"] == inner]
        xs = [float(r["outer"]) * 100 for r in rows]
        ax.plot(xs, [float(r["p95_m"]) * 1e3 for r in rows], "k-o", lw=2, label="all")
        for f, mk in zip(FAMILIES, ("s", "^", "v"), strict=True):
            ys = [float(r["by_family"].get(f, np.nan)) * 1e3 for r in rows]
            ax.plot(xs, ys, f"--{mk}", label=f)
        ax.axhline(0.10, color="r", lw=0.8, ls=":", label="requirement")
        ax.set_title(f"inner points at ±{inner * 100:.0f} %")
        ax.set_xlabel("outer points at ± % of the half-stroke")
        ax.grid(alpha=0.3)
    axs[0].set_ylabel("calibrated p95 |error| (mm)")
    axs[-1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
