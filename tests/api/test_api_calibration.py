"""Calibration over REST: fit from stored checks, list, revert, persistence, refusals."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import reference_bench
from service.api import create_app
from service.core.calibration import ratio_of
from service.core.params import actuator_from_description
from service.engine.store import CheckStore

from ..support.fake_service import FakePort
from .test_api import AUTH, assert_error, settings

R_TRUE = 0.05  # injected valve ratio error
OFFSET = 0.0042  # encoder power-up offset


@pytest.fixture(scope="module")
def params():  # type: ignore[no-untyped-def]
    return actuator_from_description(describe(reference_bench()))


def _biased_estimate(y: float, params: Any) -> float:
    """What an uncalibrated pycnometer reports at y with a valve ratio error R_TRUE."""
    c = params.cylinder
    rho = float(ratio_of(y, c)) / (1.0 + R_TRUE)
    return (c.v_n0 * rho - c.v_p0) / (c.piston_area_m2 * (1.0 + rho))


def _store_checks(path: Path, params: Any, ys: list[float], aid: str = "press-7") -> list[str]:
    ids = []
    with CheckStore(path) as store:
        for k, y in enumerate(ys):
            cid = f"cal{k:02d}{aid}"
            store.record_start(cid, aid, "homing")
            store.record_result(
                {
                    "check_id": cid,
                    "aid": aid,
                    "kind": "homing",
                    "outcome": "ok",
                    "reason": "",
                    "y_hat_m": _biased_estimate(y, params),
                    "uncertainty_m": 5e-5,
                    "sensor_kind": "incremental",
                    "sensor_value_m": y - OFFSET,
                    "offset_m": 0.0,
                    "residual_m": None,
                    "max_abs_force_n": 20.0,
                    "max_displacement_m": 0.0,
                    "duration_s": 2.4,
                    "started_at": "2026-12-12T10:00:00Z",
                    "ended_at": "2026-12-12T10:00:02Z",
                    "calibration_version": None,
                }  # fmt: skip
            )
            ids.append(cid)
    return ids


@pytest.fixture
def setup(tmp_path: Path, params: Any):  # type: ignore[no-untyped-def]
    ids = _store_checks(tmp_path / "checks.sqlite3", params, [-0.02, -0.004, 0.012, 0.021])
    return tmp_path, params, ids


def _service(tmp_path: Path, params: Any, **sections: Any) -> FakePort:
    fake = FakePort(settings(tmp_path, **sections))
    fake.add("press-7", "incremental")
    fake.params["press-7"] = params
    return fake


def test_fit_list_revert_and_persist(setup: Any) -> None:
    tmp_path, params, ids = setup
    with (
        _service(tmp_path, params) as fake,
        TestClient(create_app(fake.settings, fake), headers=AUTH) as c,
    ):
        assert c.get("/api/v1/actuators/press-7/calibrations").json()["items"] == []
        r = c.post("/api/v1/actuators/press-7/calibrations", json={"check_ids": ids}, headers=AUTH)
        assert r.status_code == 201, r.text
        assert r.headers["location"] == "/api/v1/actuators/press-7/calibrations"
        cal = r.json()
        assert cal["version"] == 1 and cal["active"] and cal["source_check_ids"] == ids
        assert cal["data"]["ratio_error"] == pytest.approx(R_TRUE, abs=2e-3)
        assert cal["data"]["offset_m"] == pytest.approx(OFFSET, abs=2e-5)
        version, in_force = fake.calibrations_set["press-7"]  # in force for the next checks
        assert version == 1 and in_force is not None
        assert in_force.ratio_error == cal["data"]["ratio_error"]
        rv = c.post("/api/v1/actuators/press-7/calibrations/revert", headers=AUTH)
        assert rv.status_code == 201 and rv.json()["version"] == 2 and rv.json()["data"] is None
        assert fake.calibrations_set["press-7"] == (None, None)
        lst = c.get("/api/v1/actuators/press-7/calibrations").json()["items"]
        assert [x["version"] for x in lst] == [2, 1] and lst[0]["active"] and not lst[1]["active"]
        # three-point fit again, then a restart re-applies the newest version
        r3 = c.post("/api/v1/actuators/press-7/calibrations", json={"check_ids": ids[:3]},
                    headers=AUTH)  # fmt: skip
        assert r3.status_code == 201 and r3.json()["version"] == 3
        three = r3.json()["data"]["ratio_error"]
    # the service applies the calibration in force when it starts, without HTTP
    with _service(tmp_path, params) as fake2:
        version, in_force = fake2.calibrations_set["press-7"]
        assert version == 3 and in_force is not None and in_force.ratio_error == three


def test_refusals(setup: Any) -> None:
    tmp_path, params, ids = setup
    with (
        _service(tmp_path, params) as fake,
        TestClient(create_app(fake.settings, fake), headers=AUTH) as c,
    ):
        fake.add("press-8", "incremental")  # present, but not described yet
        url = "/api/v1/actuators/press-7/calibrations"
        bare = TestClient(c.app)  # no token
        assert_error(bare.post(url, json={"check_ids": ids}), 401, "auth_required")
        assert_error(bare.get(url), 401, "auth_required")
        assert_error(c.post(url, json={"check_ids": []}, headers=AUTH), 422, "validation_error")
        assert_error(c.post(url, json={"check_ids": ["nope"]}, headers=AUTH), 404, "unknown_check")
        err = assert_error(
            c.post(url, json={"check_ids": ids[:1]}, headers=AUTH), 422, "calibration_refused"
        )
        assert "two or more" in err["message"]
        assert_error(c.post(url + "/revert", headers=AUTH), 404, "no_calibration")
        assert_error(
            c.post("/api/v1/actuators/press-8/calibrations", json={"check_ids": ids[:2]},
                   headers=AUTH), 404, "unknown_check")  # fmt: skip
        assert_error(
            c.post(url, json={"check_ids": ids[:2], "reference_m": 0.0}, headers=AUTH),
            422,
            "calibration_refused",
        )
        assert "press-7" not in fake.calibrations_set  # nothing was put in force
    # points too close together are refused as ill-conditioned
    close = _store_checks(tmp_path / "close.sqlite3", params, [0.001, 0.0015], aid="press-7")
    with _service(tmp_path, params, store={"path": tmp_path / "close.sqlite3"}) as fake, \
            TestClient(create_app(fake.settings, fake), headers=AUTH) as c:  # fmt: skip
        r = c.post("/api/v1/actuators/press-7/calibrations", json={"check_ids": close},
                   headers=AUTH)  # fmt: skip
        assert_error(r, 422, "calibration_refused")


def test_refused_checks_are_not_fitted(tmp_path: Path, params: Any) -> None:
    path = tmp_path / "checks.sqlite3"
    ids = _store_checks(path, params, [-0.02, 0.012])
    with CheckStore(path) as store:
        store.record_result({"check_id": "abrt", "aid": "press-7", "kind": "homing",
                             "outcome": "aborted", "reason": "force bound",
                             "started_at": "2026-12-12T11:00:00Z",
                             "ended_at": "2026-12-12T11:00:01Z"})  # fmt: skip
        store.record_result({"check_id": "calib", "aid": "press-7", "kind": "homing",
                             "outcome": "ok", "y_hat_m": 0.0, "uncertainty_m": 5e-5,
                             "sensor_value_m": 0.0, "calibration_version": 1,
                             "started_at": "2026-12-12T12:00:00Z",
                             "ended_at": "2026-12-12T12:00:01Z"})  # fmt: skip
    with (
        _service(tmp_path, params) as fake,
        TestClient(create_app(fake.settings, fake), headers=AUTH) as c,
    ):
        url = "/api/v1/actuators/press-7/calibrations"
        assert_error(c.post(url, json={"check_ids": [*ids, "abrt"]}, headers=AUTH),
                     422, "check_not_usable")  # fmt: skip
        assert_error(c.post(url, json={"check_ids": [*ids, "calib"]}, headers=AUTH),
                     422, "check_calibrated")  # fmt: skip
        assert c.get(url).json()["items"] == []


def test_not_described_actuator_is_503(setup: Any) -> None:
    tmp_path, params, ids = setup
    with (
        _service(tmp_path, params) as fake,
        TestClient(create_app(fake.settings, fake), headers=AUTH) as c,
    ):
        del fake.params["press-7"]
        r = c.post("/api/v1/actuators/press-7/calibrations", json={"check_ids": ids[:2]},
                   headers=AUTH)  # fmt: skip
        assert_error(r, 503, "actuator_not_described")


def test_absolute_reference(setup: Any) -> None:
    tmp_path, params, ids = setup
    with (
        _service(tmp_path, params) as fake,
        TestClient(create_app(fake.settings, fake), headers=AUTH) as c,
    ):
        body = {"check_ids": ids[1:2], "reference_m": -0.004}
        r = c.post("/api/v1/actuators/press-7/calibrations", json=body, headers=AUTH)
        assert r.status_code == 201, r.text
        assert r.json()["data"]["ratio_error"] == pytest.approx(R_TRUE, abs=1e-6)


def test_biased_estimates_are_really_biased(params: Any) -> None:
    """The synthetic checks above carry the bias a ±2.5 % valve pair would."""
    shift = np.array([_biased_estimate(y, params) - y for y in (-0.004, 0.0, 0.012)])
    assert np.all(shift < -0.5e-3)
