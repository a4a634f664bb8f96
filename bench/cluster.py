"""A fleet on loopback, in real processes: linked routers, service instances, a plant.

Used by ``tests/e2e/test_fleet.py`` and ``python -m bench.scaleout``::

    with Cluster(tmp, n_actuators=12, instances=3, routers=2) as c:
        c.wait_ready()
        ids = c.home(c.aids)
        c.kill_instance("diag-2")            # SIGKILL
        ...

Topology: router ``r1`` listens; router ``r2`` listens and connects to ``r1``
(more routers link to ``r1`` the same way). The simulated plant (one adapter
process, or several that share its actuators out) and ``diag-1`` are clients
of ``r1``; the other instances spread over the other routers. The observer
session of this process is a client of ``r1`` and sees everything:
instance tokens, leases (``diag/lease/*/*``, with the time each came and went),
check states and results; the plant's ``stats`` queryable says how many valve
commands each actuator got from a second driver (``received.second_source``).
Multicast scouting is off everywhere; every endpoint is explicit.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from service.engine.ownership import MemberInfo, owner_of
from service.protocol.zenoh_config import ZenohOptions, build_config

from .fleet import plant_toml

__all__ = ["Cluster", "Proc", "Observed", "free_port"]

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _ep(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


@dataclass
class Proc:
    """One process of the cluster, restartable with the same command line."""

    name: str
    args: list[str]
    log: Path
    env: Mapping[str, str] = field(default_factory=dict)
    popen: subprocess.Popen[bytes] | None = None
    starts: int = 0

    def start(self) -> Proc:
        """Start (again) with the same arguments; its output is appended to ``log``."""
        with open(self.log, "ab") as out:
            out.write(f"\n===== start {self.starts + 1}\n".encode())
            out.flush()
            self.popen = subprocess.Popen(
                self.args,
                cwd=ROOT,
                env={**os.environ, "PYTHONUNBUFFERED": "1", **self.env},
                stdout=out,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own process group, like a unit's cgroup
            )
        self.starts += 1
        return self

    @property
    def pid(self) -> int:
        return self.popen.pid if self.popen is not None else -1

    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def kill(self, sig: int = signal.SIGKILL) -> float:
        """Send ``sig`` to the process and its children (a service's REST process), as
        systemd signals a unit's control group; wait for the process to exit. The
        monotonic time of the signal."""
        t = time.monotonic()
        if self.popen is not None and self.popen.poll() is None:
            self.signal(sig)
            try:
                self.popen.wait(30.0)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(10.0)
        return t

    def signal(self, sig: int) -> float:
        """Send ``sig`` to the process group (no wait); the monotonic time it was sent."""
        t = time.monotonic()
        if self.popen is not None:
            try:
                os.killpg(self.popen.pid, sig)
            except ProcessLookupError:
                pass
        return t

    def stop(self) -> None:
        """SIGINT (the units' KillSignal), then SIGKILL after 20 s."""
        p = self.popen
        if p is None or p.poll() is not None:
            return
        self.signal(signal.SIGCONT)  # a stopped process cannot take SIGINT
        p.send_signal(signal.SIGINT)
        try:
            p.wait(20.0)
        except subprocess.TimeoutExpired:
            self.kill()


class Observed:
    """Thread-safe records of what the observer session saw; wait without sleeping."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.members: set[str] = set()
        self.leases: dict[str, set[str]] = {}
        self.lease_events: list[tuple[float, str, str, bool]] = []
        """(monotonic time, aid, instance, declared)."""
        self.member_events: list[tuple[float, str, bool]] = []
        self.results: dict[str, dict[str, Any]] = {}
        self.result_times: dict[str, float] = {}
        self.states: dict[str, dict[str, Any]] = {}
        """Latest ``diag/<aid>/state`` per check id."""

    def wait(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``pred()`` (called under the lock) holds; False on timeout."""
        with self.cond:
            return self.cond.wait_for(pred, timeout_s)


class Cluster:
    """Routers, instances and a plant on loopback (module docstring).

    Parameters
    ----------
    tmp : Path
        Where logs, settings files and databases go.
    n_actuators : int
        Simulated actuators (``ax-00`` ...; :func:`bench.fleet.plant_toml`).
    instances : int
        Service instances ``diag-1`` ...
    routers : int
        Linked routers (at least 1).
    seed : int
        The plant's seed (positions, offsets, valve gains).
    settings : mapping
        Extra TOML text per section for every instance, e.g. ``{"engine": "max_active = 2"}``.
    http_instance : str, optional
        The instance that also runs its REST process (its port is :attr:`http_port`).
    router_args : sequence of str
        More arguments of every router (``--cfg KEY:VALUE``).
    plants : int
        Adapter processes the plant's actuators are dealt to (one plant of
        ``n_actuators``, several gateways: each simulation loop its own core share).
    """

    def __init__(
        self,
        tmp: Path,
        n_actuators: int,
        instances: int = 3,
        routers: int = 2,
        seed: int = 1,
        settings: Mapping[str, str] | None = None,
        http_instance: str | None = None,
        router_args: Sequence[str] = (),
        plants: int = 1,
    ) -> None:
        if routers < 1 or instances < 1:
            raise ValueError("a cluster needs a router and an instance")
        self.tmp = tmp
        self.unanswered_gets = 0
        """Check gets nobody answered, asked again (:meth:`home`'s ``retries``)."""
        self.toml, self.truth = plant_toml(n_actuators, seed)
        self.aids = [t["aid"] for t in self.truth]
        self.router_ports = [free_port() for _ in range(routers)]
        self.http_port = free_port() if http_instance is not None else None
        py = sys.executable
        self.routers: list[Proc] = []
        for i, port in enumerate(self.router_ports):
            args = [py, "-m", "service.router", "-l", _ep(port), "--no-multicast-scouting"]
            if i > 0:
                args += ["-e", _ep(self.router_ports[0])]
            args += list(router_args)
            self.routers.append(Proc(f"r{i + 1}", args, tmp / f"r{i + 1}.log"))
        head, *blocks = self.toml.split("[[actuator]]")
        self.plants: list[Proc] = []
        for j in range(plants):  # actuators dealt round-robin to the adapter processes
            name = "plant" if plants == 1 else f"plant-{j + 1}"
            body = head + "".join("[[actuator]]" + b for b in blocks[j::plants])
            (tmp / f"{name}.toml").write_text(body)
            self.plants.append(Proc(
                name,
                [py, "-m", "plant_adapter.cli", "--plant", str(tmp / f"{name}.toml"),
                 "-m", "client", "-e", _ep(self.router_ports[0]), "--no-multicast-scouting",
                 "--report-interval-s", "5"],
                tmp / f"{name}.log",
            ))  # fmt: skip
        self.plant = self.plants[0]
        self.instances: dict[str, Proc] = {}
        self.router_of: dict[str, int] = {}
        extra = dict(settings or {})
        for k in range(1, instances + 1):
            name = f"diag-{k}"
            # diag-1 on r1 with the plant; the others spread over the other routers
            r = 0 if k == 1 or routers == 1 else 1 + (k - 2) % (routers - 1)
            self.router_of[name] = r
            http = name == http_instance
            path = tmp / f"{name}.toml"
            path.write_text(_settings_toml(name, tmp / f"{name}.sqlite3", extra, http,
                                           self.http_port))
            args = [py, "-m", "service.cli", "serve", "--settings", str(path), "-m", "client",
                    "-e", _ep(self.router_ports[r]), "--no-multicast-scouting"]
            if not http:
                args.append("--no-http")
            self.instances[name] = Proc(name, args, tmp / f"{name}.log")
        self.seen = Observed()
        self.session: zenoh.Session | None = None
        self._decls: list[Any] = []

    # ------------------------------------------------------------ lifetime
    def __enter__(self) -> Cluster:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Routers, the observer, the plant, then the instances."""
        for r in self.routers:
            r.start()
            self._wait_port(self.router_ports[self.routers.index(r)], r)
        conf = build_config(ZenohOptions(mode="client", connect=[_ep(self.router_ports[0])],
                                         no_multicast_scouting=True))
        self.session = s = zenoh.open(conf)
        o = self.seen
        self._decls = [
            s.liveliness().declare_subscriber("diag/service/*", self._on_member, history=True),
            s.liveliness().declare_subscriber("diag/lease/*/*", self._on_lease, history=True),
            s.declare_subscriber("diag/*/result", self._on_result),
            s.declare_subscriber("diag/*/state", self._on_state),
        ]
        del o
        for pl in self.plants:
            pl.start()
        for p in self.instances.values():
            p.start()

    def close(self) -> None:
        """Stop everything (instances first, with SIGINT), close the observer."""
        for p in self.instances.values():
            p.stop()
        for pl in self.plants:
            pl.stop()
        for d in self._decls:
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self._decls = []
        if self.session is not None:
            self.session.close()  # type: ignore[no-untyped-call]
            self.session = None
        for r in reversed(self.routers):
            r.stop()

    @staticmethod
    def _wait_port(port: int, proc: Proc, timeout_s: float = 30.0) -> None:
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

    # ---------------------------------------------------------- observing
    def _on_member(self, smp: zenoh.Sample) -> None:
        inst = str(smp.key_expr).rsplit("/", 1)[-1]
        put = smp.kind == zenoh.SampleKind.PUT
        with self.seen.cond:
            (self.seen.members.add if put else self.seen.members.discard)(inst)
            self.seen.member_events.append((time.monotonic(), inst, put))
            self.seen.cond.notify_all()

    def _on_lease(self, smp: zenoh.Sample) -> None:
        parts = str(smp.key_expr).split("/")
        if len(parts) != 4:
            return
        aid, inst = parts[2], parts[3]
        put = smp.kind == zenoh.SampleKind.PUT
        with self.seen.cond:
            hs = self.seen.leases.setdefault(aid, set())
            (hs.add if put else hs.discard)(inst)
            self.seen.lease_events.append((time.monotonic(), aid, inst, put))
            self.seen.cond.notify_all()

    def _on_result(self, smp: zenoh.Sample) -> None:
        try:
            r = json.loads(smp.payload.to_bytes())
        except ValueError:
            return
        with self.seen.cond:
            cid = str(r.get("check_id"))
            self.seen.results[cid] = r
            self.seen.result_times[cid] = time.monotonic()
            self.seen.cond.notify_all()

    def _on_state(self, smp: zenoh.Sample) -> None:
        try:
            st = json.loads(smp.payload.to_bytes())
        except ValueError:
            return
        with self.seen.cond:
            self.seen.states[str(st.get("check_id"))] = st
            self.seen.cond.notify_all()

    def sole_holders(self) -> dict[str, str]:
        """Actuators leased by exactly one instance now, and by whom."""
        with self.seen.cond:
            return {a: next(iter(h)) for a, h in self.seen.leases.items() if len(h) == 1}

    def expected_owner(self, aid: str) -> str | None:
        """The rendezvous owner of ``aid`` among the live members (no pins here)."""
        with self.seen.cond:
            members = [MemberInfo(m) for m in self.seen.members]
        return owner_of(aid, members)

    def wait_ready(self, timeout_s: float = 120.0, instances: Iterable[str] | None = None) -> None:
        """Every instance is up and every actuator is leased by exactly one of them, its
        rendezvous owner (the fleet has settled)."""
        want = set(instances if instances is not None else self.instances)
        aids = set(self.aids)

        def ok() -> bool:
            s = self.seen
            if not want <= s.members:
                return False
            members = [MemberInfo(m) for m in s.members]
            return all(s.leases.get(a) == {owner_of(a, members)} for a in aids)

        if not self.seen.wait(ok, timeout_s):
            with self.seen.cond:
                missing = sorted(a for a in aids if len(self.seen.leases.get(a, ())) != 1)
                members = sorted(self.seen.members)
            raise TimeoutError(f"not ready: members {members}, lease not single: {missing}")

    # ------------------------------------------------------------ acting
    def home(
        self, aids: Sequence[str], kind: str = "homing", retries: int = 0
    ) -> dict[str, str]:
        """``diag/<aid>/check?kind=…`` for each; the check id per actuator. A get nobody
        answered (an actuator whose lease is moving between instances) is asked again up
        to ``retries`` times, as a plant's script would after a timeout; each is counted in
        ``unanswered_gets``.

        Raises
        ------
        AssertionError
            A get had not exactly one answer, or was refused.
        """
        assert self.session is not None
        out: dict[str, str] = {}
        for aid in aids:
            for attempt in range(retries + 1):
                replies = []
                for r in self.session.get(f"diag/{aid}/check?kind={kind}", timeout=5.0):
                    if r.ok is not None:
                        replies.append(("ok", json.loads(r.ok.payload.to_bytes())))
                    elif r.err is not None:
                        replies.append(("err", json.loads(r.err.payload.to_bytes())))
                if replies or attempt == retries:
                    break
                self.unanswered_gets += 1
            assert len(replies) == 1, (aid, replies)
            what, body = replies[0]
            assert what == "ok", (aid, body)
            out[aid] = str(body["check_id"])
        return out

    def wait_results(self, check_ids: Iterable[str], timeout_s: float) -> bool:
        """Wait until every one of ``check_ids`` has a published result."""
        ids = set(check_ids)
        return self.seen.wait(lambda: ids <= set(self.seen.results), timeout_s)

    def kill_instance(self, name: str, sig: int = signal.SIGKILL) -> float:
        """Kill an instance; the monotonic time of the signal."""
        t = time.monotonic()
        self.instances[name].kill(sig)
        return t

    def restart_router(self, index: int, sig: int = signal.SIGKILL) -> float:
        """Kill router ``index`` and start it again on the same port; the kill's time."""
        r = self.routers[index]
        t = time.monotonic()
        r.kill(sig)
        r.start()
        self._wait_port(self.router_ports[index], r)
        return t

    def stats(self, aid: str) -> dict[str, Any]:
        """The plant's ``stats`` of ``aid``."""
        assert self.session is not None
        for r in self.session.get(f"plant/{aid}/stats", timeout=5.0):
            if r.ok is not None:
                out: dict[str, Any] = json.loads(r.ok.payload.to_bytes())
                return out
        raise RuntimeError(f"no stats of {aid}")

    def second_source(self) -> dict[str, int]:
        """Per actuator, valve commands the plant got from a second driver."""
        return {a: int(self.stats(a)["received"].get("second_source", 0)) for a in self.aids}

    def running_on(self, instance: str) -> list[dict[str, Any]]:
        """The checks ``instance`` published as running and that have no result yet."""
        with self.seen.cond:
            return [st for cid, st in self.seen.states.items()
                    if st.get("service") == instance and st.get("state") == "running"
                    and cid not in self.seen.results]

    def reclaim_times(self, dead: str, t_kill: float, aids: Iterable[str]) -> dict[str, float]:
        """For each of ``aids`` (held by ``dead``), seconds from ``t_kill`` until another
        instance declared its lease."""
        out: dict[str, float] = {}
        with self.seen.cond:
            for t, aid, inst, put in self.seen.lease_events:
                if put and t >= t_kill and inst != dead and aid in aids and aid not in out:
                    out[aid] = t - t_kill
        return out


def _settings_toml(
    name: str, db: Path, extra: Mapping[str, str], http: bool, http_port: int | None
) -> str:
    sections = {
        "store": f"path = {str(db)!r}",
        "http": f"port = {http_port}\nanonymous_read = true" if http else "enabled = false",
        **extra,
    }
    lines = [f"instance = {name!r}", ""]
    for sec, body in sections.items():
        lines += [f"[{sec}]", body, ""]
    return "\n".join(lines)


@contextmanager
def cluster(tmp: Path, n_actuators: int, **kw: Any) -> Iterator[Cluster]:
    """:class:`Cluster` as a context manager that waits until it is ready."""
    with Cluster(tmp, n_actuators, **kw) as c:
        c.wait_ready()
        yield c
