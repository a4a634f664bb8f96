"""The SelfCalibration extension without a network: finished checks from the event bus
become points; once they make a well-conditioned fit it is versioned, put in force and
announced; checks that disagree with it make it re-fit, and a moved valve ratio is drift
(``MAINTENANCE_REQUIRED``); the ``commissioning`` operation guides a person.

The service is :class:`tests.support.fake_service.FakePort` with the real History and
SelfCalibration attached as ``build_service`` attaches them; each check's numbers are those
of a check run in-process on the simulated plant (:mod:`tests.support.commissioning_util`).
``FakePort.finish`` returns once the history and the self-calibration have processed it.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from service.core.errors import CheckBusy, CheckRefused, UnknownActuator
from service.core.results import Health
from service.engine.events import CalibrationChanged, HealthChanged
from service.engine.history import CalibrationRefused
from service.engine.selfcal import DISAGREE_Z
from service.settings import Settings

from ..support import commissioning_util as sim
from ..support.fake_service import FakePort

ABS, ENC = "cyl-abs", "cyl-enc"


class Watch:
    """What the bus says: calibration changes, and health changes awaited."""

    def __init__(self, fake: FakePort) -> None:
        self.calibrations: list[CalibrationChanged] = []
        self.health: list[HealthChanged] = []
        self._cond = threading.Condition()
        fake.bus.subscribe("calibration", self._on_cal)
        fake.bus.subscribe("health", self._on_health)

    def _on_cal(self, ev: CalibrationChanged) -> None:
        with self._cond:
            self.calibrations.append(ev)

    def _on_health(self, ev: HealthChanged) -> None:
        with self._cond:
            self.health.append(ev)
            self._cond.notify_all()

    def wait_health(self, aid: str, status: str, after: int, timeout_s: float = 10.0) -> Health:
        """The first health of ``aid`` with ``status`` published after the ``after``-th."""

        def found() -> Health | None:
            for ev in self.health[after:]:
                if ev.aid == aid and ev.health.status == status:
                    return ev.health
            return None

        with self._cond:
            assert self._cond.wait_for(lambda: found() is not None, timeout_s), self.health
            h = found()
        assert h is not None
        return h


@pytest.fixture
def fake(tmp_path: Path) -> Iterator[FakePort]:
    with FakePort(Settings(store={"path": tmp_path / "h.sqlite3"}), with_selfcal=True) as f:
        f.add(ABS, "absolute")
        f.params[ABS] = sim.params("absolute")
        f.add(ENC, "incremental")
        f.params[ENC] = sim.params("incremental")
        f.add("no-desc", "absolute")  # seen, but no description yet
        yield f


def run(fake: FakePort, aid: str, fields: dict[str, Any], outcome: str = "ok") -> str:
    """A check of ``aid`` that ends with ``fields``; its id."""
    kind = "homing" if fake.get_actuator(aid).sensor_kind == "incremental" else "self_check"
    cid = fake.start_check(aid, kind).check_id
    fake.finish(cid, outcome, **fields)
    return cid


def plan_check(kind: str, step: int, worn: bool = False, seed: int | None = None) -> dict[str, Any]:
    y0 = sim.plan_y0(kind, step)
    return sim.result(kind, y0, (40 if worn else 10) + step if seed is None else seed, worn)


def status(fake: FakePort, aid: str, **args: Any) -> dict[str, Any]:
    out: dict[str, Any] = fake.call("commissioning", {"aid": aid, **args})
    return out


# ------------------------------------------------------------------ self-calibration
def test_it_fits_once_the_checks_are_well_conditioned_then_refits_on_drift(
    fake: FakePort,
) -> None:
    w = Watch(fake)
    ids = [run(fake, ABS, plan_check("absolute", 0))]
    run(fake, ABS, {}, outcome="aborted")  # no point
    ids += [run(fake, ABS, plan_check("absolute", k)) for k in (1, 2)]
    assert ABS not in fake.calibrations_set and w.calibrations == []  # three: not yet
    st = status(fake, ABS)
    assert [p["check_id"] for p in st["points"]] == ids and st["calibration"] is None
    assert [s["done"] for s in st["plan"]["steps"]] == [True, True, True, False]

    ids.append(run(fake, ABS, plan_check("absolute", 3)))  # the plan is covered: a fit
    version, cal = fake.calibrations_set[ABS]
    assert version == 1 and cal is not None and cal.model == "full" and cal.points == 4
    assert abs(cal.ratio_error - sim.TRUE_R) < 2 * cal.sigma_ratio, cal.ratio_error
    assert [(e.aid, e.version, e.origin, e.drift) for e in w.calibrations] == [
        (ABS, 1, "self-calibration", "")
    ]
    announced = w.calibrations[0].calibration
    assert announced is not None and announced["ratio_error"] == cal.ratio_error
    rec = fake.calibrations(ABS)[0]
    assert rec.version == 1 and rec.data["origin"] == "self-calibration"
    assert rec.data["source_check_ids"] == ids and rec.data["end_stops"] == {}
    st = status(fake, ABS)
    assert st["calibration"]["version"] == 1 and st["note"] == (
        "calibration v1 in force (self-calibration)"
    )

    # a check of the same plant elsewhere agrees with it
    run(fake, ABS, sim.result("absolute", -0.0075, seed=99))
    st = status(fake, ABS)
    assert st["last_disagreement_sigma"] < 1.0 and fake.calibrations_set[ABS][0] == 1

    # valve P loses 8 %: its checks disagree; the second in a row makes it re-fit (in the
    # middles: at the stroke's ends, where a check's own σ is twice as large, the same loss
    # reads 2.8 σ)
    run(fake, ABS, plan_check("absolute", 1, worn=True))
    z1 = status(fake, ABS)["last_disagreement_sigma"]
    assert z1 > DISAGREE_Z and fake.calibrations_set[ABS][0] == 1 and st["drift"] == ""
    n = len(w.health)
    run(fake, ABS, plan_check("absolute", 2, worn=True))
    version, new = fake.calibrations_set[ABS]
    assert version == 2 and new is not None
    true_new = (1 + sim.WORN_P) / (1 + sim.GAIN_N) - 1.0  # ≈ −2.1 %
    assert abs(new.ratio_error - true_new) < 2 * new.sigma_ratio, new.ratio_error
    last = w.calibrations[-1]
    assert (last.version, last.origin) == (2, "re-fit")
    assert last.drift.startswith("the valve ratio moved by -") and "%" in last.drift
    h = w.wait_health(ABS, "MAINTENANCE_REQUIRED", n)
    assert h.reason == f"calibration drift: {last.drift}"
    assert fake.get_actuator(ABS).health.status == "MAINTENANCE_REQUIRED"
    st = status(fake, ABS)
    assert st["drift"] == h.reason and st["calibration"]["version"] == 2
    assert fake.calibrations(ABS)[0].data["origin"] == "re-fit"

    # the next check agrees with the re-fit, and its own NORMAL does not clear the drift
    n = len(w.health)
    run(fake, ABS, plan_check("absolute", 0, worn=True))
    assert status(fake, ABS)["last_disagreement_sigma"] < DISAGREE_Z
    assert fake.calibrations_set[ABS][0] == 2
    assert w.wait_health(ABS, "MAINTENANCE_REQUIRED", n).reason == h.reason
    assert fake.get_actuator(ABS).health.status == "MAINTENANCE_REQUIRED"

    # a commissioning clears it
    st = status(fake, ABS, action="start")
    assert st["session"] and st["drift"] == "" and st["points"] == []


def mark(fake: FakePort, side: int) -> dict[str, Any]:
    """The piston against end stop ``side``: the service reads the encoder there."""
    fake.positions[ENC] = sim.stop_reading(side)
    return status(fake, ENC, action="mark", at="end_stop_minus" if side < 0 else "end_stop_plus")


def commission_encoder(fake: FakePort) -> list[str]:
    """The encoder's plan through the ``commissioning`` operation (the − stop marked before
    the first check, the + stop before the last); the checks' ids."""
    ids = []
    for k in range(4):
        if k in (0, 3):
            mark(fake, -1 if k == 0 else 1)
        cid = status(fake, ENC, action="point")["check_id"]
        fake.finish(cid, "ok", **plan_check("incremental", k))
        ids.append(cid)
    assert fake.calibrations_set[ENC][0] == 1
    return ids


def off_by(fields: dict[str, Any], factor: float) -> dict[str, Any]:
    """A check whose raw volume ratio is ``factor`` times what it measured."""
    b = fields["budget"]
    return {**fields, "budget": {**b, "volume_ratio_raw": b["volume_ratio_raw"] * factor}}


def test_checks_that_disagree_with_no_good_refit_flag_maintenance(fake: FakePort) -> None:
    w = Watch(fake)
    commission_encoder(fake)
    # the same spot twice, its raw volume ratio 10 % off what the calibration predicts: far
    # beyond its σ; those two alone lack an end stop, and with the others they disagree
    off = off_by(plan_check("incremental", 1), 1.1)
    run(fake, ENC, off)
    assert status(fake, ENC)["last_disagreement_sigma"] > 5.0
    n = len(w.health)
    run(fake, ENC, off)
    h = w.wait_health(ENC, "MAINTENANCE_REQUIRED", n)
    assert h.reason == (
        "2 checks in a row disagree with the calibration by more than 3 σ; "
        "commission the actuator again"
    )
    assert fake.calibrations_set[ENC][0] == 1 and len(w.calibrations) == 1  # no re-fit
    assert status(fake, ENC)["drift"] == h.reason
    # commissioning again clears it, a first point as a start does
    st = status(fake, ENC, action="point")
    assert st["session"] and st["drift"] == "" and st["points"] == []
    fake.finish(st["check_id"], "ok", **plan_check("incremental", 0))


def test_an_agreeing_check_resets_the_count(fake: FakePort) -> None:
    commission_encoder(fake)
    off = off_by(plan_check("incremental", 1), 1.1)
    run(fake, ENC, off)
    run(fake, ENC, plan_check("incremental", 2, seed=60))  # agrees: the count restarts
    assert status(fake, ENC)["last_disagreement_sigma"] < DISAGREE_Z
    run(fake, ENC, off)
    st = status(fake, ENC)
    assert st["drift"] == "" and st["last_disagreement_sigma"] > 5.0
    assert fake.get_actuator(ENC).health.status == "NORMAL"
    assert fake.calibrations_set[ENC][0] == 1


def test_points_are_loaded_from_the_store_at_start(tmp_path: Path) -> None:
    settings = Settings(store={"path": tmp_path / "h.sqlite3"})
    with FakePort(settings, with_selfcal=True) as f:
        f.add(ABS, "absolute")
        f.params[ABS] = sim.params("absolute")
        ids = [run(f, ABS, plan_check("absolute", k)) for k in (0, 3)]
    with FakePort(settings, with_selfcal=True) as f:
        f.add(ABS, "absolute")
        f.params[ABS] = sim.params("absolute")
        st = status(f, ABS)
        assert [p["check_id"] for p in st["points"]] == ids
        assert [s["check_id"] for s in st["plan"]["steps"]] == [ids[0], None, None, ids[1]]


# ------------------------------------------------------------------ commissioning
def test_commissioning_an_encoder_through_the_plan(fake: FakePort) -> None:
    w = Watch(fake)
    st = status(fake, ENC)
    assert st["session"] is False and st["calibration"] is None and st["points"] == []
    assert st["plan"]["next_action"] == "mark" and st["plan"]["next"] == (
        "move the piston against its − end stop and mark it there (the service reads the "
        "encoder; no check runs)"
    )
    st = status(fake, ENC, action="start")
    assert st["session"] and st["note"] == "commissioning started"
    h = sim.params("incremental").cylinder.half_stroke_m
    ids = []
    for k in range(4):
        if k in (0, 3):
            side = -1 if k == 0 else 1
            st = mark(fake, side)
            assert st["note"] == (
                f"{'−' if side < 0 else '+'} end stop marked: the encoder reads "
                f"{sim.stop_reading(side) * 1e3:+.3f} mm there"
            )
            assert st["plan"]["next_action"] == "point" and st["pending_checks"] == []
            assert st["plan"]["next"].startswith("move the piston to 82–92 % of the")
        else:
            assert st["plan"]["next_action"] == "point"
        st = status(fake, ENC, action="point")
        cid = st["check_id"]
        view = fake.get_check(cid)
        assert st["pending_checks"] == [cid] and view is not None and view.state == "running"
        fake.finish(cid, "ok", **plan_check("incremental", k))
        ids.append(cid)
        st = status(fake, ENC)
        assert st["pending_checks"] == []
        assert [s["done"] for s in st["plan"]["steps"]] == [i <= k for i in range(4)]
        if k < 3:
            assert st["session"] and st["calibration"] is None
            assert st["note"] == st["plan"]["next"]  # what to do next
    steps = st["plan"]["steps"]
    assert steps[0]["position_m"] == pytest.approx(-0.87 * h, abs=2e-6)  # by the mark
    assert steps[3]["position_m"] == pytest.approx(0.87 * h, abs=2e-6)
    assert st["session"] is False and st["calibration"]["version"] == 1
    assert st["note"] == "calibration v1 in force (commissioning)"
    version, cal = fake.calibrations_set[ENC]
    assert version == 1 and cal is not None and cal.end_stops == 2
    assert abs(cal.offset_m - sim.OFFSET) < max(3 * cal.sigma_offset_m, 0.1e-3), cal.offset_m
    assert abs(cal.ratio_error - sim.TRUE_R) < 2 * cal.sigma_ratio
    assert [(e.aid, e.version, e.origin) for e in w.calibrations] == [(ENC, 1, "commissioning")]
    rec = fake.calibrations(ENC)[0]
    assert rec.data["end_stops"] == {ids[0]: -1, ids[3]: 1}
    assert rec.data["stop_encoders"] == {
        ids[0]: sim.stop_reading(-1), ids[3]: sim.stop_reading(1)
    }
    assert rec.data["source_check_ids"] == ids


def test_an_end_stop_mark_and_its_refusals(fake: FakePort) -> None:
    with pytest.raises(CheckRefused, match="marks no end stop") as ei:
        status(fake, ABS, action="mark", at="end_stop_minus")
    assert ei.value.code == "bad_request"
    with pytest.raises(CheckRefused, match="at must be end_stop_minus or end_stop_plus"):
        status(fake, ENC, action="mark", at="inside")
    with pytest.raises(CheckRefused, match="0 position readings") as ei:
        status(fake, ENC, action="mark", at="end_stop_plus")  # the sensor is silent
    assert ei.value.code == "no_position"
    st = status(fake, ENC)
    assert st["session"] is False and st["marks"] == {}
    # a mark outside a session starts one; a check off the band is not anchored
    st = mark(fake, 1)
    assert st["session"] and st["marks"] == {"end_stop_plus": sim.stop_reading(1)}
    assert st["plan"]["marks"] == [1]
    cid = status(fake, ENC, action="point")["check_id"]
    fake.finish(cid, "ok", **plan_check("incremental", 2))  # + middle: not the + end's band
    st = status(fake, ENC)
    assert [p["end_stop"] for p in st["points"]] == [0]
    assert st["points"][0]["stop_sensor_value_m"] is None
    cid = status(fake, ENC, action="point")["check_id"]
    fake.finish(cid, "ok", **plan_check("incremental", 3))  # + end: anchored at the mark
    st = status(fake, ENC)
    assert st["points"][1]["end_stop"] == 1
    assert st["points"][1]["stop_sensor_value_m"] == sim.stop_reading(1)
    # a new session forgets the marks
    assert status(fake, ENC, action="start")["marks"] == {}


def test_a_session_counts_only_its_points_and_finish_fits_them(fake: FakePort) -> None:
    run(fake, ABS, plan_check("absolute", 0))  # before the session: not counted
    st = status(fake, ABS, action="start")
    assert st["points"] == [] and st["session"]
    with pytest.raises(CalibrationRefused, match="two or more points"):
        status(fake, ABS, action="finish")
    ids = []
    for k in (0, 1, 3):
        cid = status(fake, ABS, action="point")["check_id"]
        fake.finish(cid, "ok", **plan_check("absolute", k))
        ids.append(cid)
    # an aborted point counts for nothing
    cid = status(fake, ABS, action="point")["check_id"]
    fake.finish(cid, "aborted", reason="no window")
    st = status(fake, ABS)
    assert st["session"] and [p["check_id"] for p in st["points"]] == ids
    assert ABS not in fake.calibrations_set  # three of four: waiting
    st = status(fake, ABS, action="finish")
    assert st["session"] is False and st["calibration"]["version"] == 1
    assert st["calibration"]["points"] == 3
    assert fake.calibrations(ABS)[0].data["source_check_ids"] == ids
    # a new session while one is in force: its points do not re-fit it until complete
    status(fake, ABS, action="start")
    cid = status(fake, ABS, action="point")["check_id"]
    fake.finish(cid, "ok", **plan_check("absolute", 1, worn=True))
    st = status(fake, ABS)
    assert st["session"] and st["drift"] == "" and st["last_disagreement_sigma"] is None
    st = status(fake, ABS, action="cancel")
    assert st["session"] is False and st["note"] == "commissioning cancelled"
    assert st["calibration"]["version"] == 1  # the calibration in force stays


def test_finish_refuses_a_fit_that_would_not_serve(fake: FakePort) -> None:
    status(fake, ENC, action="start")
    for k in (1, 2):  # an encoder's two points inside the stroke: no end stop
        cid = status(fake, ENC, action="point")["check_id"]
        fake.finish(cid, "ok", **plan_check("incremental", k))
    with pytest.raises(CalibrationRefused) as ei:
        status(fake, ENC, action="finish")
    assert ei.value.code == "calibration_refused"
    assert ei.value.message == (
        "not fitted: an encoder's calibration needs an end stop (a check there, or a mark)"
    )
    assert ENC not in fake.calibrations_set and fake.calibrations(ENC) == []
    st = status(fake, ENC)
    assert st["session"] and st["note"] == ei.value.message
    # outside a session too (it had answered as if fitted)
    status(fake, ENC, action="cancel")
    with pytest.raises(CalibrationRefused, match=r"needs an end stop \(a check there"):
        status(fake, ENC, action="finish")
    assert ENC not in fake.calibrations_set


def test_a_point_outside_a_session_starts_one(fake: FakePort) -> None:
    run(fake, ABS, plan_check("absolute", 0))
    st = status(fake, ABS, action="point", at="inside")
    assert st["session"] and st["points"] == [] and st["pending_checks"] == [st["check_id"]]
    fake.finish(st["check_id"], "ok", **plan_check("absolute", 2))
    assert [p["check_id"] for p in status(fake, ABS)["points"]] == [st["check_id"]]


def test_commissioning_refusals(fake: FakePort) -> None:
    with pytest.raises(UnknownActuator):
        status(fake, "nobody")
    with pytest.raises(UnknownActuator, match="no description"):
        status(fake, "no-desc", action="start")
    with pytest.raises(CheckRefused, match="action must be one of") as ei:
        status(fake, ABS, action="calibrate")
    assert ei.value.code == "bad_request"
    with pytest.raises(CheckRefused, match="at must be one of") as ei:
        status(fake, ABS, action="point", at="middle")
    assert ei.value.code == "bad_request"
    assert fake.get_actuator(ABS).active_check_id is None  # nothing was started
    cid = fake.start_check(ABS, "self_check").check_id
    with pytest.raises(CheckBusy):
        status(fake, ABS, action="point")
    fake.finish(cid, "ok", **plan_check("absolute", 0))
    # the default action is the status
    assert fake.call("commissioning", {"aid": ABS})["aid"] == ABS


def test_the_status_says_while_a_fit_is_being_decided(fake: FakePort) -> None:
    """The self-calibration takes results on its own thread: between a point joining a
    complete plan and its fit, the status reads complete without a calibration. It says
    ``deciding`` then (the CLI's guided plan waits for it: without that, a fresh-clone run
    of ``test_the_guided_plan_ends_with_a_calibration`` exited "aborted" once)."""
    assert fake.selfcal is not None
    hist = fake.selfcal._history  # noqa: SLF001 - the History extension it fits through
    assert hist is not None
    gate, entered = threading.Event(), threading.Event()
    fit = hist.fit_calibration

    def slow_fit(*a: Any, **k: Any) -> Any:
        entered.set()
        assert gate.wait(10.0)
        return fit(*a, **k)

    hist.fit_calibration = slow_fit  # type: ignore[method-assign]
    status(fake, ENC, action="start")
    mark(fake, -1)
    for k in range(3):
        cid = status(fake, ENC, action="point")["check_id"]
        fake.finish(cid, "ok", **plan_check("incremental", k))
    mark(fake, 1)
    cid = status(fake, ENC, action="point")["check_id"]
    # the fake's finish waits for the self-calibration: end the last check beside the test
    last = threading.Thread(target=fake.finish, args=(cid, "ok"),
                            kwargs=plan_check("incremental", 3))  # fmt: skip
    last.start()
    assert entered.wait(10.0)
    st = status(fake, ENC)
    assert st["plan"]["complete"] and st["calibration"] is None
    assert st["deciding"] is True and st["pending_checks"] == []
    gate.set()
    last.join(10.0)
    assert fake.selfcal.flush()
    st = status(fake, ENC)
    assert st["deciding"] is False and st["calibration"]["version"] == 1
