"""Self-calibration in operation: the service fits, versions, applies and publishes each
actuator's calibration itself, re-fits when checks disagree with it, and says when the
plant has drifted.

:class:`SelfCalibration` is an extension of
:class:`~service.engine.service.StandstillService` (attached after
:class:`~service.engine.history.History`, whose store and
:meth:`~service.engine.history.History.fit_calibration` it uses). It follows the event
bus on a thread of its own:

* every finished check that can serve (:func:`service.core.commissioning.point_from_result`)
  becomes a point of its actuator (the newest :data:`MAX_POINTS`, loaded from the store at
  start);
* **without a calibration in force**, as soon as the points cover the commissioning plan
  (:func:`~service.core.commissioning.plan`) — or, outside a commissioning session, as soon
  as any four or more give an acceptable fit — it fits the full model
  (``fit_calibration(..., full=True)``): a new version, in force from the next check,
  announced on the bus (:class:`~service.engine.events.CalibrationChanged`) and on
  ``diag/<aid>/calibration``;
* **with one in force**, each new check is compared with its prediction
  (:func:`~service.core.commissioning.disagreement`); :data:`REFIT_AFTER` checks in a row
  beyond :data:`DISAGREE_Z` standard deviations make it re-fit from those checks (the
  plant as it is now), else from the newest point of each target; a re-fit that moved
  the valve ratio or a dead volume beyond their combined uncertainty
  (:func:`~service.core.commissioning.drifted`), or a disagreement no re-fit can
  resolve, is **drift**: the actuator's health becomes ``MAINTENANCE_REQUIRED`` with the
  reason (kept while the drift stands, whatever the checks' own health says), until a
  commissioning clears it.

**Commissioning.** A person guides it through REST (``/api/v1/actuators/{aid}/
commissioning``) or ``standstill commission AID``: start a session (only its points
count), then for each step of the plan move the piston where it says and ask for a point
(the service runs the check and remembers where it was); an encoder's end stops are
*marked* first (``mark``: the service reads the encoder with the piston against the stop,
and the plan's outer checks, at 82–92 % of each half-stroke, are anchored there);
the calibration is fitted when the plan is complete (or on ``finish``). The operation is
``commissioning`` of the service's API (``diag/service/<instance>/api/commissioning``,
:data:`ACTIONS`); :meth:`SelfCalibration.api` answers it in-process.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

from ..core.calibration import Calibration, CalibrationPoint, calibration_from_dict
from ..core.commissioning import (
    acceptable,
    anchor,
    disagreement,
    drifted,
    plan,
    point_from_result,
    targets,
)
from ..core.commissioning import fit as commissioning_fit
from ..core.errors import CheckRefused, ParameterError, UnknownActuator
from ..core.results import Health
from ..settings import Settings
from .events import CalibrationChanged, CheckFinished, HealthChanged
from .history import CALIBRATION_KIND, CalibrationRefused, History

if TYPE_CHECKING:
    import zenoh

    from .service import StandstillService

__all__ = ["SelfCalibration", "ACTIONS", "MAX_POINTS", "REFIT_AFTER", "DISAGREE_Z"]

log = logging.getLogger(__name__)

MAX_POINTS = 16
"""Points kept per actuator."""
REFIT_AFTER = 2
"""Checks in a row that disagree with the calibration before it is re-fitted."""
DISAGREE_Z = 3.0
"""A check disagrees with the calibration beyond this many standard deviations."""
ACTIONS = ("status", "start", "point", "mark", "finish", "cancel")
"""The actions of the ``commissioning`` operation."""
_AT = {"inside": 0, "end_stop_minus": -1, "end_stop_plus": 1}


@dataclass
class _Actuator:
    points: list[tuple[str, CalibrationPoint]] = field(default_factory=list)
    session: bool = False
    session_started: float | None = None
    declared: dict[str, int] = field(default_factory=dict)
    marks: dict[int, float] = field(default_factory=dict)
    """The session's end-stop marks: −1/+1 → the encoder read against that stop."""
    disagree: int = 0
    last_z: float | None = None
    drift: str = ""
    note: str = ""
    starting: int = 0
    """Commissioning points whose check is being started (their ``declared`` not set yet)."""
    deciding: int = 0
    """Results taken whose point and fit are not decided yet (``status`` says
    ``deciding``: a plan that reads complete may still get its calibration)."""


class SelfCalibration:
    """The self-calibration of one service instance (module docstring)."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self._svc: StandstillService | None = None
        self._history: History | None = None
        self._q: queue.Queue[tuple[str, Any] | None] = queue.Queue()
        self._lock = threading.RLock()
        self._started = threading.Condition(self._lock)
        self._state: dict[str, _Actuator] = {}
        self._thread: threading.Thread | None = None
        self._unsub: list[Callable[[], None]] = []
        self.api_ops: dict[str, Callable[[dict[str, Any]], Any]] = {"commissioning": self.api}
        """Operations of the service's API this extension answers (``LocalPort.call``)."""

    # ------------------------------------------------------------ lifetime
    def attach(self, svc: StandstillService) -> None:
        self._svc = svc
        self._history = next((e for e in svc.extensions if isinstance(e, History)), None)
        self._unsub += [
            svc.bus.subscribe("check_finished", lambda ev: self._q.put(("result", ev))),
            svc.bus.subscribe("health", self._on_health),
        ]
        node = svc.node
        if node is not None:
            node.api_handlers["commissioning"] = self._zenoh_handler(node)
        self._thread = threading.Thread(target=self._loop, name="selfcal", daemon=True)
        self._thread.start()

    def start(self) -> None:
        """Load each actuator's recent usable checks from the store."""
        store = self._history.store if self._history is not None else None
        if store is None:
            return
        try:
            aids = store.actuators()
        except Exception:  # noqa: BLE001 - the store may be unavailable: start empty
            log.exception("self-calibration: the store cannot be read")
            return
        for aid in aids:
            stops: dict[str, int] = {}
            enc: dict[str, float] = {}
            recs = store.calibrations(aid, CALIBRATION_KIND)
            if recs:
                d = recs[0].data
                stops = {str(k): int(v) for k, v in (d.get("end_stops") or {}).items()}
                enc = {str(k): float(v) for k, v in (d.get("stop_encoders") or {}).items()}
            page = store.history(aid, outcome="ok", limit=MAX_POINTS)
            pts = []
            for rec in reversed(list(page.items)):
                cid = rec.check_id
                p = point_from_result(rec.result or {}, stops.get(cid, 0), enc.get(cid))
                if p is not None:
                    pts.append((rec.check_id, p))
            if pts:
                with self._lock:
                    self._st(aid).points = pts

    def close(self) -> None:
        for un in self._unsub:
            un()
        self._unsub = []
        self._q.put(None)
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def flush(self, timeout_s: float = 10.0) -> bool:
        """Wait until every finished check seen so far has been processed."""
        done = threading.Event()
        self._q.put(("flush", done))
        return done.wait(timeout_s)

    def _st(self, aid: str) -> _Actuator:
        st = self._state.get(aid)
        if st is None:
            st = self._state[aid] = _Actuator()
        return st

    # ------------------------------------------------------------- the loop
    def _loop(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            what, ev = item
            if what == "flush":
                ev.set()
                continue
            try:
                self._on_result(ev)
            except Exception:
                log.exception("self-calibration of a finished check failed")

    def _on_result(self, ev: CheckFinished) -> None:
        svc = self._svc
        if svc is None or self._history is None:
            return
        r = ev.result
        aid = r.aid
        # the history writes on its own thread: the fit reads the store, so wait for it
        self._history.wait_recorded(r.check_id, 10.0)
        with self._lock:
            st = self._st(aid)
            # a point's check may end before ``api`` has said where it was: wait for that
            self._started.wait_for(lambda: st.starting == 0, 10.0)
            end_stop = st.declared.pop(r.check_id, 0)
            p = point_from_result(r.to_json(), end_stop)
            if p is None:
                return
            params = svc.actuator_params(aid)
            if st.session and st.marks and params is not None:
                # in a marked stop's band: anchored at its mark (one point per stop)
                p = anchor(p, params, st.marks, [q.end_stop for _, q in st.points])
            st.points.append((r.check_id, p))
            del st.points[:-MAX_POINTS]
            st.deciding += 1  # in the same hold of the lock as the check's pending entry
        try:
            self._decide(aid, st, p, r.check_id)
        finally:
            with self._lock:
                st.deciding -= 1

    def _decide(self, aid: str, st: _Actuator, p: CalibrationPoint, check_id: str) -> None:
        """A new point: fit (commissioning, or the first self-calibration), or judge the
        calibration in force by it."""
        svc = self._svc
        assert svc is not None
        params = svc.actuator_params(aid)
        if params is None:
            return
        cur = svc.calibration(aid)
        if cur is None or st.session:
            self._maybe_fit(aid, st, params)
            return
        version, cal = cur
        try:
            z = disagreement(cal, params, p)
        except (ValueError, ZeroDivisionError):
            return
        st.last_z = z
        if z <= DISAGREE_Z:
            st.disagree = 0
            return
        st.disagree += 1
        log.info("check %s of %s disagrees with calibration v%d by %.1f σ (%d in a row)",
                 check_id, aid, version, z, st.disagree)  # fmt: skip
        if st.disagree >= REFIT_AFTER:
            self._refit(aid, st, params, cal)

    def _maybe_fit(self, aid: str, st: _Actuator, params: Any) -> None:
        pts = st.points
        pl = plan(params, pts, st.marks)
        if st.session and not pl.complete:
            st.note = pl.next_instruction
            return
        if not st.session and len(pts) < len(targets(params.position_sensor.kind)):
            return
        use = self._spread(params, pts) if not st.session else pts
        if not st.session:
            # outside a session: fit only when the points alone are good enough
            try:
                cal = commissioning_fit(params, [p for _, p in use])
            except ParameterError:
                return
            if not acceptable(cal, params, [p for _, p in use])[0]:
                return
        self._fit(aid, st, use, origin="commissioning" if st.session else "self-calibration")

    def _spread(
        self, params: Any, pts: list[tuple[str, CalibrationPoint]]
    ) -> list[tuple[str, CalibrationPoint]]:
        """The newest point of each target of the plan, then the other points, newest first."""
        pl = plan(params, pts)
        chosen = {s.check_id for s in pl.steps if s.check_id is not None}
        first = [(c, p) for c, p in pts if c in chosen]
        rest = [(c, p) for c, p in reversed(pts) if c not in chosen]
        return first + rest[: max(0, 6 - len(first))]

    def _fit(
        self,
        aid: str,
        st: _Actuator,
        use: list[tuple[str, CalibrationPoint]],
        origin: str,
        drift: str = "",
    ) -> Calibration | None:
        assert self._history is not None
        ids = [c for c, _ in use]
        stops = {c: p.end_stop for c, p in use if p.end_stop}
        marks = {
            c: p.stop_encoder_m for c, p in use if p.end_stop and p.stop_encoder_m is not None
        }
        try:
            rec = self._history.fit_calibration(
                aid, ids, full=True, end_stops=stops, origin=origin, stop_encoders=marks
            )
        except (CalibrationRefused, CheckRefused) as exc:
            st.note = f"not fitted: {exc}"
            log.info("self-calibration of %s not fitted: %s", aid, exc)
            return None
        cal = calibration_from_dict(rec.data["calibration"])
        st.session = False
        st.disagree = 0
        st.note = f"calibration v{rec.version} in force ({origin})"
        log.info("self-calibration of %s: v%d from %d checks (%s)", aid, rec.version, len(ids),
                 origin)  # fmt: skip
        self._publish(aid, rec.version, cal, origin, drift)
        return cal

    def _refit(self, aid: str, st: _Actuator, params: Any, old: Calibration) -> None:
        # first from the checks that disagree (the plant as it is now): the older points
        # predate the change, and a fit that mixes them with these cannot be acceptable
        recent = st.points[-st.disagree :] if st.disagree else []
        new = None
        for pts in (recent, st.points):
            use = self._spread(params, pts)
            if len(use) < 2:
                continue
            try:
                cand = commissioning_fit(params, [p for _, p in use])
                ok, _ = acceptable(cand, params, [p for _, p in use])
            except ParameterError:
                ok = False
            if ok:
                # the drift goes out with the calibration it made
                new = self._fit(aid, st, use, origin="re-fit", drift=drifted(old, cand))
                break
        if new is None:
            why = (
                f"{st.disagree} checks in a row disagree with the calibration by more than "
                f"{DISAGREE_Z:.0f} σ; commission the actuator again"
            )
            self._flag(aid, st, why)
            return
        why = drifted(old, new)
        if why:
            self._flag(aid, st, f"calibration drift: {why}")

    # ----------------------------------------------------------- publishing
    def _publish(self, aid: str, version: int, cal: Calibration, origin: str, drift: str) -> None:
        svc = self._svc
        assert svc is not None
        ev = CalibrationChanged(aid, version, asdict(cal), origin, drift)
        svc.bus.publish(ev)
        node = svc.node
        if node is not None:
            try:
                key = f"{node.dkeys.prefix}/{aid}/calibration"
                svc.session.put(key, json.dumps(ev.to_json(), default=list))
            except Exception:  # noqa: BLE001 - a lost announcement is not a lost calibration
                log.exception("calibration of %s not published", aid)

    def _flag(self, aid: str, st: _Actuator, why: str) -> None:
        st.drift = why
        log.warning("%s: %s", aid, why)
        self._assert_health(aid, st)

    def _assert_health(self, aid: str, st: _Actuator) -> None:
        svc = self._svc
        if svc is None or not st.drift:
            return
        h = Health("MAINTENANCE_REQUIRED", st.drift)
        if svc.registry.set_health(aid, h, time.monotonic()):
            svc.bus.publish(HealthChanged(aid, h))

    def _on_health(self, ev: HealthChanged) -> None:
        """Keep MAINTENANCE_REQUIRED while a drift stands (a check's own health would clear
        it: the check measured fine, the calibration is what is off)."""
        with self._lock:
            st = self._state.get(ev.aid)
            drift = st.drift if st is not None else ""
        if drift and st is not None and ev.health.status == "NORMAL":
            # not from within the bus's hook: the new health is published from a thread
            threading.Thread(target=self._assert_health, args=(ev.aid, st), daemon=True).start()

    # ------------------------------------------------------- commissioning
    def api(self, args: dict[str, Any]) -> dict[str, Any]:
        """The ``commissioning`` operation: ``{"aid", "action", "at"}`` (module docstring).

        Raises
        ------
        UnknownActuator
            No such actuator, or no description yet.
        CheckRefused
            The check of a point was refused (busy, absent, ...), or a bad action.
        """
        svc = self._svc
        if svc is None:
            raise CheckRefused("the service is not started", code="shutting_down")
        aid = str(args.get("aid") or "")
        action = str(args.get("action") or "status")
        if action not in ACTIONS:
            raise CheckRefused(f"action must be one of {', '.join(ACTIONS)}", code="bad_request")
        params = svc.actuator_params(aid)
        if params is None:
            raise UnknownActuator(f"no description of {aid!r} yet", aid=aid)
        with self._lock:
            st = self._st(aid)
            if action == "start":
                self._begin(st)
                st.declared = {}
            elif action == "cancel":
                st.session = False
                st.note = "commissioning cancelled"
        if action == "point":
            at = str(args.get("at") or "inside")
            if at not in _AT:
                raise CheckRefused(f"at must be one of {', '.join(_AT)}", code="bad_request")
            kind = "homing" if params.position_sensor.kind == "incremental" else "self_check"
            with self._lock:
                st.starting += 1
            try:
                cid = svc.start_check(aid, kind, source="commissioning")
                with self._lock:
                    st.declared[cid] = _AT[at]
                    if not st.session:  # a point starts a session, as ``start`` does
                        self._begin(st)
            finally:
                with self._lock:
                    st.starting -= 1
                    self._started.notify_all()
            out = self.status(aid)
            out["check_id"] = cid
            return out
        if action == "mark":
            at = str(args.get("at") or "")
            side = _AT.get(at, 0)
            if not side:
                raise CheckRefused(
                    "at must be end_stop_minus or end_stop_plus", code="bad_request"
                )
            if params.position_sensor.kind != "incremental":
                raise CheckRefused(
                    "an absolute sensor's commissioning marks no end stop", code="bad_request"
                )
            value = svc.read_position(aid)
            with self._lock:
                if not st.session:
                    self._begin(st)
                st.marks[side] = value
                st.note = (
                    f"{'−' if side < 0 else '+'} end stop marked: the encoder reads "
                    f"{value * 1e3:+.3f} mm there"
                )
            return self.status(aid)
        if action == "finish":
            with self._lock:
                use = list(st.points)
            if len(use) < 2:
                raise CalibrationRefused("commissioning needs two or more points")
            if self._fit(aid, st, use, origin="commissioning") is None:  # in a session or not
                raise CalibrationRefused(st.note or "the calibration could not be fitted")
        return self.status(aid)

    @staticmethod
    def _begin(st: _Actuator) -> None:
        """A new commissioning session: only its points count, and it clears a drift."""
        st.session, st.session_started = True, time.time()
        st.points = []
        st.marks = {}
        st.drift, st.note = "", "commissioning started"

    def status(self, aid: str) -> dict[str, Any]:
        """Where commissioning and self-calibration of ``aid`` stand (JSON-ready)."""
        svc = self._svc
        assert svc is not None
        params = svc.actuator_params(aid)
        if params is None:
            raise UnknownActuator(f"no description of {aid!r} yet", aid=aid)
        with self._lock:
            st = self._st(aid)
            pts = list(st.points)
            marks = dict(st.marks)
            out: dict[str, Any] = {
                "aid": aid,
                "session": st.session,
                "pending_checks": sorted(st.declared),
                "deciding": st.deciding > 0,
                "note": st.note,
                "drift": st.drift,
                "last_disagreement_sigma": st.last_z,
            }
        out["plan"] = plan(params, pts, marks).to_dict()
        out["half_stroke_m"] = params.cylinder.half_stroke_m
        out["marks"] = {("end_stop_minus" if k < 0 else "end_stop_plus"): v
                        for k, v in sorted(marks.items())}  # fmt: skip
        cur = svc.calibration(aid)
        out["calibration"] = (
            {"version": cur[0], **asdict(cur[1])} if cur is not None else None
        )
        out["points"] = [
            {"check_id": c, "sensor_value_m": p.encoder_m, "y_hat_m": p.y_hat_m,
             "end_stop": p.end_stop, "stop_sensor_value_m": p.stop_encoder_m}
            for c, p in pts
        ]  # fmt: skip
        return out

    def _zenoh_handler(self, node: Any) -> Callable[[zenoh.Query], None]:
        from ..protocol.codec import encode
        from .api_server import _args  # the same argument parsing as every operation

        key = node.dkeys.api(node.instance, "commissioning")

        def handle(q: zenoh.Query) -> None:
            import zenoh as z

            try:
                body = self.api(_args(q))
            except CheckRefused as exc:
                node.reply_err(q, {**exc.to_json(), "instance": node.instance})
                return
            except (ValueError, TypeError, KeyError) as exc:
                node.reply_err(q, {"error": "bad_request", "reason": str(exc)[:300]})
                return
            q.reply(key, encode({"ok": body}), encoding=z.Encoding.APPLICATION_JSON)

        return handle
