"""A homing's offset in encoder counts and as CiA 402's home offset (0x607C, method 37).

The arithmetic is judged against a model of a drive that homes on its current position
(method 37): at the homing instant it sets its position actual value to the home offset,
then counts the encoder from there. Fed the service's numbers, it must report the
piston's absolute position in counts, right after the check and after later motion.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api import create_app
from service.core.drive_offset import (
    INT32_MAX,
    DriveOffset,
    drive_offset,
    home_offset_at,
)
from service.core.results import CheckResult
from service.settings import Settings

from ..support.fake_service import FakePort

RNG = np.random.default_rng(20261215)
RESOLUTIONS = (2.5e-7, 1e-6, 5e-6, 1e-5)


@dataclass
class Method37Drive:
    """CiA 402 homing method 37 as drives implement it: 0x6064 := 0x607C at home."""

    internal: int
    """The encoder count the drive sees (the same encoder the adapter reports)."""
    home_internal: int = 0
    home_offset: int = 0

    def home(self, home_offset: int) -> None:
        self.home_offset, self.home_internal = home_offset, self.internal

    def move(self, counts: int) -> None:
        self.internal += counts

    @property
    def position_actual(self) -> int:
        return self.internal - self.home_internal + self.home_offset


@dataclass
class Plant:
    """A piston and an incremental encoder that zeroed at power-up somewhere unknown."""

    resolution_m: float
    zero_m: float
    """Absolute position at the encoder's power-up."""
    y_m: float

    @property
    def counts(self) -> int:
        return int(np.floor((self.y_m - self.zero_m) / self.resolution_m + 1e-9))

    @property
    def value_m(self) -> float:
        """PROTOCOL.md's ``value``: a whole number of counts."""
        return self.counts * self.resolution_m

    @property
    def true_offset_m(self) -> float:
        return self.y_m - self.value_m  # y = value + offset


def y_counts(p: Plant) -> float:
    return p.y_m / p.resolution_m


@pytest.mark.parametrize("trial", range(40))
def test_method_37_with_the_home_offset_reports_the_absolute_position(trial: int) -> None:
    r = float(RESOLUTIONS[trial % len(RESOLUTIONS)])
    plant = Plant(r, zero_m=float(RNG.uniform(-0.03, 0.03)), y_m=float(RNG.uniform(-0.025, 0.025)))
    # the homing's estimate: the true offset within a quarter count (the estimator's own
    # error is not the arithmetic's business)
    offset_m = plant.true_offset_m + float(RNG.uniform(-0.25, 0.25)) * r
    d = drive_offset(offset_m, plant.value_m, r, uncertainty_m=2e-4)
    assert d is not None
    assert d.offset_counts == round(offset_m / r)
    assert d.uncertainty_counts == pytest.approx(2e-4 / r)
    # y_counts = encoder counts + offset_counts
    assert abs(plant.counts + d.offset_counts - y_counts(plant)) <= 1.0

    drive = Method37Drive(internal=plant.counts)
    drive.home(d.home_offset_counts)  # at once, the piston where the check found it
    assert abs(drive.position_actual - y_counts(plant)) <= 1.0, (drive, plant)

    # later motion is counted from there: the drive keeps the absolute position
    step = int(RNG.integers(-20_000, 20_000))
    plant.y_m += step * r
    drive.move(step)
    assert abs(drive.position_actual - y_counts(plant)) <= 1.0

    # homing only now, after the motion: 0x607C from the encoder's count at that instant
    late = Method37Drive(internal=plant.counts)
    h = home_offset_at(plant.counts, d.offset_counts)
    assert h is not None
    late.home(h)
    assert abs(late.position_actual - y_counts(plant)) <= 1.0
    assert late.position_actual == drive.position_actual


def test_the_sign_convention_on_numbers() -> None:
    """1 µm counts; the encoder reads −17 300 counts where the piston stands at −9.93 mm."""
    d = drive_offset(0.00737, -0.0173, 1e-6, 1.95e-4)
    assert d == DriveOffset(1e-6, 7370, -9930, pytest.approx(195.0))
    drive = Method37Drive(internal=-17_300)
    drive.home(d.home_offset_counts)
    assert drive.position_actual == -9930  # −9.93 mm: y_hat in counts
    drive.move(+1000)
    assert drive.position_actual == -8930


def test_a_drive_that_reads_the_figure_literally_takes_the_negated_value() -> None:
    """Zero = home + home offset (position actual = −home offset at home): negate."""

    @dataclass
    class LiteralDrive(Method37Drive):
        @property
        def position_actual(self) -> int:
            return self.internal - self.home_internal - self.home_offset

    d = drive_offset(0.00737, -0.0173, 1e-6)
    assert d is not None
    drive = LiteralDrive(internal=-17_300)
    drive.home(-d.home_offset_counts)
    assert drive.position_actual == -9930


@pytest.mark.parametrize(
    ("offset_m", "value_m", "resolution_m"),
    [
        (None, 0.0, 1e-6),
        (0.001, None, 1e-6),
        (0.001, 0.0, None),
        (0.001, 0.0, 0.0),
        (0.001, 0.0, -1e-6),
        (float("nan"), 0.0, 1e-6),
        (0.001, 0.0, float("inf")),
        (3.0, 0.0, 1e-9),  # 3e9 counts: beyond INTEGER32
        (0.0, -3.0, 1e-9),
    ],
)
def test_no_counts_without_a_value_or_beyond_int32(
    offset_m: float | None, value_m: float | None, resolution_m: float | None
) -> None:
    assert drive_offset(offset_m, value_m, resolution_m) is None


def test_home_offset_at_stays_in_int32() -> None:
    assert home_offset_at(INT32_MAX - 5, 5) == INT32_MAX
    assert home_offset_at(INT32_MAX - 5, 6) is None
    assert home_offset_at(-5, 2) == -3


def homing_result(**fields: object) -> CheckResult:
    base = CheckResult.from_json(
        {
            "check_id": "c1", "aid": "press-7", "kind": "homing", "outcome": "ok",
            "y_hat_m": -0.00993, "uncertainty_m": 1.95e-4, "sensor_kind": "incremental",
            "sensor_value_m": -0.0173, "offset_m": 0.00737,
        }
    )  # fmt: skip
    return base if not fields else CheckResult.from_json({**base.to_json(), **fields})


def test_the_result_carries_the_counts_and_reads_them_back() -> None:
    r = homing_result().with_counts(1e-6)
    assert (r.resolution_m, r.offset_counts, r.home_offset_counts) == (1e-6, 7370, -9930)
    back = CheckResult.from_json(r.to_json())
    assert back == r
    assert isinstance(r.to_json()["offset_counts"], int)
    # a self-check, or a homing without an offset, gets none
    sc = homing_result(kind="self_check", offset_m=None, residual_m=1e-5)
    assert sc.with_counts(1e-6) is sc
    aborted = homing_result(outcome="aborted", offset_m=None)
    assert aborted.with_counts(1e-6).offset_counts is None
    # unknown resolution: none
    assert homing_result().with_counts(None).offset_counts is None


@pytest.fixture
def fake(tmp_path: Path) -> Iterator[FakePort]:
    s = Settings(instance="fake-off", store={"path": tmp_path / "c.sqlite3"},
                 http={"tokens": ["t0123456789"]})  # fmt: skip
    with FakePort(s) as f:
        f.add("press-7", "incremental")
        yield f


def test_the_rest_offset_resource_gives_the_counts(fake: FakePort) -> None:
    reader = {"Authorization": "Bearer t0123456789"}  # reads need a token
    with TestClient(create_app(fake.settings, fake), headers=reader) as c:
        cid = fake.start_check("press-7", "homing").check_id
        fake.finish(cid, "ok", resolution_m=1e-6, offset_counts=7370, home_offset_counts=-9930)
        off = c.get("/api/v1/actuators/press-7/offset").json()
        assert off["offset_m"] == pytest.approx(0.00737)
        assert off["resolution_m"] == 1e-6
        assert off["offset_counts"] == 7370 and off["home_offset_counts"] == -9930
        assert off["sensor_counts"] == -17300
        assert off["uncertainty_counts"] == pytest.approx(195.0)
        latest = c.get("/api/v1/actuators/press-7/result/latest").json()
        assert latest["offset_counts"] == 7370 and latest["home_offset_counts"] == -9930
        # a homing recorded before the counts existed: none, not guessed
        cid = fake.start_check("press-7", "homing").check_id
        fake.finish(cid, "ok")
        old = c.get("/api/v1/actuators/press-7/offset").json()
        assert old["check_id"] == cid
        assert old["offset_counts"] is None and old["home_offset_counts"] is None
