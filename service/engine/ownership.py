"""Who drives which actuator: rendezvous hashing over the live instances, liveliness leases.

Every instance of a fleet follows every actuator it serves (presence,
descriptions, the health and results the others publish), but drives only
those whose **lease** it holds, and answers for only those (``diag/<aid>/check``,
``result/latest``, health, its API's owned lists). Zenoh is the whole
mechanism; nothing here talks to another instance except through it:

* **Members**: the liveliness tokens ``diag/service/<instance>``. Each member's
  ``serve`` selectors and pins come from its API (``diag/service/<i>/api/ownership``)
  when its token appears.
* **Owner**: rendezvous (highest-random-weight) hashing of the actuator id over
  the members that serve it (:func:`score`); a member that pins the actuator
  (``fleet.pin``, key expressions over actuator ids) outranks every other.
  Scores are pairwise: whether X outranks Y for an actuator depends on X, Y and
  the id only, so two instances that disagree about the membership still agree
  about each other.
* **Lease**: the owner declares the liveliness token ``diag/lease/<aid>/<instance>``
  (``diag/lease/<aid>/*`` lists the holders). It drives the actuator only while
  it holds the lease, has held it for ``settle_s`` and sees no other holder
  (:func:`decide`). Two instances that claim at once both see two holders
  before either has settled (``settle_s`` is far above the routers' token
  propagation); the one that is outranked withdraws, unless a check of its
  is running: then it keeps the lease until that check ends, and the other
  waits. So an actuator moves only between checks, and is never driven by two.
* **Failover**: a dead instance's tokens go with its session (at once on
  SIGKILL, when its socket closes; after Zenoh's transport lease on a host
  that vanishes). The next owner claims, waits ``settle_s`` (also longer than
  the adapter's 0.5 s silence rule, so the dead instance's window has been
  handed back), records the check that was running there as aborted — its
  adapter's command deadline and silence rule took the valves back — and takes
  over the checks that were queued there, under their ids.

The decision per actuator is a pure function (:func:`decide`), tested without
a network; :class:`Ownership` runs it on one control thread whenever something
changes, and never holds its own lock while it calls the registry or the
lifecycle (they call into it under theirs).
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import Any

import zenoh

from ..core.check import CheckReport
from ..core.errors import CheckRefused
from ..core.results import HEALTH_NAMES, CheckResult, Health
from ..core.types import CheckKind
from ..protocol.codec import encode
from ..protocol.handles import undeclare
from ..protocol.keys import AID_RE, DiagKeys, PlantKeys
from . import health as policy
from .events import CheckFinished, CheckHandedOver, EventBus, HealthChanged
from .lifecycle import Lifecycle
from .registry import Registry

__all__ = [
    "MemberInfo",
    "Claim",
    "Decision",
    "Ownership",
    "score",
    "owner_of",
    "outranks",
    "decide",
    "matches",
    "FAILOVER_REASON",
]

log = logging.getLogger(__name__)

_JSON = zenoh.Encoding.APPLICATION_JSON
_PINNED = 1 << 64
FAILOVER_REASON = (
    "instance {instance} went away while the check was running (its lease on {aid} "
    "ended); the adapter's command deadline and its 0.5 s silence rule handed the valves "
    "back to the plant's controller"
)


@functools.lru_cache(maxsize=65536)
def matches(selector: str, aid: str) -> bool:
    """Whether the key expression ``selector`` (one chunk: ``*``, an id, ``line1-$*``)
    matches the actuator id ``aid``."""
    try:
        return bool(zenoh.KeyExpr(selector).intersects(zenoh.KeyExpr(aid)))
    except zenoh.ZError:
        return False


@dataclass(frozen=True)
class MemberInfo:
    """What the others need to know of an instance to rank it.

    Parameters
    ----------
    instance : str
        Its id.
    serve : tuple of str
        Actuator selectors it follows (``actuators.serve``).
    pin : tuple of str
        Actuator selectors pinned to it (``fleet.pin``).
    """

    instance: str
    serve: tuple[str, ...] = ("*",)
    pin: tuple[str, ...] = ()

    def eligible(self, aid: str) -> bool:
        """It serves ``aid``."""
        return any(matches(s, aid) for s in self.serve)

    def pinned(self, aid: str) -> bool:
        """``aid`` is pinned to it."""
        return any(matches(s, aid) for s in self.pin)

    def to_json(self) -> dict[str, Any]:
        return {"instance": self.instance, "serve": list(self.serve), "pin": list(self.pin)}

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> MemberInfo:
        """The inverse of :meth:`to_json` (``ValueError`` if it is not one)."""
        try:
            serve = tuple(str(s) for s in d.get("serve") or ("*",))
            pin = tuple(str(s) for s in d.get("pin") or ())
            return cls(str(d["instance"]), serve, pin)
        except (KeyError, TypeError) as exc:
            raise ValueError(f"not a member description: {exc}") from None


def score(aid: str, member: MemberInfo) -> int:
    """The rendezvous weight of ``member`` for ``aid`` (higher wins; pins win over all)."""
    h = hashlib.blake2b(f"{aid}\x00{member.instance}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "big") + (_PINNED if member.pinned(aid) else 0)


def outranks(aid: str, a: MemberInfo, b: MemberInfo) -> bool:
    """``a`` outranks ``b`` for ``aid`` (ties, impossible in practice, go to the smaller id)."""
    sa, sb = score(aid, a), score(aid, b)
    return sa > sb or (sa == sb and a.instance < b.instance)


def owner_of(aid: str, members: Iterable[MemberInfo]) -> str | None:
    """The member that should drive ``aid``: the highest-ranked one that serves it."""
    best: MemberInfo | None = None
    for m in members:
        if m.eligible(aid) and (best is None or outranks(aid, m, best)):
            best = m
    return best.instance if best is not None else None


@dataclass(frozen=True)
class Claim:
    """This instance's lease of one actuator."""

    aid: str
    declared_at: float
    """Monotonic time the lease token was declared."""


@dataclass(frozen=True)
class Decision:
    """What to do with one actuator now (:func:`decide`).

    ``claim``: declare the lease; ``withdraw``: undeclare it (``winner`` is the
    holder that outranks this instance, if any); ``drivable``: checks may start;
    ``wake_at``: when to decide again (the end of the settle time), or None.
    """

    claim: bool = False
    withdraw: bool = False
    drivable: bool = False
    winner: str | None = None
    wake_at: float | None = None


def decide(
    aid: str,
    me: MemberInfo,
    members: Mapping[str, MemberInfo],
    holders: Iterable[str],
    claim: Claim | None,
    *,
    present: bool,
    running: bool,
    busy: bool,
    settle_s: float,
    now: float,
    closing: bool = False,
) -> Decision:
    """The ownership rule for one actuator (module docstring).

    Parameters
    ----------
    aid : str
        The actuator.
    me : MemberInfo
        This instance.
    members : mapping
        The live members whose description is known (``me`` among them or not).
    holders : iterable of str
        The *other* instances holding a lease of ``aid``.
    claim : Claim, optional
        This instance's lease of ``aid``.
    present : bool
        The actuator's adapter is there.
    running : bool
        A check of this instance drives (or is about to drive) ``aid``.
    busy : bool
        A check of this instance is queued or running on ``aid``.
    settle_s : float
        How long a lease must be held alone before it is used.
    now : float
        Monotonic time.
    closing : bool
        The instance is shutting down (it claims nothing more).

    Returns
    -------
    Decision
    """
    others = [h for h in holders if h != me.instance]
    rank = {**members, me.instance: me}

    def beats_me(h: str) -> bool:
        m = rank.get(h)
        # a holder not described yet is ranked by its id alone (no pins)
        return outranks(aid, m if m is not None else MemberInfo(h), me)

    stronger = sorted((h for h in others if beats_me(h)), key=lambda h: h)
    if claim is not None:
        if stronger and not running:
            return Decision(withdraw=True, winner=stronger[0])
        if (not present or closing) and not busy:
            return Decision(withdraw=True)
        if others:
            return Decision()  # wait for them to withdraw (or for our check to end)
        ready_at = claim.declared_at + settle_s
        if now >= ready_at:
            return Decision(drivable=True)
        return Decision(wake_at=ready_at)
    if closing or not present or not me.eligible(aid) or stronger:
        return Decision()
    if owner_of(aid, rank.values()) == me.instance:
        return Decision(claim=True, wake_at=now + settle_s)
    return Decision()


@dataclass
class _Elsewhere:
    """A check another instance published as queued or running (``diag/<aid>/state``)."""

    instance: str
    check_id: str
    kind: str
    state: str
    time: str


@dataclass
class _Snapshot:
    """What the readers see (swapped whole under the lock)."""

    members: dict[str, MemberInfo] = field(default_factory=dict)
    holders: dict[str, frozenset[str]] = field(default_factory=dict)
    claims: dict[str, Claim] = field(default_factory=dict)
    drivable: frozenset[str] = frozenset()


class Ownership:
    """The ownership of one instance (module docstring).

    Parameters
    ----------
    session : zenoh.Session
        The instance's open session.
    me : MemberInfo
        This instance.
    plant_keys, diag_keys : PlantKeys, DiagKeys
        Key builders.
    registry, lifecycle, bus
        The engine's parts.
    settle_s : float
        A lease is used only after this long with no other holder.
    api_timeout_s : float
        Timeout of the queries to other instances' APIs.
    health_policy : HealthPolicy, optional
        The health after a failover record (the lifecycle's policy).
    clock : callable
        Monotonic clock.
    """

    def __init__(
        self,
        session: zenoh.Session,
        me: MemberInfo,
        plant_keys: PlantKeys,
        diag_keys: DiagKeys,
        registry: Registry,
        lifecycle: Lifecycle,
        bus: EventBus,
        settle_s: float = 1.0,
        api_timeout_s: float = 2.0,
        health_policy: policy.HealthPolicy | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.session = session
        self.me = me
        self.instance = me.instance
        self.pkeys = plant_keys
        self.dkeys = diag_keys
        self.registry = registry
        self.lifecycle = lifecycle
        self.bus = bus
        self.settle_s = settle_s
        self.api_timeout_s = api_timeout_s
        self.health_policy = health_policy or policy.HealthPolicy()
        self.clock = clock
        self._lock = threading.Lock()
        self._snap = _Snapshot(members={me.instance: me})
        # control-thread state
        self._alive: set[str] = set()
        self._pending_info: set[str] = set()
        self._present: set[str] = set()
        self._lease_holders: dict[str, set[str]] = {}
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self._claims: dict[str, Claim] = {}
        self._elsewhere: dict[str, _Elsewhere] = {}
        self._pre_health: dict[str, Health] = {}
        self._wake: dict[str, float] = {}
        self._events: queue.Queue[tuple[str, Any] | None] = queue.Queue()
        self._decls: list[Any] = []
        self._thread: threading.Thread | None = None
        self._closing = False
        self._unsub: list[Callable[[], None]] = []
        self.failovers: list[CheckResult] = []
        """Checks of vanished instances this one recorded as aborted (the latest 256)."""
        self.adopted: list[str] = []
        """Queued checks of vanished instances taken over here (their ids)."""
        self.adopted_out: list[str] = []
        """Queued checks handed over to an outranking instance (their ids)."""
        self.claim_log: list[tuple[float, str, str]] = []
        """(monotonic time, aid, "claimed" | "drivable" | "withdrawn"), the latest 4096."""

    # ------------------------------------------------------------ readers
    def _outranked(self, s: _Snapshot, aid: str) -> list[str]:
        """The other holders of ``aid`` that outrank this instance, strongest first."""
        out = [h for h in s.holders.get(aid, frozenset())
               if outranks(aid, s.members.get(h) or MemberInfo(h), self.me)]
        return sorted(out, key=lambda h: -score(aid, s.members.get(h) or MemberInfo(h)))

    def accepts(self, aid: str) -> str | None:
        """None if a check of ``aid`` may be queued here: this instance holds its lease, or
        owns it, and no holder outranks it (the check waits until the lease is its alone);
        else the instance that should take it (the strongest holder, or the owner)."""
        with self._lock:
            s = self._snap
            stronger = self._outranked(s, aid)
            if stronger:
                return stronger[0]
            if aid in s.claims:
                return None
            owner = owner_of(aid, s.members.values())
            if owner in (None, self.instance):
                return None
            holders = s.holders.get(aid, frozenset())
            return min(holders) if holders else owner

    def drivable(self, aid: str) -> bool:
        """Checks of ``aid`` may start: the lease is held, settled, and held alone.

        The lifecycle asks under the registry's lock, which :meth:`_reconcile` also holds
        while it revokes this and reads which checks run: a check either started before
        (and the lease is kept until it ends) or does not start.
        """
        with self._lock:
            s = self._snap
            return aid in s.drivable and aid in s.claims and not s.holders.get(aid)

    def answers(self, aid: str) -> bool:
        """This instance speaks for ``aid``: it holds the lease and no other holder outranks
        it, or nobody holds it and it is the owner. Ranks are pairwise, so exactly one
        instance answers, also while two hold the lease and for unknown ids."""
        with self._lock:
            s = self._snap
            if not AID_RE.match(aid):  # not one actuator: the first member answers
                return min(s.members) == self.instance
            if aid in s.claims:
                return not self._outranked(s, aid)
            if s.holders.get(aid):
                return False
            return owner_of(aid, s.members.values()) == self.instance

    def owner(self, aid: str) -> str | None:
        """The instance that should drive ``aid`` in this instance's view."""
        with self._lock:
            return owner_of(aid, self._snap.members.values())

    def holders(self, aid: str) -> list[str]:
        """Every instance holding the lease of ``aid`` (this one first)."""
        with self._lock:
            s = self._snap
            own = [self.instance] if aid in s.claims else []
            return own + sorted(s.holders.get(aid, frozenset()))

    def members(self) -> list[str]:
        """The live instances whose description is known (this one included)."""
        with self._lock:
            return sorted(self._snap.members)

    def leases(self) -> list[str]:
        """The actuators this instance holds the lease of."""
        with self._lock:
            return sorted(self._snap.claims)

    def describe(self) -> dict[str, Any]:
        """This instance for the others (the ``ownership`` API operation)."""
        checks = [
            {"aid": r.aid, "check_id": r.check_id, "kind": r.kind, "state": r.state,
             "time": (r.started_at or r.queued_at).isoformat()}
            for r in self.lifecycle.active()
        ]
        return {**self.me.to_json(), "leases": self.leases(), "checks": checks,
                "members": self.members()}

    # ------------------------------------------------------------ lifetime
    def start(self) -> Ownership:
        """Follow members, leases, presence and the others' publications; start deciding."""
        s, k = self.session, self.dkeys
        put = self._events.put
        self._thread = threading.Thread(target=self._run, name="diag-ownership", daemon=True)
        self._thread.start()
        remote = zenoh.Locality.REMOTE
        self._decls += [
            s.liveliness().declare_subscriber(
                k.services(), lambda smp: put(("member", smp)), history=True
            ),
            s.liveliness().declare_subscriber(
                k.leases(), lambda smp: put(("lease", smp)), history=True
            ),
            s.declare_subscriber(
                f"{k.prefix}/*/state", lambda smp: put(("state", smp)), allowed_origin=remote
            ),
            s.declare_subscriber(
                f"{k.prefix}/*/health", lambda smp: put(("health", smp)), allowed_origin=remote
            ),
            s.declare_subscriber(
                f"{k.prefix}/*/result", lambda smp: put(("result", smp)), allowed_origin=remote
            ),
        ]
        for sel in self.me.serve:
            self._decls.append(
                s.liveliness().declare_subscriber(
                    self.pkeys.tokens(sel), lambda smp: put(("plant", smp)), history=True
                )
            )
        bus = self.bus
        self._unsub += [
            bus.subscribe("check_finished", lambda ev: put(("aid", ev.result.aid))),
            bus.subscribe("check_queued", lambda ev: put(("aid", ev.aid))),
        ]
        return self

    def close(self) -> None:
        """Withdraw every lease (call once the checks have ended) and stop."""
        self._closing = True
        for un in self._unsub:
            un()
        self._unsub = []
        self._events.put(None)
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        undeclare(*self._decls)
        self._decls = []
        tokens, self._tokens = list(self._tokens.values()), {}
        undeclare(*tokens)
        self._claims.clear()
        self._publish()

    def poke(self, aid: str | None = None) -> None:
        """Decide again about ``aid`` (every actuator if None)."""
        self._events.put(("aid", aid) if aid is not None else ("all", None))

    # ------------------------------------------------------- control thread
    def _run(self) -> None:
        while True:
            timeout = None
            if self._wake:
                timeout = max(0.0, min(self._wake.values()) - self.clock())
            try:
                item = self._events.get(timeout=timeout)
            except queue.Empty:
                item = ("tick", None)
            if item is None:
                return
            todo: set[str] | None = set()
            try:
                while True:
                    affected = self._handle(*item)
                    if affected is None or todo is None:
                        todo = None
                    else:
                        todo |= affected
                    try:
                        item = self._events.get_nowait()
                    except queue.Empty:
                        break
                    if item is None:
                        self._events.put(None)
                        break
                now = self.clock()
                due = {a for a, t in self._wake.items() if t <= now}
                self._reconcile(None if todo is None else todo | due)
            except Exception:  # the control thread must survive anything
                log.exception("ownership event %r failed", item[0] if item else None)

    def _handle(self, what: str, arg: Any) -> set[str] | None:
        """Apply one event; the actuators to decide again about (None: all)."""
        if what == "member":
            inst = self.dkeys.instance_of_token(str(arg.key_expr))
            if inst is None or inst == self.instance:
                return set()
            if arg.kind == zenoh.SampleKind.PUT:
                self._alive.add(inst)
                self._fetch_info(inst)
            else:
                self._alive.discard(inst)
                self._pending_info.discard(inst)
                with self._lock:
                    members = dict(self._snap.members)
                    members.pop(inst, None)
                    self._snap = replace(self._snap, members=members)
                log.info("instance %s went away", inst)
            return None
        if what == "info":
            inst, info = arg
            self._pending_info.discard(inst)
            if inst in self._alive:
                with self._lock:
                    self._snap = replace(self._snap, members={**self._snap.members, inst: info})
                log.info("instance %s joined (serves %s, pins %s)", inst,
                         ", ".join(info.serve), ", ".join(info.pin) or "nothing")
            return None
        if what == "lease":
            parsed = self.dkeys.lease_of(str(arg.key_expr))
            if parsed is None:
                return set()
            aid, inst = parsed
            if inst == self.instance:
                return set()
            hs = self._lease_holders.setdefault(aid, set())
            if arg.kind == zenoh.SampleKind.PUT:
                hs.add(inst)
            else:
                hs.discard(inst)
            return {aid}
        if what == "plant":
            pid = self.pkeys.aid_of_token(str(arg.key_expr))
            if pid is None:
                return set()
            if arg.kind == zenoh.SampleKind.PUT:
                self._present.add(pid)
            else:
                self._present.discard(pid)
            return {pid}
        if what == "state":
            return self._on_state(arg)
        if what == "health":
            return self._on_health(arg)
        if what == "result":
            return self._on_result(arg)
        if what == "state_of":
            owner, c = arg
            cid = c.get("aid") if isinstance(c, dict) else None
            return self._note_state(cid, owner, c) if isinstance(cid, str) else set()
        if what == "aid":
            return {arg}
        if what == "all":
            return None
        return set()  # "tick": the due wake-ups are added by the caller

    # -------------------------------------------------------- the others
    def _fetch_info(self, inst: str) -> None:
        if inst in self._pending_info:
            return
        self._pending_info.add(inst)
        threading.Thread(
            target=self._fetch_info_thread, args=(inst,), name=f"member-{inst}", daemon=True
        ).start()

    def _fetch_info_thread(self, inst: str) -> None:
        delay = 0.1
        while not self._closing:
            try:
                body = self.call(inst, "ownership", {})
                info = MemberInfo.from_json(body)
                for c in body.get("checks") or []:
                    self._events.put(("state_of", (inst, c)))
                self._events.put(("info", (inst, info)))
                return
            except (CheckRefused, ValueError, TypeError, zenoh.ZError) as exc:
                log.debug("ownership of %s not known yet: %s", inst, exc)
            if inst not in self._alive:
                return
            time.sleep(delay)
            delay = min(delay * 2.0, 2.0)

    def call(self, inst: str, op: str, args: Mapping[str, Any]) -> Any:
        """One operation of another instance's API; its ``ok`` body.

        Raises
        ------
        CheckRefused
            Its refusal (``code`` says why), or ``unreachable`` without an answer.
        """
        from ..core.errors import refusal_from_json

        key = self.dkeys.api(inst, op)
        for reply in self.session.get(key, payload=encode(dict(args)), timeout=self.api_timeout_s):
            if reply.ok is not None:
                obj = json.loads(reply.ok.payload.to_bytes())
                return obj.get("ok") if isinstance(obj, dict) else None
            err = reply.err
            try:
                d = json.loads(err.payload.to_bytes()) if err is not None else {}
            except ValueError:
                d = {}
            raise refusal_from_json(d if isinstance(d, dict) else {})
        raise CheckRefused(f"instance {inst} did not answer {op}", code="unreachable")

    def _parse(self, smp: zenoh.Sample, suffix: str) -> tuple[str, dict[str, Any]] | None:
        aid = self.dkeys.aid_of(str(smp.key_expr), suffix)
        if aid is None:
            return None
        try:
            obj = json.loads(smp.payload.to_bytes())
        except (ValueError, RecursionError):  # not JSON, or nested beyond the parser
            return None
        return (aid, obj) if isinstance(obj, dict) else None

    def _on_state(self, smp: zenoh.Sample) -> set[str]:
        got = self._parse(smp, "state")
        if got is None:
            return set()
        aid, o = got
        inst = o.get("service")
        if not isinstance(inst, str) or inst == self.instance:
            return set()
        return self._note_state(aid, inst, o)

    def _note_state(self, aid: str, inst: str, o: Mapping[str, Any]) -> set[str]:
        state, cid = o.get("state"), o.get("check_id")
        if not isinstance(cid, str):
            return set()
        if state in ("queued", "running"):
            self._elsewhere[aid] = _Elsewhere(inst, cid, str(o.get("kind")), str(state),
                                              str(o.get("time") or ""))
        else:
            cur = self._elsewhere.get(aid)
            if cur is not None and cur.check_id == cid:
                del self._elsewhere[aid]
        return {aid}

    def _on_health(self, smp: zenoh.Sample) -> set[str]:
        got = self._parse(smp, "health")
        if got is None:
            return set()
        aid, o = got
        status = o.get("status")
        if status not in HEALTH_NAMES:
            return set()
        h = Health(status, str(o.get("reason") or ""), o.get("check_id"))
        if status != "CHECK_FUNCTION":
            self._pre_health[aid] = h
        if aid not in self._claims:
            self.registry.adopt(aid, health=h)
        return set()

    def _on_result(self, smp: zenoh.Sample) -> set[str]:
        got = self._parse(smp, "result")
        if got is None:
            return set()
        aid, o = got
        try:
            res = CheckResult.from_json(o)
        except ValueError:
            return set()
        cur = self._elsewhere.get(aid)
        if cur is not None and cur.check_id == res.check_id:
            del self._elsewhere[aid]
        if aid not in self._claims:
            self.registry.adopt(aid, latest=res)
        return {aid}

    # ------------------------------------------------------------ deciding
    def _registered(self, aid: str) -> bool:
        """The registry holds ``aid`` as present: its token reached the node too (the node
        pokes once it does), so a check this instance accepts is never "unknown"."""
        rec = self.registry.get(aid)
        return rec is not None and rec.present

    def _reconcile(self, aids: set[str] | None) -> None:
        with self._lock:
            members = dict(self._snap.members)
        if aids is None:
            aids = set(self._present) | set(self._claims) | set(self._lease_holders)
        with self.registry.lock:
            # revoke first, then read what runs: no check starts in between (drivable())
            with self._lock:
                old = self._snap.drivable
            revoked = frozenset(a for a in old if a in aids and (
                self._lease_holders.get(a) or a not in self._present))
            self._publish(old - revoked)
            active = self.lifecycle.active()
        running = {r.aid for r in active if r.state == "running"}
        busy = {r.aid for r in active}
        now = self.clock()
        changed = False
        drivable_now: set[str] = set()
        for aid in sorted(aids):
            self._wake.pop(aid, None)
            d = decide(
                aid,
                self.me,
                members,
                self._lease_holders.get(aid, ()),
                self._claims.get(aid),
                present=aid in self._present and self._registered(aid),
                running=aid in running,
                busy=aid in busy,
                settle_s=self.settle_s,
                now=now,
                closing=self._closing,
            )
            if d.claim:
                self._claim(aid, now)
                changed = True
            elif d.withdraw:
                self._withdraw(aid, d.winner, [r for r in active if r.aid == aid])
                changed = True
            if d.wake_at is not None:
                self._wake[aid] = d.wake_at
            if d.drivable:
                drivable_now.add(aid)
        keep = {a for a in old if a not in aids and a in self._claims}
        new = frozenset(keep | drivable_now)
        if changed or new != old:
            self._publish(new)
        for aid in sorted(new - old):
            self._log(aid, "drivable")
            self._took_over(aid)
        if new != old or changed:
            self.lifecycle.pump()

    def _publish(self, drivable: frozenset[str] | None = None) -> None:
        with self._lock:
            self._snap = replace(
                self._snap,
                holders={a: frozenset(h) for a, h in self._lease_holders.items() if h},
                claims=dict(self._claims),
                drivable=(frozenset(drivable) & frozenset(self._claims)
                          if drivable is not None else frozenset()),
            )

    def _log(self, aid: str, what: str) -> None:
        self.claim_log.append((self.clock(), aid, what))
        if len(self.claim_log) > 4096:
            del self.claim_log[:1024]

    def _claim(self, aid: str, now: float) -> None:
        try:
            tok = self.session.liveliness().declare_token(self.dkeys.lease(aid, self.instance))
        except zenoh.ZError as exc:
            log.warning("could not claim %s: %s", aid, exc)
            return
        self._tokens[aid] = tok
        self._claims[aid] = Claim(aid, now)
        self._log(aid, "claimed")
        log.info("claimed the lease of %s", aid)

    def _withdraw(self, aid: str, winner: str | None, checks: Sequence[Any]) -> None:
        for rec in checks:
            if rec.state == "queued":
                self._hand_over(rec, winner)
        tok = self._tokens.pop(aid, None)
        self._claims.pop(aid, None)
        undeclare(tok)
        self._log(aid, "withdrawn")
        log.info("withdrew from %s%s", aid, f" (held by {winner})" if winner else "")

    def _hand_over(self, rec: Any, winner: str | None) -> None:
        """A queued check of an actuator this instance gives up: to ``winner``, same id."""
        if winner is None:
            self.lifecycle.cancel(
                rec.check_id, f"actuator {rec.aid} went away before the check could run"
            )
            return
        taken = self.lifecycle.forget(rec.check_id)
        if taken is None:
            return  # it started or ended meanwhile
        args = {"aid": rec.aid, "kind": rec.kind, "check_id": rec.check_id, "adopt": True}
        for _ in range(2):  # one redirect: the winner may name a stronger one it has seen
            try:
                self.call(winner, "start", args)
                break
            except CheckRefused as exc:
                owner = exc.details.get("owner")
                if exc.code == "not_owner" and isinstance(owner, str) and owner != winner:
                    winner = owner
                    continue
                self.lifecycle.end_forgotten(
                    taken, f"actuator {rec.aid} moved to instance {winner}, which refused the "
                    f"queued check: {exc.message}"
                )
                return
        else:
            self.lifecycle.end_forgotten(
                taken, f"actuator {rec.aid} moved while the check was queued; no instance "
                "took it"
            )
            return
        self.bus.publish(CheckHandedOver(rec.check_id, rec.aid, winner))
        self.adopted_out.append(rec.check_id)
        del self.adopted_out[:-256]
        log.info("queued check %s on %s handed over to %s", rec.check_id, rec.aid, winner)

    def _took_over(self, aid: str) -> None:
        """The lease of ``aid`` is ours alone now: finish what a vanished holder left."""
        h = self.registry.status(aid)
        if h is not None:
            self.bus.publish(HealthChanged(aid, h.health))  # we speak for it now
        el = self._elsewhere.get(aid)
        if el is None or el.instance in self._alive:
            return
        del self._elsewhere[aid]
        if el.state == "queued":
            try:
                self.lifecycle.request(aid, el.kind, source="failover", check_id=el.check_id)
                self.adopted.append(el.check_id)
                del self.adopted[:-256]
                log.warning("instance %s went away; its queued check %s on %s runs here",
                            el.instance, el.check_id, aid)
            except CheckRefused as exc:
                log.warning("queued check %s of vanished %s not taken over: %s",
                            el.check_id, el.instance, exc.message)
            return
        self._record_failover(aid, el)

    def _record_failover(self, aid: str, el: _Elsewhere) -> None:
        kind: CheckKind = "homing" if el.kind == "homing" else "self_check"
        st = self.registry.status(aid)
        sensor = st.sensor_kind if st is not None and st.sensor_kind else "?"
        reason = FAILOVER_REASON.format(instance=el.instance, aid=aid)
        report = CheckReport.aborted(el.check_id, aid, kind, sensor, reason, refused=False)
        now = datetime.now(UTC)
        try:
            started = datetime.fromisoformat(el.time.replace("Z", "+00:00"))
        except ValueError:
            started = now
        result = replace(
            CheckResult.from_report(report, started, now, service=el.instance),
            max_abs_force_n=None,
            max_displacement_m=None,
            duration_s=max(0.0, (now - started).total_seconds()),
            restore={"kind": "adapter_deadline", "completed": True, "recorded_by": self.instance},
        )
        self.failovers.append(result)
        del self.failovers[:-256]
        log.warning("check %s on %s was running on vanished instance %s: recorded as aborted",
                    el.check_id, aid, el.instance)
        self.bus.publish(CheckFinished(result, {}))
        before = self._pre_health.get(aid) or (st.health if st is not None else policy.INITIAL)
        h, _ = policy.after_check(before, result, 0, drove=True, interrupted=True,
                                  policy=self.health_policy)
        if self.registry.set_health(aid, h, self.clock()):
            self.bus.publish(HealthChanged(aid, h))

