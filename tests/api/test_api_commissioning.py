"""``/api/v1/actuators/{aid}/commissioning`` over REST: the plan, its points, finish and
cancel, against the FakePort hosting the real SelfCalibration (``port.call`` answers the
``commissioning`` operation as ``LocalPort.call`` does); auth; the refusals' status codes.
Each point's check ends with the numbers of a check run on the simulated plant."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.core.errors import CheckBusy, CheckRefused, ServiceUnavailable
from service.engine.history import CalibrationRefused

from ..support import commissioning_util as sim
from ..support.fake_service import FakePort
from .test_api import AUTH, READER, assert_error, settings

ENC, ABS = "press-7", "press-8"
URL = "/api/v1/actuators/{}/commissioning"


def _fake(tmp_path: Path, **kw: Any) -> FakePort:
    fake = FakePort(settings(tmp_path), **kw)
    fake.add(ENC, "incremental")
    fake.params[ENC] = sim.params("incremental")
    fake.add(ABS, "absolute")
    fake.params[ABS] = sim.params("absolute")
    return fake


@pytest.fixture
def api(tmp_path: Path) -> Iterator[tuple[FakePort, TestClient]]:
    with (
        _fake(tmp_path, with_selfcal=True) as fake,
        TestClient(create_app(fake.settings, fake)) as c,
    ):
        yield fake, c


def _result(kind: str, step: int) -> dict[str, Any]:
    return sim.result(kind, sim.plan_y0(kind, step), 10 + step)


def test_commissioning_an_encoder_over_rest(api: tuple[FakePort, TestClient]) -> None:
    fake, c = api
    url = URL.format(ENC)
    r = c.get(url, headers=READER)  # a read token reads
    assert r.status_code == 200, r.text
    st = r.json()
    assert st["aid"] == ENC and st["session"] is False and st["calibration"] is None
    assert st["drift"] == "" and st["check_id"] is None
    assert st["half_stroke_m"] == sim.params("incremental").cylinder.half_stroke_m  # the stroke
    assert [(s["name"], s["range"], s["end_stop"], s["done"]) for s in st["plan"]["steps"]] == [
        ("− end", [-0.92, -0.82], -1, False), ("− middle", [-0.5, -0.3], 0, False),
        ("+ middle", [0.3, 0.5], 0, False), ("+ end", [0.82, 0.92], 1, False),
    ]  # fmt: skip
    assert st["plan"]["next_action"] == "mark"
    r = c.post(url, headers=AUTH)
    assert r.status_code == 201 and r.json()["session"] is True, r.text
    ids = []
    for k in range(4):
        if k in (0, 3):  # the piston against the stop: the service reads the encoder
            side = -1 if k == 0 else 1
            fake.positions[ENC] = sim.stop_reading(side)
            at = "end_stop_minus" if side < 0 else "end_stop_plus"
            r = c.post(f"{url}/stops", json={"at": at}, headers=AUTH)
            assert r.status_code == 200, r.text
            assert r.json()["marks"][at] == sim.stop_reading(side)
            assert r.json()["plan"]["next_action"] == "point"
        r = c.post(f"{url}/points", json={"at": "inside"}, headers=AUTH)
        assert r.status_code == 202, r.text
        cid = r.json()["check_id"]
        assert r.json()["pending_checks"] == [cid]
        chk = c.get(f"/api/v1/checks/{cid}", headers=READER).json()
        assert chk["state"] == "running" and chk["kind"] == "homing"
        fake.finish(cid, "ok", **_result("incremental", k))
        ids.append(cid)
    st = c.get(url, headers=AUTH).json()
    assert st["session"] is False and st["plan"]["complete"]
    assert [s["check_id"] for s in st["plan"]["steps"]] == ids
    h = sim.params("incremental").cylinder.half_stroke_m
    assert st["plan"]["steps"][0]["position_m"] == pytest.approx(-0.87 * h, abs=2e-6)
    cal = st["calibration"]
    assert cal["version"] == 1 and cal["model"] == "full" and cal["end_stops"] == 2
    assert abs(cal["offset_m"] - sim.OFFSET) < max(3 * cal["sigma_offset_m"], 0.1e-3)
    assert abs(cal["ratio_error"] - sim.TRUE_R) < 2 * cal["sigma_ratio"]
    assert st["note"] == "calibration v1 in force (commissioning)"
    # the calibrations resource lists it
    items = c.get(f"/api/v1/actuators/{ENC}/calibrations", headers=AUTH).json()["items"]
    assert [x["version"] for x in items] == [1] and items[0]["source_check_ids"] == ids
    # a new session, cancelled: the calibration in force stays
    assert c.post(url, headers=AUTH).json()["session"] is True
    r = c.delete(url, headers=AUTH)
    assert r.status_code == 200 and r.json()["session"] is False, r.text
    assert r.json()["note"] == "commissioning cancelled" and r.json()["calibration"]["version"] == 1


def test_finish_fits_the_points_so_far(api: tuple[FakePort, TestClient]) -> None:
    fake, c = api
    url = URL.format(ABS)
    assert c.post(url, headers=AUTH).status_code == 201
    r = c.post(f"{url}/finish", headers=AUTH)
    err = assert_error(r, 422, "calibration_refused")
    assert err["message"] == "commissioning needs two or more points"
    for n, k in enumerate((0, 1, 3)):
        r = c.post(f"{url}/points", json={"at": "inside"}, headers=AUTH)
        assert r.status_code == 202 and r.json()["plan"]["points"] == n  # those that ended
        fake.finish(r.json()["check_id"], "ok", **_result("absolute", k))
    r = c.post(f"{url}/finish", headers=AUTH)
    assert r.status_code == 200, r.text
    st = r.json()
    assert st["session"] is False and st["calibration"]["version"] == 1
    assert st["calibration"]["points"] == 3 and fake.calibrations_set[ABS][0] == 1


def test_a_fit_refused_at_finish_is_422(api: tuple[FakePort, TestClient]) -> None:
    fake, c = api
    url = URL.format(ENC)
    for k in (1, 2):  # inside the stroke only: an encoder needs an end stop
        r = c.post(f"{url}/points", json={"at": "inside"}, headers=AUTH)
        fake.finish(r.json()["check_id"], "ok", **_result("incremental", k))
    err = assert_error(c.post(f"{url}/finish", headers=AUTH), 422, "calibration_refused")
    assert err["message"] == (
        "not fitted: an encoder's calibration needs an end stop (a check there, or a mark)"
    )
    assert ENC not in fake.calibrations_set


def test_auth(api: tuple[FakePort, TestClient]) -> None:
    _, c = api
    url = URL.format(ABS)
    bare = TestClient(c.app)
    for method, path in (("GET", url), ("POST", url), ("DELETE", url),
                         ("POST", f"{url}/finish")):  # fmt: skip
        assert_error(bare.request(method, path), 401, "auth_required")
    assert_error(bare.post(f"{url}/points", json={"at": "inside"}), 401, "auth_required")
    bad = {"Authorization": "Bearer not-a-token"}
    assert_error(c.get(url, headers=bad), 401, "invalid_token")
    # a read token reads, but does not start, point, finish or cancel
    assert c.get(url, headers=READER).status_code == 200
    assert_error(c.post(url, headers=READER), 403, "insufficient_scope")
    assert_error(c.post(f"{url}/points", json={"at": "inside"}, headers=READER), 403,
                 "insufficient_scope")  # fmt: skip
    assert_error(c.post(f"{url}/finish", headers=READER), 403, "insufficient_scope")
    assert_error(c.delete(url, headers=READER), 403, "insufficient_scope")
    assert c.get(url, headers=AUTH).json()["session"] is False  # nothing was started


def test_refusals(api: tuple[FakePort, TestClient]) -> None:
    fake, c = api
    assert_error(c.get(URL.format("nobody"), headers=AUTH), 404, "actuator_not_found")
    assert_error(c.post(URL.format("nobody"), headers=AUTH), 404, "actuator_not_found")
    url = URL.format(ABS)
    for body in ({"at": "middle"}, {"at": "inside", "extra": 1}, [1]):
        assert_error(c.post(f"{url}/points", json=body, headers=AUTH), 422, "validation_error")
    assert fake.get_actuator(ABS).active_check_id is None
    # end-stop marks: an encoder's only, with the sensor answering
    for body in ({"at": "inside"}, {}, {"at": "end_stop_minus", "x": 1}):
        assert_error(c.post(f"{url}/stops", json=body, headers=AUTH), 422, "validation_error")
    mark = {"at": "end_stop_minus"}
    assert_error(c.post(f"{url}/stops", json=mark, headers=AUTH), 422, "bad_request")
    enc = URL.format(ENC)
    assert_error(c.post(f"{enc}/stops", json=mark, headers=AUTH), 422, "no_position")
    assert_error(c.post(f"{enc}/stops", json=mark, headers=READER), 403, "insufficient_scope")
    cid = fake.start_check(ABS, "self_check").check_id  # busy
    assert_error(c.post(f"{url}/points", json={"at": "inside"}, headers=AUTH), 409,
                 "check_already_running")  # fmt: skip
    fake.finish(cid, "ok", **_result("absolute", 0))


def test_a_port_without_commissioning_is_404_not_available(tmp_path: Path) -> None:
    class NoCall(FakePort):
        call = None  # a port that answers no operation at all

    for fake in (_fake(tmp_path / "a"), NoCall(settings(tmp_path / "b"))):  # no selfcal
        with fake, TestClient(create_app(fake.settings, fake)) as c:
            for method in ("GET", "POST", "DELETE"):
                r = c.request(method, URL.format(ABS), headers=AUTH)
                assert_error(r, 404, "not_available")
            assert_error(c.post(f"{URL.format(ABS)}/finish", headers=AUTH), 404, "not_available")


class Refusing(FakePort):
    """A port whose commissioning refuses with ``refusal``."""

    refusal: Exception = CheckRefused("no")

    def call(self, op: str, args: Any = None) -> Any:
        raise self.refusal


@pytest.mark.parametrize(
    ("refusal", "status", "code"),
    [
        (CalibrationRefused("ill-conditioned"), 422, "calibration_refused"),
        (CalibrationRefused("aborted", code="check_not_usable"), 422, "check_not_usable"),
        (CheckRefused("action must be …", code="bad_request"), 422, "bad_request"),
        (ServiceUnavailable("no such op", code="not_available"), 404, "not_available"),
        (CheckBusy("busy", aid=ABS), 409, "check_already_running"),
        (ServiceUnavailable("stopping", code="shutting_down"), 503, "shutting_down"),
    ],
)
def test_refusal_codes(tmp_path: Path, refusal: Exception, status: int, code: str) -> None:
    fake = Refusing(settings(tmp_path))
    fake.refusal = refusal
    with fake, TestClient(create_app(fake.settings, fake)) as c:
        err = assert_error(c.post(f"{URL.format(ABS)}/finish", headers=AUTH), status, code)
        assert err["message"] == str(refusal)
