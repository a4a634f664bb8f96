"""Checks run in-process on the simulated plant, as results a :class:`FakePort` can finish
with: what the self-calibration's tests feed the service.

The plant is the reference bench with its valve pair off its tables by +3 % (P) and −3 % (N)
(a ratio error of ≈ 6.2 %); ``worn`` is the same plant after valve P lost 8 % of its flow.
Each result is cached: the sim is deterministic for a seed.
"""

from __future__ import annotations

import functools
from datetime import UTC, datetime
from typing import Any, Literal

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import PlantConfig, reference_bench
from plant_adapter.sim.inprocess import SimLink
from service.core.commissioning import targets
from service.core.params import ActuatorParams, actuator_from_description
from service.core.presets import project_config
from service.core.results import CheckResult
from service.runner import run_check

__all__ = [
    "GAIN_P", "GAIN_N", "TRUE_R", "OFFSET", "plant", "params", "result", "plan_y0", "stop_reading"
]

GAIN_P, GAIN_N = 0.03, -0.03
TRUE_R = (1 + GAIN_P) / (1 + GAIN_N) - 1.0
OFFSET = 4.321e-3
"""The incremental encoder's power-up offset: absolute = value + offset."""
WORN_P = GAIN_P - 0.08

_FIELDS = ("y_hat_m", "uncertainty_m", "sensor_value_m", "offset_m", "residual_m", "budget")


def plant(kind: str, worn: bool = False) -> PlantConfig:
    cfg = reference_bench().with_valve_gain_errors(p=WORN_P if worn else GAIN_P, n=GAIN_N)
    if kind == "incremental":
        return cfg.with_changes(
            sensors__position_kind="incremental", sensors__incremental_offset_m=OFFSET
        )
    return cfg.with_changes(sensors__position_kind="absolute")


@functools.cache
def params(kind: str) -> ActuatorParams:
    """The actuator's description (the datasheet's: it knows nothing of the gain errors)."""
    return actuator_from_description(describe(plant(kind)))


def plan_y0(kind: str, step: int) -> float:
    """Where the piston is for step ``step`` of the plan (the middle of its band)."""
    t = targets(kind)[step]
    h = params(kind).cylinder.half_stroke_m
    return 0.5 * (t.lo + t.hi) * h


def stop_reading(side: int) -> float:
    """The encoder with the piston against end stop ``side`` (−1, +1): value = y − offset."""
    return side * params("incremental").cylinder.half_stroke_m - OFFSET


@functools.cache
def _run(kind: str, worn: bool, y0: float, seed: int) -> tuple[tuple[str, Any], ...]:
    cfg = plant(kind, worn)
    link = SimLink(cfg, y0=y0, seed=seed)
    ck: Literal["homing", "self_check"] = "homing" if kind == "incremental" else "self_check"
    rep = run_check(link, project_config(), ck, f"sim{seed}")
    now = datetime.now(UTC)
    res = CheckResult.from_report(rep, now, now).to_json()
    assert res["outcome"] == "ok", res["reason"]
    return tuple((k, res[k]) for k in _FIELDS) + (("true_y", link.true_y),)


def result(kind: str, y0: float, seed: int, worn: bool = False) -> dict[str, Any]:
    """The fields of an ok check at ``y0`` (``FakePort.finish(cid, "ok", **fields)``);
    ``true_y`` is popped by the caller who wants the truth."""
    d = dict(_run(kind, worn, float(y0), seed))
    d.pop("true_y")
    return d
