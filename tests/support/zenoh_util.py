"""Helpers of the networked tests: loopback peers, a plant adapter subprocess, observers."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh

from bench.cluster import free_port as free_port
from service.protocol.zenoh_config import ZenohOptions, build_config

ROOT = Path(__file__).resolve().parents[2]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def peer_config(listen: list[int] | None = None, connect: list[int] | None = None) -> zenoh.Config:
    """A peer with multicast scouting off and explicit loopback endpoints."""
    return build_config(
        ZenohOptions(
            mode="peer",
            listen=[endpoint(p) for p in (listen or [])],
            connect=[endpoint(p) for p in (connect or [])],
            no_multicast_scouting=True,
        )
    )


@contextmanager
def plant_process(
    toml_text: str, tmp: Path, name: str, listen: list[int], connect: list[int]
) -> Iterator[subprocess.Popen[bytes]]:
    """``standstill plant --plant <file>`` in a subprocess; SIGTERM (then kill) on exit."""
    cfg = tmp / f"{name}.toml"
    cfg.write_text(toml_text)
    args = [
        sys.executable,
        "-m",
        "plant_adapter.cli",
        "--plant",
        str(cfg),
        "--no-multicast-scouting",
        "-m",
        "peer",
    ]
    args += [x for p in listen for x in ("-l", endpoint(p))]
    args += [x for p in connect for x in ("-e", endpoint(p))]
    log = open(tmp / f"{name}.log", "wb")  # noqa: SIM115 - closed below
    proc = subprocess.Popen(
        args,
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        yield proc
    finally:
        stop_process(proc)
        log.close()


def stop_process(proc: subprocess.Popen[bytes], timeout_s: float = 10.0) -> int | None:
    """SIGTERM, wait, SIGKILL if needed; the exit status."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)
    return proc.returncode


class Collector:
    """Collects JSON samples of one key expression; wait for a predicate without sleeping."""

    def __init__(self, session: zenoh.Session, key: str, remote_only: bool = False) -> None:
        self.items: list[tuple[str, dict[str, Any]]] = []
        self._cond = threading.Condition()
        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        self._sub = session.declare_subscriber(key, self._on, allowed_origin=origin)

    def _on(self, sample: zenoh.Sample) -> None:
        try:
            obj = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if not isinstance(obj, dict):
            return
        with self._cond:
            self.items.append((str(sample.key_expr), obj))
            self._cond.notify_all()

    def wait_for(
        self, pred: Callable[[str, dict[str, Any]], bool], timeout_s: float
    ) -> dict[str, Any] | None:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for k, o in self.items:
                    if pred(k, o):
                        return o
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(left)

    def matching(self, pred: Callable[[str, dict[str, Any]], bool]) -> list[dict[str, Any]]:
        with self._cond:
            return [o for k, o in self.items if pred(k, o)]

    def close(self) -> None:
        self._sub.undeclare()  # type: ignore[no-untyped-call]


def get_json(session: zenoh.Session, selector: str, timeout_s: float = 5.0) -> list[Any]:
    """Every reply of a get: ("ok", obj) or ("err", obj)."""
    out: list[Any] = []
    for r in session.get(selector, timeout=timeout_s):
        if r.ok is not None:
            out.append(("ok", json.loads(r.ok.payload.to_bytes())))
        elif r.err is not None:
            try:
                out.append(("err", json.loads(r.err.payload.to_bytes())))
            except ValueError:
                out.append(("err", {"error": r.err.payload.to_string()}))
    return out


class Latest:
    """The newest JSON sample of a key, kept by Zenoh itself (a ring of one): no Python runs
    per sample, so a 1 kHz stream costs the process under test nothing."""

    def __init__(self, session: zenoh.Session, key: str, remote_only: bool = False) -> None:
        origin = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        self._sub = session.declare_subscriber(
            key, zenoh.handlers.RingChannel(1), allowed_origin=origin
        )
        self._last: dict[str, Any] | None = None

    def get(self) -> dict[str, Any] | None:
        """The newest sample (the last one seen if none came since); None if none ever came."""
        s = self._sub.try_recv()
        if s is not None:
            obj = json.loads(s.payload.to_bytes())
            if isinstance(obj, dict):
                self._last = obj
        return self._last

    def close(self) -> None:
        self._sub.undeclare()  # type: ignore[no-untyped-call]


class Queued:
    """Every JSON sample of a key, queued by Zenoh (a FIFO) and decoded when asked for: no
    Python runs per sample while the test waits."""

    def __init__(self, session: zenoh.Session, key: str, capacity: int = 1 << 16) -> None:
        self._sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(capacity))
        self.items: list[dict[str, Any]] = []

    def drain(self) -> list[dict[str, Any]]:
        """Everything received so far, in order."""
        while True:
            s = self._sub.try_recv()
            if s is None:
                return self.items
            obj = json.loads(s.payload.to_bytes())
            if isinstance(obj, dict):
                self.items.append(obj)

    def close(self) -> None:
        self.drain()
        self._sub.undeclare()  # type: ignore[no-untyped-call]
