"""``standstill status | run | history`` against a real HTTP server: exit codes and output.

The REST app runs under uvicorn on a loopback port (:class:`~service.api.server.HttpServer`)
in front of the scripted port :class:`tests.fake_service.FakePort`; the client runs as a
process of its own (``python -m service.cli``), as a person or a script runs it. A test
ends each check itself once the client follows it live.
"""

from __future__ import annotations

import contextlib
import json
import os
import pty
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from service.api import create_app
from service.api.server import HttpServer
from service.cli import client as cli_module
from service.settings import Settings

from ..support.fake_service import FakePort
from ..support.zenoh_util import ROOT, free_port

TOKEN = "cli-write-token-0123"
READ = "cli-read-token-0123"
EXIT = {"ok": 0, "fault": 1, "usage": 2, "aborted": 3, "refused": 4, "unreachable": 5,
        "timeout": 6}  # fmt: skip


@dataclass
class Env:
    fake: FakePort
    url: str
    tmp: Path


@pytest.fixture(scope="module")
def env(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Env]:
    tmp = tmp_path_factory.mktemp("cli")
    settings = Settings(
        instance="cli-fake",
        store={"path": tmp / "checks.sqlite3"},
        http={"tokens": [TOKEN], "read_tokens": [READ]},
    )
    with FakePort(settings) as fake:
        for aid in ("abs-ok", "abs-fault", "abs-abort", "abs-busy", "abs-slow", "abs-nowait"):
            fake.add(aid, "absolute")
        fake.add("home-c", "incremental")
        fake.add("gone-c", "incremental", present=False)
        with HttpServer(create_app(settings, fake), "127.0.0.1", 0) as http:
            yield Env(fake, http.url, tmp)


def base_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("STANDSTILL_")}
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


def cli(
    env: Env, *args: str, token: str | None = TOKEN, url: str | None = None, **extra: str
) -> subprocess.CompletedProcess[str]:
    e = base_env(STANDSTILL_URL=url or env.url, **extra)
    if token is not None:
        e["STANDSTILL_TOKEN"] = token
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args],
        cwd=ROOT, env=e, capture_output=True, text=True, timeout=60,
    )  # fmt: skip


def spawn(env: Env, *args: str) -> subprocess.Popen[str]:
    e = base_env(STANDSTILL_URL=env.url, STANDSTILL_TOKEN=TOKEN)
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli", *args],
        cwd=ROOT, env=e, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


def follow_and_finish(env: Env, aid: str, outcome: str, **fields: object) -> tuple[int, str, str]:
    """``run AID --wait``; once it follows the check live, drive and end it."""
    n = len(env.fake.started)
    proc = spawn(env, "run", aid, "--kind", "self_check", "--wait")
    try:
        assert env.fake.wait_started(n + 1, 30.0), proc.poll()
        cid = env.fake.get_actuator(aid).active_check_id
        assert cid is not None
        assert env.fake.wait_subscribers(cid, 1, 30.0), "the client does not follow the check"
        for i, phase in enumerate(("baseline", "pressurise", "excite", "excite", "restore")):
            sample = {"t": 10.0 + i * 0.1, "y_hat": -0.002 + 1e-5 * i, "criterion": 0.5,
                      "force_n": 1.0, "p_t": 2e5, "phase": phase}  # fmt: skip
            env.fake.emit(cid, sample)
        env.fake.finish(cid, outcome, "" if outcome == "ok" else f"it was {outcome}", **fields)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, out, err


# ------------------------------------------------------------------ the codes
def test_the_exit_codes_are_the_documented_ones() -> None:
    m = cli_module
    assert (m.EXIT_OK, m.EXIT_FAULT, m.EXIT_USAGE, m.EXIT_ABORTED, m.EXIT_REFUSED,
            m.EXIT_UNREACHABLE, m.EXIT_TIMEOUT) == tuple(EXIT.values())  # fmt: skip
    helptext = subprocess.run(
        [sys.executable, "-m", "service.cli", "run", "--help"],
        cwd=ROOT, env=base_env(), capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    readme = (ROOT / "README.md").read_text()
    for name, code in EXIT.items():
        assert f"  {code}  {name}" in helptext, (name, helptext)
        assert f"| {code} | {name} |" in readme, name


def test_run_and_wait_exits_with_the_outcome(env: Env) -> None:
    rc, out, err = follow_and_finish(env, "abs-ok", "ok")
    assert rc == EXIT["ok"], (out, err)
    assert "self_check ok · y -9.930 ± 0.195 mm" in out, out
    assert "running" in err or "queued" in err, err

    rc, out, err = follow_and_finish(env, "abs-fault", "fault", residual_m=1.5e-3)
    assert rc == EXIT["fault"], (out, err)
    assert "self_check fault" in out and "residual +1.500 mm" in out and "it was fault" in out

    rc, out, err = follow_and_finish(env, "abs-abort", "aborted")
    assert rc == EXIT["aborted"], (out, err)
    assert "self_check aborted" in out and "it was aborted" in out


def test_the_progress_bar_follows_the_phases_on_a_terminal(env: Env) -> None:
    """On a terminal (a pty here) the bar moves phase by phase, with the live estimate."""
    master, slave = pty.openpty()
    n = len(env.fake.started)
    e = base_env(STANDSTILL_URL=env.url, STANDSTILL_TOKEN=TOKEN, TERM="xterm", COLUMNS="120")
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "run", "abs-ok", "--kind", "self_check", "--wait"],
        cwd=ROOT, env=e, stdout=subprocess.PIPE, stderr=slave, text=True,
    )  # fmt: skip
    os.close(slave)
    screen = PtyReader(master)
    try:
        assert env.fake.wait_started(n + 1, 30.0)
        cid = env.fake.get_actuator("abs-ok").active_check_id
        assert cid is not None and env.fake.wait_subscribers(cid, 1, 30.0)
        for i, phase in enumerate(("pressurise", "excite", "restore")):
            y = -0.001 * (i + 1)
            env.fake.emit(cid, {"t": 10.0 + i, "y_hat": y, "criterion": 0.5, "force_n": 1.0,
                                "p_t": 2e5, "phase": phase})  # fmt: skip
            assert screen.wait_for(f"{cid} {phase}", 15.0), screen.text()[-500:]
            assert screen.wait_for(f"ŷ {y * 1e3:+.3f} mm", 15.0), screen.text()[-500:]
        env.fake.finish(cid, "ok")
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        screen.close()
    assert proc.returncode == EXIT["ok"]
    assert screen.wait_for(f"{cid} ok", 5.0)
    assert "self_check ok" in out


class PtyReader:
    """What a process writes to a pty, readable while it runs."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self._buf = bytearray()
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while True:
            try:
                chunk = os.read(self.fd, 4096)
            except OSError:
                chunk = b""
            with self._cond:
                if not chunk:
                    self._cond.notify_all()
                    return
                self._buf += chunk
                self._cond.notify_all()

    def text(self) -> str:
        with self._cond:
            return self._buf.decode(errors="replace")

    def wait_for(self, s: str, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(
                lambda: s in self._buf.decode(errors="replace") or not self._thread.is_alive(),
                timeout_s,
            ) and s in self._buf.decode(errors="replace")

    def close(self) -> None:
        with contextlib.suppress(OSError):
            os.close(self.fd)


def test_run_json_gives_the_result_object(env: Env) -> None:
    n = len(env.fake.started)
    proc = spawn(env, "run", "home-c", "--kind", "homing", "--wait", "--json")
    try:
        assert env.fake.wait_started(n + 1, 30.0)
        cid = env.fake.get_actuator("home-c").active_check_id
        assert cid is not None and env.fake.wait_subscribers(cid, 1, 30.0)
        env.fake.finish(cid, "ok", resolution_m=1e-6, offset_counts=7370, home_offset_counts=-9930)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == EXIT["ok"], err
    body = json.loads(out)
    assert body["check_id"] == cid and body["offset_counts"] == 7370
    assert body["home_offset_counts"] == -9930


def test_run_without_wait_returns_once_queued(env: Env) -> None:
    r = cli(env, "run", "abs-nowait", "--kind", "self_check", "--json")
    assert r.returncode == EXIT["ok"], r.stderr
    acc = json.loads(r.stdout)
    assert acc["aid"] == "abs-nowait" and acc["state"] in ("queued", "running")
    env.fake.finish(acc["check_id"], "ok")


def test_refusals_exit_4_with_the_reason(env: Env) -> None:
    cid = env.fake.start_check("abs-busy", "self_check").check_id
    try:
        r = cli(env, "run", "abs-busy", "--kind", "self_check")
        assert r.returncode == EXIT["refused"] and "check_already_running" in r.stderr, r.stderr
    finally:
        env.fake.finish(cid, "ok")
    cases = [
        (("run", "nobody", "--kind", "homing"), TOKEN, "actuator_not_found"),
        (("run", "abs-ok", "--kind", "homing"), TOKEN, "wrong_sensor"),
        (("run", "gone-c", "--kind", "homing"), TOKEN, "actuator_not_present"),
        (("run", "abs-ok", "--kind", "self_check"), None, "auth_required"),
        (("run", "abs-ok", "--kind", "self_check"), READ, "insufficient_scope"),
        (("run", "abs-ok", "--kind", "self_check"), "not-a-token", "invalid_token"),
        (("history", "nobody"), TOKEN, "actuator_not_found"),
    ]
    for args, token, code in cases:
        r = cli(env, *args, token=token)
        assert r.returncode == EXIT["refused"], (args, r.returncode, r.stderr)
        assert code in r.stderr, (args, r.stderr)


def test_an_unreachable_api_exits_5() -> None:
    url = f"http://127.0.0.1:{free_port()}"  # nobody listens
    r = subprocess.run(
        [sys.executable, "-m", "service.cli", "status", "--url", url, "--timeout", "2"],
        cwd=ROOT, env=base_env(), capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == EXIT["unreachable"], r.stderr
    assert "Connection refused" in r.stderr or url in r.stderr


def test_usage_errors_exit_2(env: Env, tmp_path: Path) -> None:
    assert cli(env, "run", "abs-ok").returncode == EXIT["usage"]  # no --kind
    assert cli(env, "run", "abs-ok", "--kind", "calibrate").returncode == EXIT["usage"]
    r = cli(env, "status", "--token-file", str(tmp_path / "missing"))
    assert r.returncode == EXIT["usage"] and "token file" in r.stderr
    empty = tmp_path / "empty"
    empty.write_text("# nothing here\n\n")
    r = cli(env, "status", "--token-file", str(empty))
    assert r.returncode == EXIT["usage"] and "holds no token" in r.stderr


def test_the_token_comes_from_a_file_or_the_environment(env: Env, tmp_path: Path) -> None:
    f = tmp_path / "token"
    f.write_text(f"# the operator's token\nwrite:{TOKEN}\n")
    for how in ("option", "variable"):
        args = ("run", "abs-nowait", "--kind", "self_check", "--json")
        if how == "option":
            r = cli(env, *args, "--token-file", str(f), token=None)
        else:
            r = cli(env, *args, token=None, STANDSTILL_TOKEN_FILE=str(f))
        assert r.returncode == EXIT["ok"], (how, r.stderr)
        env.fake.finish(json.loads(r.stdout)["check_id"], "ok")
    assert cli_module.read_token(None, {"STANDSTILL_TOKEN": " t1 "}) == "t1"
    assert cli_module.read_token(None, {}) is None
    # the file wins over the variable
    assert cli_module.read_token(str(f), {"STANDSTILL_TOKEN": "other"}) == TOKEN


def test_wait_timeout_exits_6_and_leaves_the_check(env: Env) -> None:
    n = len(env.fake.started)
    t0 = time.monotonic()
    r = cli(env, "run", "abs-slow", "--kind", "self_check", "--wait", "--wait-timeout", "1.5")
    took = time.monotonic() - t0
    assert r.returncode == EXIT["timeout"], r.stderr
    assert took < 1.5 + 6.0, took  # the deadline holds between the stream's pings (15 s)
    assert "may still run" in r.stderr
    assert len(env.fake.started) == n + 1
    cid = env.fake.get_actuator("abs-slow").active_check_id
    assert cid is not None  # still running: a timeout only stops the waiting
    env.fake.finish(cid, "ok")


# ------------------------------------------------------------------ status, history
def test_status_lists_every_actuator_with_its_health(env: Env) -> None:
    r = cli(env, "status", "--no-color")
    assert r.returncode == EXIT["ok"], r.stderr
    assert "service cli-fake" in r.stdout and "ready" in r.stdout
    for aid in ("abs-ok", "home-c", "gone-c"):
        assert aid in r.stdout
    j = cli(env, "status", "--json")
    body = json.loads(j.stdout)
    by = {a["aid"]: a for a in body["actuators"]}
    assert body["ready"]["ready"] is True
    assert by["gone-c"]["present"] is False
    assert {a["health"]["status"] for a in by.values()} <= {
        "NORMAL", "FAILURE", "CHECK_FUNCTION", "OFF_SPEC", "MAINTENANCE_REQUIRED"
    }  # fmt: skip


def test_history_lists_the_checks_newest_first(env: Env) -> None:
    cids = []
    for outcome in ("ok", "fault"):
        cid = env.fake.start_check("abs-fault", "self_check").check_id
        env.fake.finish(cid, outcome, residual_m=2e-3 if outcome == "fault" else 1e-5)
        cids.append(cid)
    r = cli(env, "history", "abs-fault", "--limit", "2", "--no-color")
    assert r.returncode == EXIT["ok"], r.stderr
    assert cids[1] in r.stdout and cids[0] in r.stdout
    assert r.stdout.index(cids[1]) < r.stdout.index(cids[0])  # newest first
    assert "+2.000" in r.stdout  # the fault's residual, mm
    j = json.loads(cli(env, "history", "abs-fault", "--json", "--outcome", "fault").stdout)
    assert j["items"][0]["check_id"] == cids[1]
    assert all(c["outcome"] == "fault" for c in j["items"])
