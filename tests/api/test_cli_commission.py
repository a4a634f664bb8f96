"""``standstill commission`` against a real HTTP server in front of the FakePort hosting
the real SelfCalibration: the guided plan to a fitted calibration, one point with
``--at``, and the exit codes. The client runs as a process of its own; the test ends each
point's check (with a simulated plant's numbers) once the client has started it."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from service.api import create_app
from service.api.server import HttpServer
from service.settings import Settings

from ..support import commissioning_util as sim
from ..support.fake_service import FakePort
from ..support.zenoh_util import ROOT
from .test_cli_client import EXIT, READ, TOKEN, Env, base_env, cli

ENC, ABS = "cyl-enc", "cyl-abs"


@pytest.fixture
def env(tmp_path: Path) -> Iterator[Env]:
    settings = Settings(
        instance="cli-fake",
        store={"path": tmp_path / "checks.sqlite3"},
        http={"tokens": [TOKEN], "read_tokens": [READ]},
    )
    with FakePort(settings, with_selfcal=True) as fake:
        fake.add(ENC, "incremental")
        fake.params[ENC] = sim.params("incremental")
        fake.add(ABS, "absolute")
        fake.params[ABS] = sim.params("absolute")
        with HttpServer(create_app(settings, fake), "127.0.0.1", 0) as http:
            yield Env(fake, http.url, tmp_path)


def spawn(env: Env, *args: str) -> subprocess.Popen[str]:
    e = base_env(STANDSTILL_URL=env.url, STANDSTILL_TOKEN=TOKEN, COLUMNS="200")
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli", "commission", *args],
        cwd=ROOT, env=e, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def _result(kind: str, step: int) -> dict[str, object]:
    return sim.result(kind, sim.plan_y0(kind, step), 10 + step)


def test_the_guided_plan_ends_with_a_calibration(env: Env) -> None:
    fake = env.fake
    n = len(fake.started)
    proc = spawn(env, ENC, "--no-color")
    try:
        assert proc.stdin is not None
        for k in range(4):  # Enter when the piston is there; the test ends the check
            if k in (0, 3):  # first Enter against the end stop: its mark, no check
                fake.positions[ENC] = sim.stop_reading(-1 if k == 0 else 1)
                proc.stdin.write("\n")
            proc.stdin.write("\n")
            proc.stdin.flush()
            assert fake.wait_started(n + k + 1, 30.0), proc.poll()
            cid = fake.get_actuator(ENC).active_check_id
            assert cid is not None
            fake.finish(cid, "ok", **_result("incremental", k))
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == EXIT["ok"], (out, err)
    version, cal = fake.calibrations_set[ENC]
    assert version == 1 and cal is not None and cal.end_stops == 2
    assert (
        f"calibration v1 in force: valve ratio {cal.ratio_error:+.2%} ± {cal.sigma_ratio:.2%}, "
        "4 points, 2 at end stops"
    ) in out, out
    assert (
        "next: move the piston against its − end stop and mark it there (the service reads "
        "the encoder; no check runs)"
    ) in out
    assert "next: move the piston against its + end stop and mark it there" in out
    assert f"+ end stop marked: the encoder reads {sim.stop_reading(1) * 1e3:+.3f} mm" in out
    assert "next: move the piston to 82–92 % of the − half-stroke" in out
    assert "[bold" not in out  # no markup shown as text
    assert out.count("homing ok") == 4 and "✓ + end" in out


def test_one_point_with_at_and_its_exit_code(env: Env) -> None:
    fake = env.fake
    for outcome, code in (("ok", EXIT["ok"]), ("aborted", EXIT["aborted"])):
        n = len(fake.started)
        proc = spawn(env, ABS, "--at", "inside", "--json")
        try:
            assert fake.wait_started(n + 1, 30.0), proc.poll()
            cid = fake.get_actuator(ABS).active_check_id
            assert cid is not None
            if outcome == "ok":
                fake.finish(cid, "ok", **_result("absolute", 1))
            else:
                fake.finish(cid, "aborted", reason="no window")
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
        assert proc.returncode == code, (outcome, out, err)
        st = json.loads(out)  # only the JSON on stdout; the check's line on stderr
        assert st["aid"] == ABS and st["session"] is True
        assert f"{cid}: self_check {outcome}" in err
    assert [s["done"] for s in st["plan"]["steps"]] == [False, True, False, False]
    r = cli(env, "commission", ABS, "--status", "--json")
    assert r.returncode == EXIT["ok"] and json.loads(r.stdout)["plan"]["points"] == 1


def test_exit_codes_of_refusals_and_stopping(env: Env) -> None:
    r = cli(env, "commission", "nobody", "--status")
    assert r.returncode == EXIT["refused"] and "actuator_not_found" in r.stderr, r.stderr
    r = cli(env, "commission", ABS, "--finish", token=READ)
    assert r.returncode == EXIT["refused"] and "insufficient_scope" in r.stderr, r.stderr
    r = cli(env, "commission", ABS, "--finish")
    assert r.returncode == EXIT["refused"] and "calibration_refused" in r.stderr, r.stderr
    assert "two or more points" in r.stderr
    assert cli(env, "commission", ABS, "--at", "middle").returncode == EXIT["usage"]
    proc = spawn(env, ENC)
    out, _ = proc.communicate("q\n", timeout=60)
    assert proc.returncode == 130 and "stopped; run `standstill commission` again" in out
    assert env.fake.started == []  # nothing was run
