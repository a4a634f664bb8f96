"""Real processes on loopback for the process-level faults: a router, the simulated plant
adapter and ``standstill serve``, each restartable, and an observer session.

Topology (the recommended deployment's, without its TLS and ACL, which
``tests/e2e/test_security_*.py`` cover): one Zenoh router; the plant adapter, the service
and the observer are its clients; multicast scouting is off, every endpoint explicit.
The observer records every ``diag/*/result`` with its arrival time and asks the plant's
``stats`` queryable for the truth (the simulated piston's true position, the plant's
account of each check's grant, release and hand-back).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from bench.cluster import Proc, _ep, free_port
from service.protocol.zenoh_config import ZenohOptions, build_config

__all__ = ["Proc", "Stack", "stack", "free_port", "rss_mb"]

ROOT = Path(__file__).resolve().parents[2]


def rss_mb(pid: int) -> float:
    """Resident set size of a process (and not its children), MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for {pid}")


@dataclass
class Seen:
    """What the observer saw, under one condition: wait for it without sleeping."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    results: dict[str, dict[str, Any]] = field(default_factory=dict)
    result_times: dict[str, float] = field(default_factory=dict)
    releases: list[tuple[float, str, dict[str, Any]]] = field(default_factory=list)
    members: set[str] = field(default_factory=set)
    actuators: set[str] = field(default_factory=set)

    def wait(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(pred, timeout_s)


class Stack:
    """Router, plant adapter, service and observer on loopback (module docstring).

    Parameters
    ----------
    tmp : Path
        Logs, settings and the database.
    plant_toml : str
        The adapter's ``--plant`` file.
    settings : mapping
        TOML text per section of the service's settings (``store`` and ``http`` are set
        here unless given).
    instance : str
        The service instance id.
    http : bool
        Run the REST process too (its port is :attr:`http_port`, its write token
        :attr:`token`).
    """

    def __init__(
        self,
        tmp: Path,
        plant_toml: str,
        settings: Mapping[str, str] | None = None,
        instance: str = "faults",
        http: bool = False,
    ) -> None:
        self.tmp = tmp
        self.instance = instance
        self.router_port = free_port()
        self.http_port = free_port() if http else None
        self.token = "fault-suite-write-token-0123456789abcdef"
        (tmp / "db").mkdir(exist_ok=True)
        self.db = tmp / "db" / "history.sqlite3"
        py = sys.executable
        ep = _ep(self.router_port)
        self.router = Proc(
            "router", [py, "-m", "service.router", "-l", ep, "--no-multicast-scouting"],
            tmp / "router.log",
        )
        (tmp / "plant.toml").write_text(plant_toml)
        self.plant = Proc(
            "plant",
            [py, "-m", "plant_adapter.cli", "--plant", str(tmp / "plant.toml"), "-m", "client",
             "-e", ep, "--no-multicast-scouting"],
            tmp / "plant.log",
        )  # fmt: skip
        sections = {
            "store": f"path = {str(self.db)!r}",
            "http": (
                f"port = {self.http_port}\ntokens = [{self.token!r}]"
                if http else "enabled = false"
            ),
            **dict(settings or {}),
        }
        lines = [f"instance = {instance!r}", ""]
        for sec, body in sections.items():
            lines += [f"[{sec}]", body, ""]
        (tmp / "service.toml").write_text("\n".join(lines))
        args = [py, "-m", "service.cli", "serve", "--settings", str(tmp / "service.toml"),
                "-m", "client", "-e", ep, "--no-multicast-scouting"]
        if not http:
            args.append("--no-http")
        self.service = Proc("service", args, tmp / "service.log")
        self.seen = Seen()
        self.session: zenoh.Session | None = None
        self._decls: list[Any] = []

    # ------------------------------------------------------------ lifetime
    def start(self) -> Stack:
        self.router.start()
        self.wait_port(self.router_port, self.router)
        conf = build_config(ZenohOptions(mode="client", connect=[_ep(self.router_port)],
                                         no_multicast_scouting=True))
        self.session = s = zenoh.open(conf)
        self._decls = [
            s.declare_subscriber("diag/*/result", self._on_result),
            s.declare_subscriber("plant/*/valves/release", self._on_release),
            s.liveliness().declare_subscriber("diag/service/*", self._on_member, history=True),
            s.liveliness().declare_subscriber("plant/*", self._on_plant, history=True),
        ]
        self.plant.start()
        self.service.start()
        return self

    def close(self) -> None:
        self.service.stop()
        self.plant.stop()
        for d in self._decls:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._decls = []
        if self.session is not None:
            self.session.close()  # type: ignore[no-untyped-call]
            self.session = None
        self.router.stop()

    @staticmethod
    def wait_port(port: int, proc: Proc, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not proc.alive():
                raise RuntimeError(f"{proc.name} exited; see {proc.log}")
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                    return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError(f"{proc.name} does not listen on {port}; see {proc.log}")

    def restart_router(self) -> float:
        """SIGKILL the router and start it again on its port; the time of the kill."""
        t = self.router.kill()
        self.router.start()
        self.wait_port(self.router_port, self.router)
        return t

    # ---------------------------------------------------------- observing
    def _on_result(self, smp: zenoh.Sample) -> None:
        try:
            r = json.loads(smp.payload.to_bytes())
        except (ValueError, RecursionError):
            return  # a forged one (the fuzz puts on diag/**)
        if not isinstance(r, dict) or not isinstance(r.get("check_id"), str):
            return
        with self.seen.cond:
            cid = str(r.get("check_id"))
            self.seen.results[cid] = r
            self.seen.result_times[cid] = time.monotonic()
            self.seen.cond.notify_all()

    def _on_release(self, smp: zenoh.Sample) -> None:
        try:
            r = json.loads(smp.payload.to_bytes())
        except (ValueError, RecursionError):
            return
        with self.seen.cond:
            self.seen.releases.append((time.monotonic(), str(smp.key_expr), r))
            self.seen.cond.notify_all()

    def _on_member(self, smp: zenoh.Sample) -> None:
        inst = str(smp.key_expr).rsplit("/", 1)[-1]
        with self.seen.cond:
            if smp.kind == zenoh.SampleKind.PUT:
                self.seen.members.add(inst)
            else:
                self.seen.members.discard(inst)
            self.seen.cond.notify_all()

    def _on_plant(self, smp: zenoh.Sample) -> None:
        aid = str(smp.key_expr).rsplit("/", 1)[-1]
        with self.seen.cond:
            if smp.kind == zenoh.SampleKind.PUT:
                self.seen.actuators.add(aid)
            else:
                self.seen.actuators.discard(aid)
            self.seen.cond.notify_all()

    # ------------------------------------------------------------- acting
    def gets(self, selector: str, payload: bytes | None = None,
             timeout_s: float = 5.0) -> list[tuple[str, Any]]:
        """Every reply of one get: ``("ok", obj)`` or ``("err", obj)``."""
        assert self.session is not None
        out: list[tuple[str, Any]] = []
        for r in self.session.get(selector, payload=payload, timeout=timeout_s):
            if r.ok is not None:
                raw = r.ok.payload.to_bytes()
                try:
                    out.append(("ok", json.loads(raw)))
                except (ValueError, RecursionError):
                    out.append(("ok", raw))
            elif r.err is not None:
                try:
                    out.append(("err", json.loads(r.err.payload.to_bytes())))
                except (ValueError, RecursionError):
                    out.append(("err", r.err.payload.to_string()))
        return out

    def api(self, op: str, args: Mapping[str, Any] | None = None, timeout_s: float = 10.0) -> Any:
        """The service's own API operation ``op``; its ``ok`` body."""
        replies = self.gets(f"diag/service/{self.instance}/api/{op}",
                            json.dumps(dict(args or {})).encode(), timeout_s)
        assert replies, f"no reply to api/{op}"
        what, body = replies[0]
        assert what == "ok", (op, body)
        return body["ok"]

    def wait_service(self, aids: list[str], timeout_s: float = 90.0) -> None:
        """The service is up and has described every one of ``aids``."""
        deadline = time.monotonic() + timeout_s
        if not self.seen.wait(lambda: self.instance in self.seen.members, timeout_s):
            raise TimeoutError(f"the service did not come up; see {self.service.log}")
        while time.monotonic() < deadline:
            try:
                acts = {a["aid"]: a for a in self.api("actuators", timeout_s=5.0)}
            except AssertionError:
                acts = {}
            if all(a in acts and acts[a].get("present") and acts[a].get("sensor_kind")
                   for a in aids):
                return
            time.sleep(0.2)
        raise TimeoutError(f"actuators {aids} not described; see {self.service.log}")

    def start_check(self, aid: str, kind: str = "homing") -> str:
        """``diag/<aid>/check?kind=...``; the check id (the get must be accepted)."""
        replies = self.gets(f"diag/{aid}/check?kind={kind}")
        assert len(replies) == 1 and replies[0][0] == "ok", replies
        return str(replies[0][1]["check_id"])

    def wait_result(self, cid: str, timeout_s: float = 60.0) -> dict[str, Any]:
        if not self.seen.wait(lambda: cid in self.seen.results, timeout_s):
            raise AssertionError(f"no result of {cid}; see {self.service.log}\n"
                                 + self.diagnose(cid))
        return self.seen.results[cid]

    def diagnose(self, cid: str) -> str:
        """What the service says of ``cid``, its log lines about it and every thread's
        stack (SIGUSR1, ``standstill serve``'s faulthandler): for a failure seen in CI
        only, where the log itself is gone."""
        out = []
        try:
            out.append(f"check: {self.api('check', {'check_id': cid}, timeout_s=3.0)}")
        except Exception as exc:  # noqa: BLE001 - a diagnosis never raises
            out.append(f"check: {type(exc).__name__}: {exc}")
        size = self.service.log.stat().st_size
        if self.service.alive():
            os.kill(self.service.pid, signal.SIGUSR1)  # the service alone, not its group
            time.sleep(1.0)
        text = self.service.log.read_text(errors="replace")
        out += [ln for ln in text[:size].splitlines() if cid in ln][-12:]
        out += ["--- threads (SIGUSR1):", text[size:][-6000:]]
        return "\n".join(out)

    def stats(self, aid: str, timeout_s: float = 5.0) -> dict[str, Any]:
        """The plant's ``stats`` of ``aid`` (the simulator's truth among them)."""
        for what, body in self.gets(f"plant/{aid}/stats", timeout_s=timeout_s):
            if what == "ok" and isinstance(body, dict):
                return body
        raise RuntimeError(f"no stats of {aid}")

    def wait_stats(self, aid: str, pred: Callable[[dict[str, Any]], bool],
                   timeout_s: float = 20.0) -> dict[str, Any]:
        """Poll the plant's ``stats`` until ``pred`` holds (the plant has no event for it)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                st = self.stats(aid, timeout_s=2.0)
                if pred(st):
                    return st
            except RuntimeError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"plant stats of {aid} never satisfied the condition")
            time.sleep(0.1)

    def wait_driving(self, aid: str, cid: str, timeout_s: float = 20.0) -> dict[str, Any]:
        """Wait until the plant applies the check's commands past its baseline (0.35 s in)."""
        return self.wait_stats(
            aid,
            lambda st: (acc := st["checks"].get(cid, {}).get("account")) is not None
            and acc.get("first_command_t") is not None and st["t"] - acc["granted_t"] > 0.6,
            timeout_s,
        )


@contextmanager
def stack(tmp: Path, plant_toml: str, **kw: Any) -> Iterator[Stack]:
    """A started :class:`Stack`, closed on exit."""
    s = Stack(tmp, plant_toml, **kw)
    try:
        s.start()
        yield s
    finally:
        s.close()


def truth(st: dict[str, Any], cid: str) -> tuple[float, float | None, dict[str, Any]]:
    """From the plant's stats after a check: (largest true |y − y0| the plant knows of, m;
    its hand-back's end in plant time or None; the account)."""
    acc = st["checks"][cid]["account"]
    moved = abs(float(st["true_y_m"]) - float(acc["true_y0_m"]))
    return max(moved, float(acc["local_max_abs_dy_m"])), acc.get("handback_end_t"), acc
