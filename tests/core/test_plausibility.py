"""Descriptions and calibrations are input too: physically implausible ones are refused."""

from __future__ import annotations

import copy
from dataclasses import asdict
from typing import Any

import pytest

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import reference_bench
from service.core.calibration import Calibration, calibration_from_dict
from service.core.errors import ParameterError
from service.core.params import actuator_from_description


@pytest.fixture(scope="module")
def desc() -> dict[str, Any]:
    return describe(reference_bench())


def _with(desc: dict[str, Any], path: str, value: Any) -> dict[str, Any]:
    d = copy.deepcopy(desc)
    node = d
    *head, last = path.split(".")
    for k in head:
        node = node[k]
    node[last] = value
    return d


def test_the_reference_description_is_plausible(desc: dict[str, Any]) -> None:
    p = actuator_from_description(desc)
    assert p.cylinder.static_friction_min_n == 120.0


@pytest.mark.parametrize(
    ("path", "value", "words"),
    [
        ("cylinder.static_friction_min_n", 1e9, "S·(p_s − p_e)"),
        ("cylinder.static_friction_min_n", 5000.0, "S·(p_s − p_e)"),  # 4334 N here
        ("cylinder.dead_volume_p_m3", 1.0, "swept volume"),
        ("cylinder.dead_volume_n_m3", -1e-5, "> 0"),
        ("cylinder.piston_area_m2", 0.0, "> 0"),
        ("supply_pressure_pa", 1e9, "beyond"),
        ("exhaust_pressure_pa", 8e5, "below supply"),
    ],
)
def test_implausible_descriptions_are_refused_with_the_reason(
    desc: dict[str, Any], path: str, value: Any, words: str
) -> None:
    with pytest.raises(ParameterError, match=words.replace("(", r"\(").replace(")", r"\)")):
        actuator_from_description(_with(desc, path, value))


def _cal(**kw: float) -> dict[str, Any]:
    base: dict[str, Any] = {
        "ratio_error": 0.06,
        "dead_volume_error_m3": 0.0,
        "offset_m": 0.001,
        "sigma_ratio": 0.002,
        "sigma_dead_volume_m3": 0.0,
        "sigma_offset_m": 1e-5,
        "points": 3,
        "condition": 10.0,
        "residual_rms_m": 1e-5,
    }
    base.update(kw)
    return base


def test_a_plausible_calibration_round_trips() -> None:
    cal = calibration_from_dict(_cal())
    assert calibration_from_dict(asdict(cal)) == cal


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("ratio_error", 1.51),
        ("ratio_error", -0.2),
        ("offset_m", 3.0),
        ("sigma_ratio", float("nan")),
    ],
)
def test_implausible_calibrations_are_refused(field: str, value: float) -> None:
    with pytest.raises(ParameterError):
        calibration_from_dict(_cal(**{field: value}))
    with pytest.raises(ParameterError):
        Calibration(**_cal(**{field: value}))  # type: ignore[arg-type]
