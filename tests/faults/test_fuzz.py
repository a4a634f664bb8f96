"""Fuzzing every Zenoh key the service reads or answers, with the service alive.

``standstill serve`` and the plant adapter run as processes behind a router (like
``test_processes.py``); the test process is the attacker, an authorised identity (the
worst case: with the recommended deployment's ACL a stranger gets nothing through,
``tests/e2e/test_security_acl.py``). For each key it sends ``N`` generated hostile
payloads (:mod:`tests.faults.hostile`, seeded; 10,000 per key in the bounded form,
50,000 in the long one):

* ``plant/<aid>/pressure``, ``/position``, ``/window``: put only while one of the
  service's checks listens (the service subscribes per check), while homings run back to
  back on the actuator; every check must end ok with the right offset or aborted for a
  stated reason, never with a wrong offset, and the drops are counted in the results;
* ``plant/<aid>/info`` replies: a fake adapter declares and withdraws actuator tokens and
  answers the service's description queries with hostile descriptions;
* ``diag/<aid>/check`` and ``diag/<aid>/result/latest`` gets with hostile selectors,
  parameters and bodies; ``diag/service/<instance>/api/<op>`` gets with hostile bodies;
* forged ``diag/**`` publications (live, state, result, offset, health): the service
  never takes its own keys as input, so they make no phantom check and no actuator.

Afterwards the service must still answer and run a homing to the right offset, its
resident memory must have grown by less than ``RSS_BOUND_MB``, and every get must have had
an answer (the unanswered ones are counted and listed).
"""

from __future__ import annotations

import json
import re
import string
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import pytest
import zenoh

from plant_adapter.sim.characterise import describe
from plant_adapter.sim.config import reference_bench

from .conftest import LONG, Recorder
from .hostile import Hostile
from .procs import Stack, rss_mb, stack

AID_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")

pytestmark = [pytest.mark.zenoh, pytest.mark.slow]

N = 50_000 if LONG else 10_000
WARM = 3_000
RSS_BOUND_MB = 128.0
"""Growth of the high-water mark after the warm-up: fuzzed API gets that are valid also
start real checks (commissioning points among them), whose traces raise it (+68 to +84 MB
measured over 10,000 payloads per key); a leak of 3 kB or more per payload would exceed it."""
AID = "fz-1"
OFFSET = 0.0042
PLANT = f"""
[[actuator]]
aid = "{AID}"
y_m = -0.004
sensor = "incremental"
incremental_offset_m = {OFFSET!r}
seed = 51
"""
OPS = ["actuators", "actuator", "start", "check", "queue", "readiness", "metrics", "history",
       "record", "trace", "latest", "latest_offset", "store_actuators", "count_by_outcome",
       "calibrations", "calibrate", "revert", "schedule", "ownership"]
_ID = string.ascii_letters + string.digits + "_-"


@dataclass
class Fuzz:
    stack: Stack
    rss_cold: float
    """The service's RSS after one homing, before any fuzz (MB)."""
    rss0: float
    """After a warm-up flood of ``WARM`` hostile samples per key (MB): the high-water mark
    of the allocators and Zenoh's buffers is reached there; growth is judged from it."""
    stored0: set[str]


@pytest.fixture(scope="module")
def fuzz(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Fuzz]:
    tmp = tmp_path_factory.mktemp("faults-fuzz")
    with stack(tmp, PLANT, settings={"check": "window_timeout_s = 5.0"}) as s:
        s.wait_service([AID])
        _home(s)  # warm: the loop, the estimator, SQLite, the query paths
        cold = rss_mb(s.service.pid)
        _flood(s, Hostile(7), WARM)
        _home(s)
        yield Fuzz(s, cold, rss_mb(s.service.pid), _stored(s))


def _home(s: Stack) -> dict[str, Any]:
    r: dict[str, Any] = {}
    for _ in range(6):  # a fuzzed get (check, commissioning point) may have started one
        replies = s.gets(f"diag/{AID}/check?kind=homing")
        assert len(replies) == 1, replies
        what, body = replies[0]
        if what != "ok":
            assert body.get("error") == "busy", replies
            s.wait_result(str(body["check_id"]), 60.0)
            continue
        r = s.wait_result(str(body["check_id"]), 60.0)
        if r.get("refused"):
            # a fuzzed check's hand-back still held the chambers (F0 beyond the margin):
            # refused, as it must be; wait for the plant's controller to be at rest
            s.wait_stats(AID, lambda st: st.get("mode") not in ("service", "handback"), 30.0)
            continue
        break
    else:
        raise AssertionError(f"no homing could run: {r or 'busy'}")
    assert r["outcome"] == "ok", r["reason"]
    assert abs(r["offset_m"] - OFFSET) <= max(r["uncertainty_m"], 0.3e-3), r
    return r


def _stored(s: Stack) -> set[str]:
    page = s.api("history", {"limit": 500})
    return {r["check_id"] for r in page["items"]}


class Gets:
    """Many gets in flight at once (callbacks), each counted: replies ok/err, or none."""

    def __init__(self, session: zenoh.Session, inflight: int = 64, timeout_s: float = 5.0):
        self.session = session
        self.sem = threading.BoundedSemaphore(inflight)
        self.timeout_s = timeout_s
        self.cond = threading.Condition()
        self.pending = 0
        self.sent = 0
        self.ok = 0
        self.err = 0
        self.unanswered: list[tuple[str, str, bytes]] = []
        """(what, selector, payload) of every get nobody answered."""
        self.unroutable = 0
        """Gets on a key with a verbatim chunk (``@...``): no wildcard queryable matches
        one, so nobody is asked (Zenoh's semantics, not the service's)."""
        self.errors: dict[str, int] = {}
        self.unsendable = 0

    def get(self, selector: str, payload: bytes | None, what: str) -> None:
        replies = [0]

        def on_reply(r: zenoh.Reply) -> None:
            replies[0] += 1
            with self.cond:
                if r.ok is not None:
                    self.ok += 1
                else:
                    self.err += 1
                    try:
                        code = str(json.loads(r.err.payload.to_bytes()).get("error"))  # type: ignore[union-attr]
                    except (ValueError, AttributeError):
                        code = "?"
                    self.errors[code] = self.errors.get(code, 0) + 1

        verbatim = any(c.startswith("@") for c in selector.split("?", 1)[0].split("/"))

        def on_done() -> None:
            with self.cond:
                if replies[0] == 0 and verbatim:
                    self.unroutable += 1
                elif replies[0] == 0:
                    self.unanswered.append((what, selector, payload or b""))
                self.pending -= 1
                self.cond.notify_all()
            self.sem.release()

        self.sem.acquire()
        with self.cond:
            self.pending += 1
        try:
            self.session.get(selector, zenoh.handlers.Callback(on_reply, on_done),
                             payload=payload, timeout=self.timeout_s)
        except (zenoh.ZError, ValueError, TypeError):
            with self.cond:
                self.pending -= 1
                self.unsendable += 1
            self.sem.release()
            return
        self.sent += 1

    def wait(self, timeout_s: float = 120.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.pending == 0, timeout_s)


def _aid(rng: np.random.Generator) -> str:
    r = rng.random()
    if r < 0.3:
        return AID
    n = int(rng.choice([1, 8, 64, 65, 200]))
    chars = _ID + (".@:~%" if rng.random() < 0.3 else "")
    return "".join(chars[int(i)] for i in rng.integers(0, len(chars), n))


def _record(rec: Recorder, f: Fuzz, key: str, how: str, payloads: int, handled: str,
            unanswered: int | None, outcome: str) -> None:
    rec(group="fuzz", fault=key, key=key, injected=how, runs=1, payloads=payloads,
        handled=handled, unanswered=unanswered, outcome=outcome,
        expected="every payload dropped or refused (counted), the service alive, memory "
        "bounded", rss_before_mb=f.rss0, rss_after_mb=rss_mb(f.stack.service.pid), lost=None)


# ------------------------------------------------------------- the samples
SAMPLE_KEYS = ("pressure", "position", "window")


def _flood(s: Stack, h: Hostile, n: int) -> tuple[dict[str, int], list[dict[str, Any]]]:
    """Homings back to back on the fuzz actuator while ``n`` hostile payloads per sample key
    are put, each only while one of the service's checks listens; (sent, results)."""
    assert s.session is not None
    pubs = {k: s.session.declare_publisher(f"plant/{AID}/{k}") for k in SAMPLE_KEYS}
    latest = s.session.declare_subscriber(  # the adapter's samples, not this session's own
        f"plant/{AID}/pressure", zenoh.handlers.RingChannel(1),
        allowed_origin=zenoh.Locality.REMOTE,
    )
    sent = dict.fromkeys(pubs, 0)
    results: list[dict[str, Any]] = []
    t, seq = 0.0, 0
    cid = s.start_check(AID)
    try:
        while min(sent.values()) < n:
            if cid in s.seen.results:
                results.append(s.seen.results[cid])
                cid = s.start_check(AID)
            if not pubs["window"].matching_status:  # only the service's check listens here
                time.sleep(0.002)
                continue
            smp = latest.try_recv()
            if smp is not None:
                o = json.loads(smp.payload.to_bytes())
                t, seq = float(o["t"]), int(o["seq"])
            for k, pub in pubs.items():
                if sent[k] >= n:
                    continue
                if k == "pressure":
                    _, raw = h.pressure(t, seq)
                elif k == "position":
                    _, raw = h.position(t, -0.004 - OFFSET)
                else:
                    _, raw = h.window(t)
                pub.put(raw)
                sent[k] += 1
            time.sleep(0)  # let the GIL go: the test is one process among three
        results.append(s.wait_result(cid, 60.0))
    finally:
        for p in pubs.values():
            p.undeclare()  # type: ignore[no-untyped-call]
        latest.undeclare()  # type: ignore[no-untyped-call]
    return sent, results


def test_fuzz_the_sample_keys(fuzz: Fuzz, reliability: Recorder) -> None:
    s = fuzz.stack
    h = Hostile(101)
    sent, results = _flood(s, h, N)
    pubs = SAMPLE_KEYS
    link_drops = dict.fromkeys(pubs, 0)
    for r in results:
        for key, n in (r.get("dropped") or {}).items():
            for k in pubs:
                if key.startswith(f"plant/{AID}/{k}|"):
                    link_drops[k] += n
    check_drops = sum(
        v for r in results for k, v in (r.get("counters") or {}).items()
        if k.startswith("dropped_") or k in ("suspect_samples", "suspect_position")
    )
    outcomes: dict[str, int] = {}
    for r in results:
        word = "ok" if r["outcome"] == "ok" else f"{r['outcome']}: {r['reason'].split(':')[0]}"
        outcomes[word] = outcomes.get(word, 0) + 1
    after = _home(s)
    for k in pubs:
        _record(reliability, fuzz, f"plant/{AID}/{k}",
                f"puts while a check listened, {len(results)} homings back to back; strategies: "
                + ", ".join(sorted(h.strategies)[:12]) + ", ...",
                sent[k], f"{link_drops[k]} dropped at decoding (the rest decoded, judged by the "
                f"check: {check_drops} check-level drops over the three keys)", None,
                "checks under the flood: " + ", ".join(f"{n}× {w}" for w, n in
                sorted(outcomes.items())) + f"; then a homing {after['outcome']}")
    for r in results:
        if r["outcome"] == "ok":  # an ok under the flood must still be right
            assert abs(r["offset_m"] - OFFSET) <= max(r["uncertainty_m"], 0.3e-3), {
                k: r.get(k) for k in ("check_id", "offset_m", "uncertainty_m", "y_hat_m",
                                      "position_m", "counters", "dropped", "reason")
            }  # fmt: skip
        else:
            assert r.get("offset_m") is None, r
    assert all(v >= N for v in sent.values())
    assert all(v > 0 for v in link_drops.values()), link_drops
    assert sum(link_drops.values()) <= sum(sent.values())


# --------------------------------------------------------- the descriptions
def test_fuzz_the_info_replies(fuzz: Fuzz, reliability: Recorder) -> None:
    s = fuzz.stack
    assert s.session is not None
    h = Hostile(202, describe(reference_bench()))
    lanes = 16
    answered = [0] * lanes
    asked = [threading.Event() for _ in range(lanes)]
    lock = threading.Lock()
    per_lane = -(-N // lanes)

    def on_query(q: zenoh.Query) -> None:
        aid = str(q.key_expr).split("/")[1]
        if not aid.startswith("fzi-"):
            return  # the real adapter answers for its own actuators
        i = int(aid.rsplit("-", 1)[1])
        with lock:
            _, raw = h.description(aid)
        try:
            q.reply(str(q.key_expr), raw)
        except zenoh.ZError:
            return
        answered[i] += 1
        asked[i].set()

    qa = s.session.declare_queryable("plant/*/info", on_query)
    stalls = [0] * lanes

    def lane(i: int) -> None:
        assert s.session is not None
        while answered[i] < per_lane:
            asked[i].clear()
            tok = s.session.liveliness().declare_token(f"plant/fzi-{i}")
            if not asked[i].wait(10.0):
                stalls[i] += 1
            tok.undeclare()  # type: ignore[no-untyped-call]
            if stalls[i] > 3:
                return

    ths = [threading.Thread(target=lane, args=(i,)) for i in range(lanes)]
    for th in ths:
        th.start()
    for th in ths:
        th.join(600)
    qa.undeclare()  # type: ignore[no-untyped-call]
    acts = {a["aid"]: a for a in s.api("actuators")}
    fz = [a for a in acts if a.startswith("fzi-")]
    after = _home(s)
    _record(reliability, fuzz, "plant/*/info replies",
            f"a fake adapter declared and withdrew the tokens of {lanes} actuators "
            f"plant/fzi-<i> and answered each description query with a hostile description",
            sum(answered), f"every one refused as a bad description or parsed (the registry "
            f"holds {len(fz)} fzi actuators, no more)", sum(stalls),
            f"the service alive; then a homing {after['outcome']}")
    assert sum(answered) >= N
    assert len(fz) <= lanes
    assert not any(a.get("active_check_id") for a in (acts[x] for x in fz))


# ----------------------------------------------------------------- the gets
def _fuzz_gets(fuzz: Fuzz, rec: Recorder, key: str, make: Any, how: str) -> Gets:
    s = fuzz.stack
    assert s.session is not None
    g = Gets(s.session)
    for _ in range(N):
        sel, payload, what = make()
        g.get(sel, payload, what)
    assert g.wait(), "gets still pending"
    after = _home(s)
    errs = ", ".join(f"{c} {n}" for c, n in sorted(g.errors.items(), key=lambda x: -x[1])[:6])
    unroutable = f", {g.unroutable} on verbatim (@) keys no queryable matches" if g.unroutable \
        else ""
    _record(rec, fuzz, key, how, g.sent,
            f"{g.ok} ok replies, {g.err} error replies ({errs}){unroutable}",
            len(g.unanswered), f"the service alive; then a homing {after['outcome']}"
            + (f"; unanswered e.g. {_show(g.unanswered[0])}" if g.unanswered else ""))
    return g


def test_fuzz_the_check_queryable(fuzz: Fuzz, reliability: Recorder) -> None:
    h = Hostile(303)
    rng = np.random.default_rng(303)

    def make() -> tuple[str, bytes | None, str]:
        aid = _aid(rng) if rng.random() < 0.9 else "*"
        _, params = h.parameters()
        body = h.body({"kind": "homing"})[1] if rng.random() < 0.3 else None
        return f"diag/{aid}/check?{params}", body, "check"

    g = _fuzz_gets(fuzz, reliability, "diag/*/check gets", make,
                   "gets on diag/<aid>/check with hostile actuator ids (30 % the real one, "
                   "wildcards, 65-200 characters, odd characters), parameters and bodies")
    assert g.sent + g.unsendable >= N and g.sent >= N * 0.9
    assert not g.unanswered, [_show(u) for u in g.unanswered[:5]]


def test_fuzz_the_latest_queryable(fuzz: Fuzz, reliability: Recorder) -> None:
    h = Hostile(404)
    rng = np.random.default_rng(404)

    def make() -> tuple[str, bytes | None, str]:
        aid = _aid(rng) if rng.random() < 0.9 else "*"
        _, params = h.parameters()
        body = h.body({})[1] if rng.random() < 0.3 else None
        return f"diag/{aid}/result/latest?{params}", body, "latest"

    g = _fuzz_gets(fuzz, reliability, "diag/*/result/latest gets", make,
                   "gets on diag/<aid>/result/latest with hostile ids, parameters and bodies")
    assert g.sent >= N * 0.9
    # a wildcard that matches no actuator with a result has no answer by design; an id that
    # is no actuator id has none either (test_an_invalid_id_gets_no_latest_answer)
    valid = [u for u in g.unanswered if AID_RE.match(u[1].split("/")[1])]
    assert not valid, [_show(u) for u in valid[:5]]


def test_fuzz_the_service_api(fuzz: Fuzz, reliability: Recorder) -> None:
    h = Hostile(505)
    rng = np.random.default_rng(505)
    inst = fuzz.stack.instance
    valid = {"aid": AID, "kind": "homing", "check_id": "0123456789abcdef", "limit": 10}

    def make() -> tuple[str, bytes | None, str]:
        op = OPS[int(rng.integers(len(OPS)))] if rng.random() < 0.9 else _aid(rng)
        _, body = h.body(valid)
        target = inst if rng.random() < 0.9 else "*"
        return f"diag/service/{target}/api/{op}", body, op

    g = _fuzz_gets(fuzz, reliability, "diag/service/<instance>/api/<op> gets", make,
                   "gets on every operation of the service's API (and unknown ones) with "
                   "hostile JSON bodies")
    assert g.sent >= N * 0.9
    assert not g.unanswered, [_show(u) for u in g.unanswered[:5]]


def _show(u: tuple[str, str, bytes]) -> str:
    return f"{u[0]}: {u[1][:100]} {u[2][:60]!r}"


# ----------------------------------------------------- the service's own keys
def test_forged_diag_keys_make_no_phantom_check(fuzz: Fuzz, reliability: Recorder) -> None:
    s = fuzz.stack
    assert s.session is not None
    h = Hostile(606)
    rng = np.random.default_rng(606)
    before_acts = {a["aid"] for a in s.api("actuators")}
    before = _stored(s)
    sent = 0
    kinds = ["live", "state", "result", "offset", "health"]
    for i in range(N):
        aid = AID if rng.random() < 0.5 else f"ghost-{i % 100}"
        kind = kinds[i % len(kinds)]
        good = {"check_id": f"phantom{i}", "aid": aid, "kind": "homing", "state": "running",
                "t": 1.0, "y_hat": 0.0, "criterion": 0.0, "force_n": 0.0, "p_t": 2e5,
                "outcome": "ok", "status": "NORMAL", "offset_m": 0.01}
        raw = json.dumps(good).encode() if rng.random() < 0.5 else h.body(good)[1]
        s.session.put(f"diag/{aid}/{kind}", raw)
        sent += 1
    after = _home(s)  # also a barrier: the service has had the puts in front of it
    acts = {a["aid"] for a in s.api("actuators")}
    stored = _stored(s)
    phantom = stored - before - {after["check_id"]}
    _record(reliability, fuzz, "diag/<aid>/{live,state,result,offset,health} (forged)",
            "well-formed and hostile publications on the service's own output keys, half "
            "on the real actuator, half on 100 ghost ids", sent,
            f"{len(phantom)} phantom checks stored, {len(acts - before_acts)} new actuators",
            None, f"the service alive; then a homing {after['outcome']}")
    assert not phantom and acts == before_acts


def test_memory_stays_bounded(fuzz: Fuzz, reliability: Recorder) -> None:
    """Runs last in the module: the service's RSS after every fuzz above."""
    s = fuzz.stack
    rss1 = rss_mb(s.service.pid)
    stored = _stored(s)
    reliability(group="fuzz", fault="service memory", key="(all of the above)",
                injected=f"VmRSS of the standstill serve process: {fuzz.rss_cold:.0f} MB after "
                f"one homing, {fuzz.rss0:.0f} MB after a warm-up flood of {WARM:,} hostile "
                "samples per key (the allocators' and Zenoh's high-water mark), then after "
                "every fuzz above", runs=1, payloads=None, handled="", unanswered=None,
                outcome=f"{fuzz.rss0:.0f} MB → {rss1:.0f} MB (+{rss1 - fuzz.rss0:.0f} MB) over "
                "the whole fuzz; every earlier result still stored",
                expected=f"growth after the warm-up < {RSS_BOUND_MB:.0f} MB",
                rss_before_mb=fuzz.rss0, rss_after_mb=rss1, lost=len(fuzz.stored0 - stored))
    assert rss1 - fuzz.rss0 < RSS_BOUND_MB
    assert fuzz.stored0 <= stored


# ----------------------------------------------------- what the fuzz found
def _one(s: Stack, selector: str, payload: bytes | None) -> list[tuple[str, Any]]:
    return s.gets(selector, payload, timeout_s=3.0)


def test_a_deeply_nested_api_body_is_refused(fuzz: Fuzz) -> None:
    body = b"[" * 5000 + b"]" * 5000
    r = _one(fuzz.stack, f"diag/service/{fuzz.stack.instance}/api/history", body)
    assert [(w, b["error"]) for w, b in r] == [("err", "bad_request")]


@pytest.mark.parametrize("body", [b'{"limit": Infinity}', b'{"limit": 1e400}',
                                  b'{"offset": 9223372036854775808}', b'{"kind": 3}',
                                  b'{"since": NaN}', b'{"aid": ["fz-1"]}'])  # fmt: skip
def test_an_unusable_history_argument_is_refused(fuzz: Fuzz, body: bytes) -> None:
    r = _one(fuzz.stack, f"diag/service/{fuzz.stack.instance}/api/history", body)
    assert [(w, b["error"]) for w, b in r] == [("err", "bad_request")], r


def test_an_invalid_id_is_refused_on_check_and_latest(fuzz: Fuzz) -> None:
    long_id = "x" * 65
    assert _one(fuzz.stack, f"diag/{long_id}/check?kind=homing", None)[0][1]["error"] == "bad_aid"
    r = _one(fuzz.stack, f"diag/{long_id}/result/latest", None)
    assert [(w, b["error"]) for w, b in r] == [("err", "bad_aid")], r


def test_the_service_logged_no_defect(fuzz: Fuzz) -> None:
    """Last: over the whole fuzz the service logged no traceback. Every payload above is
    dropped or refused by a rule that says why; a traceback is a path no rule covers (the
    fuzz found five: an integer beyond any float killing a description's fetch, and in a
    result from another instance; JSON nested beyond the parser in the fleet's events; a
    list for an actuator id; a forged first sample overflowing a check's counters, which
    left it running for good)."""
    text = fuzz.stack.service.log.read_text(errors="replace")
    where = [i for i, ln in enumerate(text.splitlines()) if ln.startswith("Traceback")]
    lines = text.splitlines()
    assert not where, "\n".join(
        "\n".join(lines[max(0, i - 2): i + 24]) for i in where[:3]
    )
