"""The actuator description: parsing, validation, round trip."""

from __future__ import annotations

import copy
import math
from typing import Any

import pytest

from service.core.errors import ParameterError
from service.core.params import actuator_from_description


def _table() -> dict[str, Any]:
    u = [0.0, 2.5, 4.9, 5.0, 5.1, 7.5, 10.0]
    p = [1.013e5, 3e5, 5e5, 7e5]
    q = [[-0.02 + 0.0 * j for j in range(4)] for _ in u]
    for i, ui in enumerate(u):
        for j in range(4):
            q[i][j] = (ui - 5.0) * 4e-3 * (1 - j / 4) - 1e-4 * j
    return {"u_v": u, "p_pa": p, "qm_kg_s": q}


def description() -> dict[str, Any]:
    return {
        "protocol": 1,
        "aid": "press-7",
        "sample_rate_hz": 1000,
        "cylinder": {
            "piston_area_m2": 7.238e-3,
            "half_stroke_m": 0.025,
            "dead_volume_p_m3": 2.0e-5,
            "dead_volume_n_m3": 2.4e-5,
            "static_friction_min_n": 120.0,
        },
        "gas": {"polytropic_k": 1.2, "r_j_per_kg_k": 287.0, "supply_temperature_k": 293.15},
        "supply_pressure_pa": 7.0e5,
        "exhaust_pressure_pa": 1.013e5,
        "valves": {
            "p": {"u_neutral_v": 5.0, "u_min_v": 0.0, "u_max_v": 10.0, "table": _table()},
            "n": {"u_neutral_v": 5.0, "u_min_v": 0.0, "u_max_v": 10.0, "table": _table()},
        },
        "position_sensor": {"kind": "incremental", "resolution_m": 1e-6},
        "unknown_field": "ignored",
    }


def test_parse_and_round_trip() -> None:
    a = actuator_from_description(description())
    c = a.cylinder
    assert c.v_p0 == pytest.approx(7.238e-3 * 0.025 + 2.0e-5)
    assert c.v_n0 == pytest.approx(7.238e-3 * 0.025 + 2.4e-5)
    # unequal dead volumes: V_P = V_N at y_c = (V_N0 − V_P0) / 2S
    vp, vn = c.volumes(c.y_centre)
    assert vp == pytest.approx(vn)
    assert c.y_centre == pytest.approx(0.4e-5 / (2 * 7.238e-3))
    assert c.half_length > c.half_stroke_m + abs(c.y_centre)
    b = actuator_from_description(a.to_description())
    assert b.to_description() == a.to_description()


@pytest.mark.parametrize(
    ("path", "value", "message"),
    [
        (("cylinder", "piston_area_m2"), -1.0, "piston_area_m2 must be > 0"),
        (("cylinder", "piston_area_m2"), 0.0, "piston_area_m2 must be > 0"),
        (("cylinder", "half_stroke_m"), math.nan, "half_stroke_m must be finite"),
        (("cylinder", "static_friction_min_n"), "120", "must be a number"),
        (("gas", "polytropic_k"), 3.0, "polytropic_k must lie in"),
        (("supply_pressure_pa",), 0.5e5, "exhaust_pressure_pa must be below"),
        (("sample_rate_hz",), 50.0, "sample_rate_hz must lie in"),
        (("aid",), "bad id!", "aid must match"),
        (("protocol",), 2, "unsupported protocol"),
        (("position_sensor", "kind"), "laser", "position_sensor.kind"),
        (("valves", "p", "u_neutral_v"), 11.0, "u_min_v < u_neutral_v < u_max_v"),
        (
            ("valves", "p", "table", "u_v"),
            [0.0, 5.0, 5.0, 6.0, 7.0, 8.0, 9.0],
            "strictly increasing",
        ),
        (("valves", "n", "table", "p_pa"), [1.0, 2.0, math.inf, 4.0], "non-finite"),
        (("valves", "n", "table", "qm_kg_s"), [[0.0] * 4] * 6, "must have shape"),
        # integers beyond any float (the fuzz's: an OverflowError killed the fetch)
        (("sample_rate_hz",), 10**400, "sample_rate_hz must be finite"),
        (("cylinder", "bore_m"), -(10**400), "bore_m must be finite"),
        (("valves", "p", "table", "u_v"), [0.0, 10**400], "must be a list of numbers"),
        (("valves", "p", "table", "qm_kg_s"), [[10**400]], "must be a 2-D list of numbers"),
    ],
)
def test_invalid_fields_are_named(path: tuple[str, ...], value: Any, message: str) -> None:
    d = description()
    node = d
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    with pytest.raises(ParameterError, match=message):
        actuator_from_description(d)


def test_missing_fields_and_wrong_types() -> None:
    d = description()
    del d["cylinder"]["dead_volume_n_m3"]
    with pytest.raises(ParameterError, match="dead_volume_n_m3 is missing"):
        actuator_from_description(d)
    with pytest.raises(ParameterError, match="must be an object"):
        actuator_from_description([])  # type: ignore[arg-type]
    d = description()
    d["valves"]["p"]["table"]["qm_kg_s"][3][1] = math.nan
    with pytest.raises(ParameterError, match="non-finite"):
        actuator_from_description(d)
    d = description()
    q = copy.deepcopy(d["valves"]["p"]["table"]["qm_kg_s"])
    q[0], q[-1] = q[-1], q[0]
    d["valves"]["p"]["table"]["qm_kg_s"] = q
    with pytest.raises(ParameterError, match="non-decreasing in u_v"):
        actuator_from_description(d)
    # ParameterError is a ValueError (domain exceptions subclass builtins)
    assert issubclass(ParameterError, ValueError)
