"""Monte-Carlo study on plants the service has never seen: intervals, decisions, leaks.

Every plant is drawn by :func:`plant_adapter.sim.mismatch.draw_plant` from a cylinder
family and described as an integrator would (tables from other valve instances, dead
volumes off by up to 10 %, sensors, temperatures and heat exchange unknown). Families
``reference`` (100/28/50 mm) and ``c63`` (63/20/80 mm) are the ones the settings were
chosen on; ``c80`` (80/25/100 mm) is held out of every tuning.

Studies, on seeded draws (``--seed``):

* **conditions** — uncalibrated checks at positions uniform over ±95 % of the stroke, one
  row per condition (all error sources; each source alone; 500 Hz, 2 kHz, 5 % lost
  samples; a 2 l/min leak; the exact description, the named case): error, 95 % interval,
  coverage, and the worst ``|error|/u95`` of an ok check;
* **self-calibration** — per plant, the service's commissioning plan
  (:mod:`service.core.commissioning`: four checks; for an encoder the outer two anchored
  at marked end stops), the service's own fit, then checks elsewhere: calibrated errors
  and coverage;
* **decisions** — on each self-calibrated plant with an absolute sensor: healthy sensors
  (false FAULT) and sensors biased by 0.5, 1 and 2 mm (missed FAULT); leaks of 1, 2 and
  5 l/min (at the check's 2 bar) in one chamber (detected) and none (false alarm);
  the same decisions uncalibrated, for comparison;
* **validity** — plants the model does not describe (a 20 l/min leak, a gas 40 K off the
  wall, a piston creeping at 1 mm/s with the motion guard off): ok, fault or model invalid.

It prints the tables, writes ``bench/out/accuracy.json`` and PNG figures, and says for
each requirement of issue 12 whether it was met, with the measured figure.

    python -m bench.accuracy --quick      # ≈ 1–2 min on 2 cores
    python -m bench.accuracy              # the full study (≥ 500 checks), a few minutes
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, Literal

import numpy as np

FAMILIES = ("reference", "c63", "c80")
HELD_OUT = "c80"
BIASES_M = (0.5e-3, 1.0e-3, 2.0e-3)
LEAKS_L_MIN = (1.0, 2.0, 5.0)
CONDITIONS = (
    "all sources",
    "valves only",
    "dead volumes only",
    "sensors only",
    "thermal only",
    "500 Hz",
    "2 kHz",
    "5 % lost samples",
    "leak 2 l/min",
    "exact description",
)
MUSTS = {
    "coverage_uncalibrated": 0.95,
    "coverage_calibrated": 0.95,
    "p95_calibrated_m": 0.10e-3,
    "false_fault": 0.01,
    "missed_1mm": 0.05,
    "leak2_detected": 0.95,
    "leak_false_alarm": 0.01,
    "worst_ok_ratio": 2.0,
}


# --------------------------------------------------------------------------- plants
def _mismatch(condition: str) -> tuple[Any, dict[str, Any]]:
    """The Mismatch and plant changes of a condition."""
    from plant_adapter.sim.mismatch import DEFAULT_MISMATCH, Mismatch, ValveType

    m = DEFAULT_MISMATCH
    quiet = Mismatch(
        dead_volume_tolerance_rel=0.0,
        sensor_offset_pa=0.0,
        sensor_span_rel=0.0,
        sensor_drift_pa_s=0.0,
        noise_pa=(300.0, 300.0),
        supply_temperature_k=(293.15, 293.15),
        wall_temperature_k=(293.15, 293.15),
        gas_start_k=0.0,
        heat_transfer_w_m2k=(20.0, 20.0),
    )
    valves_off = ValveType(
        gain_spread=0.0,
        edge_spread=0.0,
        null_offset_spread_v=0.0,
        hysteresis_max_v=0.0,
        neutral_gain_spread=0.0,
        leakage_spread=0.0,
    )
    changes: dict[str, Any] = {}
    if condition == "valves only":
        return dataclasses.replace(quiet), {"valve_type": ValveType()}
    if condition == "dead volumes only":
        return dataclasses.replace(quiet, dead_volume_tolerance_rel=0.10), {
            "valve_type": valves_off
        }
    if condition == "sensors only":
        return dataclasses.replace(
            quiet,
            sensor_offset_pa=m.sensor_offset_pa,
            sensor_span_rel=m.sensor_span_rel,
            sensor_drift_pa_s=m.sensor_drift_pa_s,
            noise_pa=m.noise_pa,
        ), {"valve_type": valves_off}
    if condition == "thermal only":
        return dataclasses.replace(
            quiet,
            supply_temperature_k=m.supply_temperature_k,
            wall_temperature_k=m.wall_temperature_k,
            gas_start_k=m.gas_start_k,
            heat_transfer_w_m2k=m.heat_transfer_w_m2k,
        ), {"valve_type": valves_off}
    if condition == "500 Hz":
        changes["sample_rate_hz"] = 500.0
    elif condition == "2 kHz":
        changes["sample_rate_hz"] = 2000.0
    return m, changes


def _draw(family: str, seed: int, condition: str = "all sources", **changes: Any) -> Any:
    """A mismatched plant (``MismatchedPlant``) of ``family`` under ``condition``."""
    from plant_adapter.sim.config import LeakConfig
    from plant_adapter.sim.mismatch import FAMILIES as FAM
    from plant_adapter.sim.mismatch import draw_plant

    mm, extra = _mismatch(condition)
    fam = FAM[family]
    vt = extra.pop("valve_type", None)
    if vt is not None:
        fam = dataclasses.replace(fam, valve_type=vt)
    leaks = changes.pop("leaks", None)
    return draw_plant(fam, seed, mm, leaks=leaks or LeakConfig(), **extra, **changes)


def _link(mp: Any, y0: float, seed: int, lost: float = 0.0) -> Any:
    from plant_adapter.sim.inprocess import LinkSettings, SimLink

    return SimLink(
        mp.config,
        y0=y0,
        seed=seed,
        description=mp.description,
        settings=LinkSettings(
            lost_sample_fraction=lost, active_integration_dt_s=2e-4, idle_integration_dt_s=1e-3
        ),
    )


def _run(
    mp: Any,
    y0: float,
    seed: int,
    config: Any,
    params: Any = None,
    lost: float = 0.0,
    disturbance: Callable[[Any], None] | None = None,
) -> dict[str, Any]:
    """One check; its result object, the truth and the wall time."""
    from datetime import UTC, datetime

    from service.core.results import CheckResult
    from service.runner import run_check

    link = _link(mp, y0, seed, lost)
    if disturbance is not None:
        link._disturbance = disturbance  # noqa: SLF001 - the bench pushes the piston
    kind: Literal["homing", "self_check"] = (
        "homing" if mp.config.sensors.position_kind == "incremental" else "self_check"
    )
    t0 = time.perf_counter()
    rep = run_check(link, config, kind, f"b{seed}", params=params)
    now = datetime.now(UTC)
    res = CheckResult.from_report(
        rep, now, now, calibrated=bool(config.estimator == "pycnometer"
                                       and config.pycnometer.calibrated),
    ).to_json()  # fmt: skip
    err = None if res["y_hat_m"] is None else res["y_hat_m"] - link.true_y
    return {
        "result": res,
        "true_y": link.true_y,
        "y0": y0,
        "error_m": err if res["outcome"] != "aborted" else None,
        "wall_s": time.perf_counter() - t0,
        "sim_s": rep.duration_s,
        "max_abs_force_n": rep.max_abs_force_n,
    }


def _row(r: dict[str, Any], **tags: Any) -> dict[str, Any]:
    res = r["result"]
    u = res.get("uncertainty_m")
    err = r["error_m"]
    b = res.get("budget") or {}
    return {
        **tags,
        "y0_m": r["y0"],
        "outcome": res["outcome"],
        "reason": res.get("reason", ""),
        "reason_code": res.get("reason_code"),
        "error_m": err,
        "u95_m": u,
        "covered": None if err is None or u is None else abs(err) <= u,
        "ratio": None if err is None or not u else abs(err) / u,
        "residual_m": res.get("residual_m"),
        "leak_p_l_min": res.get("leak_p_l_min"),
        "leak_n_l_min": res.get("leak_n_l_min"),
        "leak_p_u95_l_min": res.get("leak_p_u95_l_min"),
        "leak_n_u95_l_min": res.get("leak_n_u95_l_min"),
        "leaking": res.get("leaking", False),
        "leaking_chambers": res.get("leaking_chambers", ""),
        "calibrated": res.get("calibrated", False),
        "budget": {k: v for k, v in b.items() if k.endswith("_m")},
        "validity": res.get("validity") or {},
        "wall_s": r["wall_s"],
        "sim_s": r["sim_s"],
        "max_abs_force_n": r["max_abs_force_n"],
    }


# --------------------------------------------------------------------------- jobs
def _condition_job(job: dict[str, Any]) -> list[dict[str, Any]]:
    """Uncalibrated checks on one plant under one condition."""
    from plant_adapter.sim.config import LeakConfig
    from service.core.presets import project_config

    cond = job["condition"]
    rng = np.random.default_rng(job["seed"])
    changes: dict[str, Any] = {"sensors__position_kind": "absolute"}
    if cond == "leak 2 l/min":
        side = "p" if rng.random() < 0.5 else "n"
        changes["leaks"] = LeakConfig(**{f"fitting_{side}_l_min": 2.0})
    mp = _draw(job["family"], int(rng.integers(1 << 30)), cond, **changes)
    if cond == "exact description":  # the named case: the description is the truth
        from plant_adapter.sim.characterise import describe

        cfg = mp.config.nominal()  # valves that are their type, whose tables are exact
        mp = dataclasses.replace(mp, config=cfg, description=describe(cfg))
    lost = 0.05 if cond == "5 % lost samples" else 0.0
    h = mp.config.cylinder.half_stroke_m
    rows = []
    for k in range(job["checks"]):
        y0 = float(rng.uniform(-0.95 * h, 0.95 * h))
        r = _run(mp, y0, int(rng.integers(1 << 30)), project_config(), lost=lost)
        rows.append(_row(r, study="conditions", family=job["family"], condition=cond, check=k))
    return rows


def _commission(
    mp: Any, rng: np.random.Generator, params: Any, config: Any
) -> tuple[Any, list[dict[str, Any]], str]:
    """The service's commissioning on this plant: its plan's four points (a check that
    aborts is run again a little further in), its fit and its acceptance."""
    from service.core.commissioning import acceptable, anchor, fit, point_from_result, targets

    h = mp.config.cylinder.half_stroke_m
    kind = mp.config.sensors.position_kind
    rows: list[dict[str, Any]] = []
    points: list[Any] = []
    # an encoder's end stops are marked first: the encoder read with the piston against
    # each (y = ±h; the plant's encoder reads y − its offset)
    off = mp.config.sensors.incremental_offset_m
    marks = {side: side * h - off for side in (-1, 1)} if kind == "incremental" else {}
    for t in targets(kind):
        for attempt in range(3):
            lo, hi = t.lo, t.hi
            shrink = 0.15 * attempt * (hi - lo)
            y0 = float(rng.uniform(lo + shrink, hi - shrink)) * h if hi > lo else lo * h
            r = _run(mp, y0, int(rng.integers(1 << 30)), config, params=params)
            rows.append(_row(r, study="commissioning", target=t.name, attempt=attempt))
            p = point_from_result(r["result"])
            if p is not None:
                points.append(anchor(p, params, marks, [q.end_stop for q in points]))
                break
    if len(points) < 2:
        return None, rows, "too few usable checks"
    try:
        cal = fit(params, points)
    except Exception as exc:  # noqa: BLE001 - a refusal is a result here
        return None, rows, f"fit refused: {exc}"
    ok, why = acceptable(cal, params, points)
    return (cal if ok else None), rows, why


def _plant_job(job: dict[str, Any]) -> list[dict[str, Any]]:
    """Commission one plant, then test it: calibrated accuracy, decisions, leaks."""
    from plant_adapter.sim.config import LeakConfig
    from service.core.calibration import apply_calibration
    from service.core.params import actuator_from_description
    from service.core.presets import project_config

    rng = np.random.default_rng(job["seed"])
    kind = job["sensor"]
    plant_seed = int(rng.integers(1 << 30))
    offset = float(rng.uniform(-0.02, 0.02)) if kind == "incremental" else 0.0
    base = {"sensors__position_kind": kind, "sensors__incremental_offset_m": offset}
    mp = _draw(job["family"], plant_seed, **base)
    params = actuator_from_description(mp.description)
    config = project_config()
    cal, rows, why = _commission(mp, rng, params, config)
    tags = {"family": job["family"], "plant": job["seed"], "sensor": kind}
    for r in rows:
        r.update(tags)
    rows.append({"study": "calibration", **tags, "accepted": cal is not None, "why": why,
                 **({"ratio_error": cal.ratio_error, "sigma_ratio": cal.sigma_ratio,
                     "end_stops": cal.end_stops} if cal is not None else {})})  # fmt: skip
    h = mp.config.cylinder.half_stroke_m
    cases: list[tuple[str, float, dict[str, Any]]] = [("healthy", 0.0, {})] * job["healthy"]
    if kind == "absolute":
        for b in BIASES_M:
            cases.append((f"bias {b * 1e3:g} mm", b, {}))
        for q in LEAKS_L_MIN:
            side = "p" if rng.random() < 0.5 else "n"
            cases.append((f"leak {q:g} l/min", 0.0, {"leak": (side, q)}))
    for name, bias, extra in cases:
        y0 = float(rng.uniform(-0.95 * h, 0.95 * h))
        sign = 1.0 if rng.random() < 0.5 else -1.0
        changes = dict(base)
        changes["sensors__absolute_bias_m"] = sign * bias
        leak = extra.get("leak")
        if leak is not None:
            changes["leaks"] = LeakConfig(**{f"fitting_{leak[0]}_l_min": leak[1]})
        tp = _draw(job["family"], plant_seed, **changes)  # the same plant, changed
        tp = dataclasses.replace(tp, description=mp.description)
        seed = int(rng.integers(1 << 30))
        for calibrated in (False, True):
            if calibrated and cal is None:
                continue
            p, c = apply_calibration(params, config, cal) if calibrated else (params, config)
            r = _run(tp, y0, seed, c, params=p)
            rows.append(
                _row(
                    r,
                    study="decisions",
                    case=name,
                    bias_m=sign * bias,
                    leak_side=leak[0] if leak else None,
                    leak_l_min=leak[1] if leak else 0.0,
                    **tags,
                )
            )
    return rows


def _validity_job(job: dict[str, Any]) -> list[dict[str, Any]]:
    """Plants outside the model: does the check say so?"""
    from plant_adapter.sim.config import LeakConfig
    from service.core.presets import project_config

    rng = np.random.default_rng(job["seed"])
    case = job["case"]
    changes: dict[str, Any] = {"sensors__position_kind": "absolute"}
    if case == "leak 20 l/min":
        changes["leaks"] = LeakConfig(fitting_p_l_min=20.0)
    mp = _draw(job["family"], int(rng.integers(1 << 30)), **changes)
    config = project_config()
    disturbance = None
    if case == "gas 40 K off the wall":
        mp = dataclasses.replace(
            mp,
            config=mp.config.with_changes(
                gas__initial_temperature_k=mp.config.gas.wall_temperature_k + 40.0
            ),
        )
    if case == "piston creeping":
        config = config.with_(guards=dataclasses.replace(config.guards, motion_threshold_m=1.0))

        def disturbance(link: Any) -> None:
            # the true piston creeps at 1 mm/s; the chambers' gas compressed or expanded
            # with it (p·V^γ kept over each step)
            plant = link.plant
            st, k = plant._ss, plant._k  # noqa: SLF001 - the bench moves the true piston
            dy = 1e-3 / link.config.sample_rate_hz
            vp, vn = k.v_p0 + k.area * st.y, k.v_n0 - k.area * st.y
            st.y = min(max(st.y + dy, -k.half_stroke), k.half_stroke)
            vp1, vn1 = k.v_p0 + k.area * st.y, k.v_n0 - k.area * st.y
            st.p_p *= (vp / vp1) ** k.gamma
            st.p_n *= (vn / vn1) ** k.gamma

    h = mp.config.cylinder.half_stroke_m
    y0 = float(rng.uniform(-0.7 * h, 0.7 * h))
    r = _run(mp, y0, int(rng.integers(1 << 30)), config, disturbance=disturbance)
    return [_row(r, study="validity", case=case, family=job["family"])]


def _dispatch(job: dict[str, Any]) -> list[dict[str, Any]]:
    kind = job["job"]
    if kind == "condition":
        return _condition_job(job)
    if kind == "plant":
        return _plant_job(job)
    return _validity_job(job)


def _jobs(args: argparse.Namespace) -> list[dict[str, Any]]:
    rng = np.random.default_rng(args.seed)
    jobs: list[dict[str, Any]] = []
    q = args.quick
    per_plant = 1 if q else 2
    for fam in FAMILIES:
        for cond in CONDITIONS:
            n_plants = (3 if q else 8) if cond != "all sources" else (12 if q else 30)
            for _ in range(n_plants):
                jobs.append({"job": "condition", "family": fam, "condition": cond,
                             "seed": int(rng.integers(1 << 30)), "checks": per_plant})  # fmt: skip
        for _ in range(3 if q else 12):
            jobs.append({"job": "plant", "family": fam, "sensor": "absolute",
                         "seed": int(rng.integers(1 << 30)), "healthy": 2 if q else 4})  # fmt: skip
        for _ in range(1 if q else 3):
            jobs.append({"job": "plant", "family": fam, "sensor": "incremental",
                         "seed": int(rng.integers(1 << 30)), "healthy": 3 if q else 5})  # fmt: skip
        for case in ("leak 20 l/min", "gas 40 K off the wall", "piston creeping"):
            for _ in range(1 if q else 3):
                jobs.append({"job": "validity", "family": fam, "case": case,
                             "seed": int(rng.integers(1 << 30))})  # fmt: skip
    return jobs


def _cost(job: dict[str, Any]) -> float:
    if job["job"] == "plant":
        return 8.0 + float(job["healthy"]) + (12.0 if job["sensor"] == "absolute" else 0.0)
    if job["job"] == "condition":
        return float(job["checks"])
    return 1.0


# --------------------------------------------------------------------------- statistics
def _pct(x: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(x), q)) if len(x) else math.nan


def _acc(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Accuracy and interval figures of a group of checks."""
    done = [r for r in rows if r["error_m"] is not None and r["u95_m"] is not None]
    e = [abs(r["error_m"]) for r in done]
    cov = [bool(r["covered"]) for r in done]
    ok = [r for r in done if r["outcome"] == "ok"]
    return {
        "n": len(rows),
        "completed": len(done),
        "aborted": sum(r["outcome"] == "aborted" for r in rows),
        "model_invalid": sum(r.get("reason_code") == "model_invalid" for r in rows),
        "err_median_m": _pct(e, 50),
        "err_p95_m": _pct(e, 95),
        "err_max_m": max(e) if e else math.nan,
        "u95_median_m": _pct([r["u95_m"] for r in done], 50),
        "coverage": float(np.mean(cov)) if cov else math.nan,
        "worst_ok_ratio": max((r["ratio"] for r in ok), default=math.nan),
    }


def _rate(flags: list[bool]) -> tuple[float, int]:
    return (float(np.mean(flags)) if flags else math.nan), len(flags)


def _decisions(rows: list[dict[str, Any]], calibrated: bool) -> dict[str, Any]:
    rs = [r for r in rows if r["study"] == "decisions" and r["calibrated"] == calibrated]
    judged = [r for r in rs if r["outcome"] in ("ok", "fault")]
    out: dict[str, Any] = {"n": len(rs), "aborted": len(rs) - len(judged)}
    healthy = [r["outcome"] == "fault" for r in judged if r["bias_m"] == 0.0]
    out["false_fault"] = _rate(healthy)
    for b in BIASES_M:
        missed = [r["outcome"] != "fault" for r in judged if abs(abs(r["bias_m"]) - b) < 1e-9]
        out[f"missed_{b * 1e3:g}mm"] = _rate(missed)
    leak_rows = [r for r in rs if r["outcome"] != "aborted" and r["leak_p_l_min"] is not None]
    no_leak = [bool(r["leaking"]) for r in leak_rows if r["leak_l_min"] == 0.0]
    out["leak_false_alarm"] = _rate(no_leak)
    for q in LEAKS_L_MIN:
        hits = [
            bool(r["leaking"]) and r["leak_side"] in r["leaking_chambers"]
            for r in leak_rows
            if r["leak_l_min"] == q
        ]
        out[f"leak_{q:g}_detected"] = _rate(hits)
        # stopped by the flow-consistency guard as "leak or sensor", naming the chamber
        out[f"leak_{q:g}_named_leak_or_sensor"] = sum(
            1 for r in rs
            if r["leak_l_min"] == q and r["outcome"] == "aborted"
            and r["reason_code"] == "leak_or_sensor"
            and f"or {str(r['leak_side']).upper()} leaking" in r["reason"]
        )  # fmt: skip
        errs = [
            (r[f"leak_{r['leak_side']}_l_min"] - q, r[f"leak_{r['leak_side']}_u95_l_min"])
            for r in leak_rows
            if r["leak_l_min"] == q
        ]
        out[f"leak_{q:g}_error_median_l_min"] = _pct([abs(a) for a, _ in errs], 50)
        out[f"leak_{q:g}_covered"] = _rate([abs(a) <= u for a, u in errs])[0]
    base = [
        (r["leak_p_l_min"], r["leak_p_u95_l_min"]) for r in leak_rows if r["leak_l_min"] == 0.0
    ]
    out["leak_none_median_abs_l_min"] = _pct([abs(a) for a, _ in base], 50)
    out["leak_u95_median_l_min"] = _pct([u for _, u in base], 50)
    return out


# --------------------------------------------------------------------------- output
def _fmt(v: Any, scale: float = 1.0, nd: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return f"{v * scale:.{nd}f}"


def _print_acc_table(title: str, groups: dict[str, dict[str, Any]]) -> None:
    print(f"\n{title}")
    hdr = (
        f"{'group':<34} {'n':>4} {'abort':>5} {'inval':>5} {'|e| med':>8} {'|e| p95':>8} "
        f"{'|e| max':>8} {'u95 med':>8} {'cover':>6} {'max e/u':>7}"
    )
    print(hdr)
    print("-" * len(hdr))
    for k, s in groups.items():
        print(
            f"{k:<34} {s['n']:>4} {s['aborted']:>5} {s['model_invalid']:>5} "
            f"{_fmt(s['err_median_m'], 1e3):>8} {_fmt(s['err_p95_m'], 1e3):>8} "
            f"{_fmt(s['err_max_m'], 1e3):>8} {_fmt(s['u95_median_m'], 1e3):>8} "
            f"{_fmt(s['coverage'], 1, 3):>6} {_fmt(s['worst_ok_ratio'], 1, 2):>7}"
        )
    print("(mm; cover: fraction of completed checks whose 95 % interval holds the truth;"
          " max e/u: worst |error|/u95 of an ok check)")  # fmt: skip


def _plots(rows: list[dict[str, Any]], stats: dict[str, Any], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(13, 5))
    for ax, cal in zip(axs, (False, True), strict=True):
        rs = [
            r
            for r in rows
            if r["study"] == "decisions" and r["calibrated"] == cal and r["error_m"] is not None
            and r["bias_m"] == 0.0 and r["leak_l_min"] == 0.0
        ]  # fmt: skip
        for fam, mk in zip(FAMILIES, ("o", "s", "^"), strict=True):
            fr = [r for r in rs if r["family"] == fam]
            ax.errorbar(
                [r["y0_m"] * 1e3 for r in fr],
                [r["error_m"] * 1e3 for r in fr],
                yerr=[r["u95_m"] * 1e3 for r in fr],
                fmt=mk, ms=4, lw=0.6, capsize=2, label=fam + (" (held out)" if fam == HELD_OUT
                                                             else ""),
            )  # fmt: skip
        ax.axhline(0, color="k", lw=0.5)
        ax.set_xlabel("true position (mm)")
        ax.set_ylabel("ŷ − y (mm), bars: 95 % interval")
        ax.set_title("self-calibrated" if cal else "uncalibrated (datasheet description)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "accuracy_error_vs_position.png", dpi=80)
    plt.close(fig)

    cs = stats["conditions"]
    names = list(cs)
    fig, ax = plt.subplots(figsize=(11, 4.5))
    ax.bar(range(len(names)), [cs[k]["coverage"] for k in names], color="#2b83ba")
    ax.axhline(0.95, color="r", lw=1, label="95 %")
    ax.set_xticks(range(len(names)))
    ax.set_xticklabels(names, rotation=60, ha="right", fontsize=7)
    ax.set_ylim(0.5, 1.02)
    ax.set_ylabel("interval coverage")
    ax.set_title("uncalibrated 95 % interval coverage per condition and family")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "accuracy_coverage.png", dpi=80)
    plt.close(fig)

    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, cal in zip(axs, (False, True), strict=True):
        rs = [
            r
            for r in rows
            if r["study"] == "decisions" and r["calibrated"] == cal
            and r["leak_p_l_min"] is not None and r["outcome"] != "aborted"
        ]  # fmt: skip
        for r in rs:
            side = r["leak_side"] or "p"
            q = r["leak_l_min"]
            est, u = r[f"leak_{side}_l_min"], r[f"leak_{side}_u95_l_min"]
            ax.errorbar(q + np.random.default_rng(len(ax.lines)).uniform(-0.15, 0.15), est,
                        yerr=u, fmt="o", ms=3, lw=0.5,
                        color="#d7191c" if r["leaking"] else "#1a9641")  # fmt: skip
        ax.plot([0, 5.5], [0, 5.5], "k--", lw=0.7)
        ax.set_xlabel("true leak (l/min ANR at 2 bar)")
        ax.set_ylabel("estimated leak ± 95 % (red: flagged)")
        ax.set_title("leak check, " + ("self-calibrated baseline" if cal else "uncalibrated"))
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "accuracy_leaks.png", dpi=80)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    for cal in (False, True):
        ratios = [
            r["ratio"] for r in rows
            if r.get("ratio") is not None and r["study"] in ("conditions", "decisions")
            and r["calibrated"] == cal and r.get("bias_m", 0.0) == 0.0
        ]  # fmt: skip
        ax.hist(ratios, bins=40, range=(0, 2), alpha=0.6,
                label=("calibrated" if cal else "uncalibrated") + f" (n={len(ratios)})")
    ax.axvline(1.0, color="r", lw=1)
    ax.set_xlabel("|ŷ − y| / u95")
    ax.set_ylabel("checks")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "accuracy_error_over_interval.png", dpi=80)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="a smaller study (≈ 1–2 min)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--out", default="bench/out")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = _jobs(args)
    order = sorted(range(len(jobs)), key=lambda i: -_cost(jobs[i]))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=args.workers) as ex:
        done = list(ex.map(_dispatch, [jobs[i] for i in order], chunksize=1))
    wall = time.perf_counter() - t0
    rows = [r for part in done for r in part]
    checks = [r for r in rows if "outcome" in r]

    stats: dict[str, Any] = {"conditions": {}, "calibrated": {}, "validity": {}}
    for cond in CONDITIONS:
        for fam in FAMILIES:
            g = [r for r in rows if r["study"] == "conditions" and r["condition"] == cond
                 and r["family"] == fam]  # fmt: skip
            if g:
                label = f"{cond}, {fam}" + (" (held out)" if fam == HELD_OUT else "")
                stats["conditions"][label] = _acc(g)
    unc_all = [
        r for r in rows if r["study"] == "conditions" and r["condition"] != "exact description"
    ]
    for fam in FAMILIES:
        for cal in (False, True):
            g = [r for r in rows if r["study"] == "decisions" and r["family"] == fam
                 and r["calibrated"] == cal and r["bias_m"] == 0.0
                 and r["leak_l_min"] == 0.0]  # fmt: skip
            if g:
                label = f"{fam}{' (held out)' if fam == HELD_OUT else ''}, " + (
                    "self-calibrated" if cal else "uncalibrated"
                )
                stats["calibrated"][label] = _acc(g)
        for sensor in ("absolute", "incremental"):
            g = [r for r in rows if r["study"] == "decisions" and r["family"] == fam
                 and r["calibrated"] and r["sensor"] == sensor and r["bias_m"] == 0.0
                 and r["leak_l_min"] == 0.0]  # fmt: skip
            if g:
                stats["calibrated"][f"{fam}, {sensor} sensor, self-calibrated"] = _acc(g)
    cal_rows = [r for r in rows if r["study"] == "calibration"]
    stats["calibrations"] = {
        "plants": len(cal_rows),
        "accepted": sum(r["accepted"] for r in cal_rows),
        "refused": [r["why"] for r in cal_rows if not r["accepted"]],
        "commissioning_checks": sum(1 for r in rows if r["study"] == "commissioning"),
    }
    stats["decisions_uncalibrated"] = _decisions(rows, False)
    stats["decisions_calibrated"] = _decisions(rows, True)
    train = [r for r in rows if r["study"] == "decisions" and r["calibrated"]
             and r["family"] != HELD_OUT and r["bias_m"] == 0.0
             and r["leak_l_min"] == 0.0]  # fmt: skip
    held = [r for r in rows if r["study"] == "decisions" and r["calibrated"]
            and r["family"] == HELD_OUT and r["bias_m"] == 0.0
            and r["leak_l_min"] == 0.0]  # fmt: skip
    for case in ("leak 20 l/min", "gas 40 K off the wall", "piston creeping"):
        g = [r for r in rows if r["study"] == "validity" and r["case"] == case]
        stats["validity"][case] = {
            "n": len(g),
            "model_invalid": sum(r.get("reason_code") == "model_invalid" for r in g),
            "ok": sum(r["outcome"] == "ok" for r in g),
            "fault": sum(r["outcome"] == "fault" for r in g),
            "other_aborts": sum(
                r["outcome"] == "aborted" and r.get("reason_code") != "model_invalid" for r in g
            ),
            "ok_covered": sum(bool(r["covered"]) for r in g if r["outcome"] == "ok"),
        }

    _print_acc_table("Uncalibrated checks, one row per condition (absolute sensors)",
                     stats["conditions"])  # fmt: skip
    _print_acc_table("Healthy checks after the service's self-calibration (4 checks)",
                     stats["calibrated"])  # fmt: skip
    c = stats["calibrations"]
    print(f"\nself-calibration: {c['accepted']}/{c['plants']} plants accepted from "
          f"{c['commissioning_checks']} commissioning checks; refused: {c['refused']}")  # fmt: skip
    for cal in (False, True):
        d = stats["decisions_calibrated" if cal else "decisions_uncalibrated"]
        print(f"\nDecisions, absolute sensors, {'self-calibrated' if cal else 'uncalibrated'} "
              f"({d['n']} checks, {d['aborted']} aborted)")  # fmt: skip
        print(f"  false FAULT (healthy):        {_fmt(d['false_fault'][0], 100, 1)} % "
              f"of {d['false_fault'][1]}")  # fmt: skip
        for b in BIASES_M:
            v, n = d[f"missed_{b * 1e3:g}mm"]
            print(f"  missed FAULT, {b * 1e3:g} mm bias:    {_fmt(v, 100, 1)} % of {n}")
        v, n = d["leak_false_alarm"]
        print(f"  leak false alarm (no leak):   {_fmt(v, 100, 1)} % of {n}; |estimate| median "
              f"{_fmt(d['leak_none_median_abs_l_min'], 1, 2)} l/min, u95 median "
              f"{_fmt(d['leak_u95_median_l_min'], 1, 2)} l/min")  # fmt: skip
        for q in LEAKS_L_MIN:
            v, n = d[f"leak_{q:g}_detected"]
            print(f"  leak {q:g} l/min detected:       {_fmt(v, 100, 1)} % of {n}; |error| median "
                  f"{_fmt(d[f'leak_{q:g}_error_median_l_min'], 1, 2)} l/min, covered "
                  f"{_fmt(d[f'leak_{q:g}_covered'], 100, 0)} %; stopped as leak or sensor "
                  f"naming it: {d[f'leak_{q:g}_named_leak_or_sensor']}")  # fmt: skip
    print("\nModel validity (plants outside the model)")
    for case, v in stats["validity"].items():
        print(f"  {case:<24} n={v['n']}: model invalid {v['model_invalid']}, ok {v['ok']} "
              f"({v['ok_covered']} covered), fault {v['fault']}, other aborts {v['other_aborts']}")

    unc = _acc(unc_all)
    cal_acc = _acc(train + held)
    d = stats["decisions_calibrated"]
    measured = {
        "coverage_uncalibrated": unc["coverage"],
        "coverage_calibrated": cal_acc["coverage"],
        "p95_calibrated_m": cal_acc["err_p95_m"],
        "false_fault": d["false_fault"][0],
        "missed_1mm": d["missed_1mm"][0],
        "leak2_detected": d["leak_2_detected"][0],
        "leak_false_alarm": d["leak_false_alarm"][0],
        "worst_ok_ratio": max(unc["worst_ok_ratio"], cal_acc["worst_ok_ratio"]),
        "coverage_held_out_uncalibrated": _acc(
            [r for r in unc_all if r["family"] == HELD_OUT]
        )["coverage"],
        "coverage_held_out_calibrated": _acc(held)["coverage"],
        "p95_held_out_calibrated_m": _acc(held)["err_p95_m"],
    }
    print("\nIssue 12's requirements")
    lower = {"coverage_uncalibrated", "coverage_calibrated", "leak2_detected"}
    verdict = {}
    for k, target in MUSTS.items():
        v = measured[k]
        met = (v >= target) if k in lower else (v <= target)
        verdict[k] = bool(met) if math.isfinite(v) else False
        scale, unit = (1e3, " mm") if k.endswith("_m") else (1.0, "")
        print(f"  {k:<24} required {'≥' if k in lower else '≤'} {target * scale:g}{unit}: "
              f"measured {v * scale:.4g}{unit}  {'met' if verdict[k] else 'NOT MET'}")
    print(f"  aim: held-out family ({HELD_OUT}) coverage uncalibrated "
          f"{measured['coverage_held_out_uncalibrated']:.3f}, calibrated "
          f"{measured['coverage_held_out_calibrated']:.3f}; calibrated p95 "
          f"{measured['p95_held_out_calibrated_m'] * 1e3:.3f} mm")  # fmt: skip
    sim = sum(r["sim_s"] for r in checks)
    print(f"\n{len(checks)} checks, {sim:.0f} s simulated, wall {wall:.1f} s on {args.workers} "
          "workers")  # fmt: skip
    _plots(rows, stats, out)
    (out / "accuracy.json").write_text(
        json.dumps(
            {
                "quick": args.quick,
                "seed": args.seed,
                "wall_s": wall,
                "checks": len(checks),
                "musts": MUSTS,
                "measured": measured,
                "met": verdict,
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
