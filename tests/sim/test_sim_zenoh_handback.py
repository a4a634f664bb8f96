"""Over real Zenoh: the service process dies (SIGKILL) mid-excitation; the plant adapter
process holds the chambers, hands them back after 0.5 s of silence, and the piston stays.

A ``standstill plant`` process serves one actuator at +20 mm (its chambers very
unequal there: 6:1); a ``standstill serve --check`` process homes it. When the
service's live feed shows the excitation, the service gets SIGKILL: no release,
no last command. The adapter's ``stats`` (its test hooks: the simulator's true
position and force) tell what the piston did.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import zenoh

from ..support.zenoh_util import (
    ROOT,
    Collector,
    endpoint,
    free_port,
    get_json,
    peer_config,
    plant_process,
)

pytestmark = pytest.mark.zenoh

AID = "kill-1"
Y0 = 0.020
PLANT = f"""
[[actuator]]
aid = "{AID}"
y_m = {Y0!r}
incremental_offset_m = 0.0042
seed = 21
"""


def _stats(obs: zenoh.Session) -> dict[str, Any]:
    replies = get_json(obs, f"plant/{AID}/stats")
    assert replies and replies[0][0] == "ok", replies
    out: dict[str, Any] = replies[0][1]
    return out


def test_service_killed_mid_excitation_leaves_the_piston_where_it_was(tmp_path: Path) -> None:
    pp = free_port()
    with (
        plant_process(PLANT, tmp_path, "plant", listen=[pp], connect=[]) as plant,
        zenoh.open(peer_config(connect=[pp])) as obs,
    ):
        deadline = time.monotonic() + 60.0
        while not get_json(obs, f"plant/{AID}/stats", timeout_s=2.0):
            assert time.monotonic() < deadline and plant.poll() is None, "plant did not start"
        before = _stats(obs)
        assert before["true_y_m"] == pytest.approx(Y0, abs=1e-12)
        live = Collector(obs, f"diag/{AID}/live")
        log = open(tmp_path / "service.log", "wb")  # noqa: SIM115 - closed below
        service = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--no-http", "--instance", "doomed",
             "--check", f"{AID}:homing", "-e", endpoint(pp), "--no-multicast-scouting",
             "-m", "peer"],
            cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1",
                 "STANDSTILL_STORE__PATH": str(tmp_path / "svc.sqlite3")},
        )  # fmt: skip
        try:
            first = live.wait_for(lambda k, o: o.get("phase") == "excite", 60.0)
            assert first is not None, (tmp_path / "service.log").read_text()[-2000:]
            t_ex = float(first["t"])
            # 0.3 s into the excitation: the chambers are pressurised and swinging
            assert live.wait_for(lambda k, o: float(o["t"]) > t_ex + 0.3, 10.0) is not None
            service.send_signal(signal.SIGKILL)
            service.wait(10.0)
        finally:
            if service.poll() is None:
                service.kill()
                service.wait(10.0)
            log.close()
            live.close()
        killed = _stats(obs)
        cid = next(iter(killed["checks"]))
        # the adapter holds, hands back after 0.5 s of silence, and rests vented again
        deadline = time.monotonic() + 20.0
        while True:
            after = _stats(obs)
            acc = after["checks"][cid]["account"]
            if acc["handback_end_t"] is not None and after["t"] > acc["handback_end_t"] + 1.0:
                break
            assert time.monotonic() < deadline, after
            time.sleep(0.1)
        assert acc["release_reason"] == "no command for 0.5 s"
        assert after["counters"]["holds"] >= 1 and after["counters"]["handbacks"] == 1
        assert after["mode"] == "vent" and not after["granted"]
        assert after["true_y_m"] == pytest.approx(Y0, abs=5e-6)
        assert acc["local_max_abs_dy_m"] <= 5e-6
        assert acc["local_max_abs_df_n"] < 120.0  # while the adapter drove the valves
        assert abs(after["true_force_n"] - acc["true_f0_n"]) < 10.0
        assert acc["true_f0_n"] == pytest.approx(0.0, abs=1.0)  # the vented rest
