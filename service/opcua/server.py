"""The OPC UA server in front of a :class:`~service.port.ServicePort` (``standstill web``).

It runs in the REST process, never in the real-time engine's (it would compete with the
real-time loop for the GIL), on an asyncio loop of its own thread. The address space is
:mod:`.space`; who may do what is :mod:`.security`.

Values follow the port: :meth:`~service.port.ServicePort.subscribe_events` (health, check
state, results) writes them as they happen, and every ``resync_s`` the actuators are read
again (new actuators, presence, anything an event did not say). A resync never overwrites
what an event wrote while its read was under way, or just before (the port may cache).

::

    with OpcUaServer(settings, port) as ua_server:
        print(ua_server.endpoint)
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

from asyncua import Server, ua
from asyncua.crypto import uacrypto
from cryptography import x509

from ..core.errors import (
    ActuatorAbsent,
    CheckBusy,
    CheckNotApplicable,
    CheckRefused,
    UnknownActuator,
)
from ..core.results import CheckResult
from ..port import ActuatorView, PortEvent, ServicePort
from ..settings import Settings
from . import security
from .space import (
    ActuatorNode,
    AddressSpace,
    health_values,
    leak_values,
    offset_values,
    parse_time,
    result_values,
    state_values,
    view_values,
)

__all__ = ["OpcUaServer", "refusal_status"]

log = logging.getLogger(__name__)

T = TypeVar("T")

_EVENT_GRACE_S = 2.0
"""A resync leaves a group alone if an event wrote it this long before the read began."""


def refusal_status(exc: CheckRefused) -> ua.StatusCode:
    """The status code a refused StartCheck answers with (the reason goes to the log)."""
    if isinstance(exc, UnknownActuator):
        code = ua.StatusCodes.BadNotFound
    elif isinstance(exc, ActuatorAbsent):
        code = ua.StatusCodes.BadResourceUnavailable
    elif isinstance(exc, CheckBusy):
        code = ua.StatusCodes.BadInvalidState
    elif isinstance(exc, CheckNotApplicable):
        code = (
            ua.StatusCodes.BadInvalidArgument
            if exc.code in ("bad_kind", "bad_aid")
            else ua.StatusCodes.BadNotSupported
        )
    elif exc.code == "service_unreachable":
        code = ua.StatusCodes.BadCommunicationError
    else:
        code = ua.StatusCodes.BadResourceUnavailable
    return ua.StatusCode(code)


class OpcUaServer:
    """The OPC UA server (module docstring).

    Parameters
    ----------
    settings : Settings
        ``opcua`` section; ``instance`` names the default ApplicationUri.
    port : ServicePort
        The service.
    start_timeout_s : float
        How long :meth:`start` waits for the server to listen.
    """

    def __init__(self, settings: Settings, port: ServicePort, start_timeout_s: float = 60.0):
        self.settings = settings
        self.s = settings.opcua
        self.port = port
        self.start_timeout_s = start_timeout_s
        self.endpoint = self.s.endpoint
        self.application_uri = self.s.application_uri or f"urn:standstill:opcua:{settings.instance}"
        self.policies: list[ua.SecurityPolicyType] = []
        self.events_applied = 0
        self.resyncs = 0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._queue: asyncio.Queue[PortEvent] | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="opcua-server", daemon=True)
        self._space: AddressSpace | None = None

    # ------------------------------------------------------------ lifetime
    def __enter__(self) -> OpcUaServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> OpcUaServer:
        """Start the server's thread; return once it listens (or raise why it cannot)."""
        self._thread.start()
        if not self._ready.wait(self.start_timeout_s):
            self.close()
            raise TimeoutError(f"the OPC UA server did not start within {self.start_timeout_s} s")
        if self._error is not None:
            self._thread.join(5.0)
            raise RuntimeError(f"the OPC UA server could not start: {self._error}") from (
                self._error
            )
        return self

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop listening, drop the port subscription, end the thread."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):  # the loop has just ended
                loop.call_soon_threadsafe(stop.set)
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # reported to start(); a crash later is logged
            if not self._ready.is_set():
                self._error = exc
                self._ready.set()
            else:
                log.exception("the OPC UA server stopped")

    # -------------------------------------------------------------- server
    async def _make_server(self) -> Server:
        s = self.s
        server = Server()
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name(f"standstill {self.settings.instance}")
        await server.set_application_uri(self.application_uri)
        server.product_uri = "urn:standstill"
        server.manufacturer_name = "standstill"
        server.application_type = ua.ApplicationType.Server
        trust = await security.load_trust(s)
        if s.certificate is not None and s.private_key is not None:
            cert = await uacrypto.load_certificate(str(s.certificate))
            uris = cert.extensions.get_extension_for_class(
                x509.SubjectAlternativeName
            ).value.get_values_for_type(x509.UniformResourceIdentifier)
            if self.application_uri not in uris:
                raise ValueError(
                    f"{s.certificate} is for {', '.join(uris) or 'no URI'}, not for the "
                    f"ApplicationUri {self.application_uri} (set [opcua] application_uri)"
                )
            await server.load_certificate(str(s.certificate))
            await server.load_private_key(str(s.private_key))
        self.policies = security.security_policies(self.endpoint, s.certificate is not None)
        server.set_security_policy(self.policies, permission_ruleset=security.Permissions())
        tokens: list[type] = []
        if s.anonymous:
            tokens.append(ua.AnonymousIdentityToken)
        if s.users:
            tokens.append(ua.UserNameIdentityToken)
        if s.certificate_users and trust is not None and s.certificate is not None:
            tokens.append(ua.X509IdentityToken)
        if not tokens:
            raise ValueError("opcua: no way to log in (anonymous off, no users, no trust)")
        server.set_identity_tokens(tokens)
        server.iserver.user_manager = security.Users(
            {u: p.get_secret_value() for u, p in s.users.items()},
            trust,
            s.certificate_users,
            s.anonymous,
        )
        verify = server.iserver.verify_x509_token

        def verify_user_token(isession: Any, token: Any, signature: Any) -> bytes:
            return security.UserCertificate(verify(isession, token, signature))

        server.iserver.verify_x509_token = verify_user_token
        if trust is not None:
            server.set_certificate_validator(security.validator(trust))
        elif s.certificate is not None:
            log.warning("OPC UA: no [opcua] trust: client application certificates go unchecked")
        idx = await server.register_namespace(s.namespace_uri)
        self._space = AddressSpace(server, idx, self._start_check)
        await self._space.build()
        return server

    async def _main(self) -> None:
        logging.getLogger("asyncua").setLevel(max(logging.WARNING, log.getEffectiveLevel()))
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self._queue = asyncio.Queue()
        server = await self._make_server()
        await server.start()
        tasks: list[asyncio.Task[None]] = []
        unsubscribe: Callable[[], None] | None = None
        try:
            try:
                await self._resync()
            except Exception as exc:
                log.warning("OPC UA: the first read of the actuators failed (%s); retrying", exc)
            unsubscribe = self.port.subscribe_events(self._on_event)
            log.info(
                "OPC UA server on %s (%s; %s)", self.endpoint,
                ", ".join(p.name for p in self.policies), self.application_uri,
            )  # fmt: skip
            self._ready.set()
            tasks = [
                asyncio.create_task(self._consume(), name="opcua-events"),
                asyncio.create_task(self._resync_loop(), name="opcua-resync"),
            ]
            await self._stop.wait()
        finally:
            if unsubscribe is not None:
                unsubscribe()
            for task in tasks:
                task.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            await server.stop()

    # --------------------------------------------------------------- events
    def _on_event(self, ev: PortEvent) -> None:
        """From any thread: hand the event to the server's loop."""
        loop, q = self._loop, self._queue
        if loop is None or q is None or loop.is_closed():
            return
        with contextlib.suppress(RuntimeError):  # closing
            loop.call_soon_threadsafe(q.put_nowait, ev)

    async def _consume(self) -> None:
        assert self._queue is not None
        while True:
            ev = await self._queue.get()
            try:
                await self._apply(ev)
                self.events_applied += 1
            except Exception:
                log.exception("OPC UA: could not apply %s event of %s", ev.kind, ev.aid)

    async def _node(self, aid: str) -> ActuatorNode:
        assert self._space is not None
        node = self._space.actuators.get(aid)
        if node is None:
            node = await self._space.ensure(aid)
            with contextlib.suppress(CheckRefused):
                view = await self._call(self.port.get_actuator, aid)
                await self._space.write(node, view_values(view))
        return node

    async def _apply(self, ev: PortEvent) -> None:
        assert self._space is not None
        node = await self._node(ev.aid)
        now = time.monotonic()
        if ev.kind == "health" and ev.health is not None:
            node.touched["health"] = now
            await self._space.write(node, health_values(ev.health))
        elif ev.kind == "state" and ev.check is not None:
            node.touched["state"] = now
            await self._space.write(node, state_values(ev.check))
        elif ev.kind == "result" and ev.result is not None:
            node.touched["result"] = node.touched["state"] = now
            await self._write_result(node, ev.result)
            await self._space.write(node, state_values(None))

    async def _write_result(self, node: ActuatorNode, r: CheckResult) -> None:
        assert self._space is not None
        source = parse_time(r.ended_at)
        await self._space.write_leaks(node, leak_values(r), source)
        off = offset_values(r)
        if off is not None:
            node.touched["offset"] = time.monotonic()
            node.offset_known = True
            await self._space.write(node, off, source)
        await self._space.write(node, result_values(r), source)  # LastCheckId last

    # --------------------------------------------------------------- resync
    async def _call(self, fn: Callable[..., T], *args: Any) -> T:
        """A blocking port call off the server's loop."""
        return await asyncio.to_thread(fn, *args)

    async def _resync_loop(self) -> None:
        while True:
            await asyncio.sleep(self.s.resync_s)
            try:
                await self._resync()
            except Exception as exc:
                log.warning("OPC UA: could not read the actuators: %s", exc)

    async def _resync(self) -> None:
        assert self._space is not None
        t0 = time.monotonic() - _EVENT_GRACE_S
        views = await self._call(self.port.list_actuators)
        for v in views:
            node = await self._space.ensure(v.aid)
            await self._resync_one(node, v, t0)
        self.resyncs += 1

    async def _resync_one(self, node: ActuatorNode, v: ActuatorView, t0: float) -> None:
        assert self._space is not None

        def fresh(group: str) -> bool:
            return node.touched.get(group, -1.0) > t0

        await self._space.write(node, view_values(v))
        if not fresh("health"):
            await self._space.write(node, health_values(v.health))
        if not fresh("state"):
            check = None
            if v.active_check_id is not None:
                check = await self._call(self.port.get_check, v.active_check_id)
            await self._space.write(node, state_values(check))
        if not fresh("result") and v.last_result is not None:
            await self._write_result(node, v.last_result)
        if not node.offset_known and not fresh("offset"):
            await self._offset_from_history(node)

    async def _offset_from_history(self, node: ActuatorNode) -> None:
        """The latest successful homing from the history, once (a restart keeps the offset)."""
        assert self._space is not None
        store = self.port.history
        if store is None:
            return
        try:
            rec = await self._call(store.latest_offset, node.aid)
        except CheckRefused:
            return
        node.offset_known = True
        if rec is None or rec.result is None:
            return
        try:
            r = CheckResult.from_json(rec.result)
        except ValueError:
            return
        off = offset_values(r)
        if off is not None:
            await self._space.write(node, off, parse_time(r.ended_at))

    # --------------------------------------------------------------- method
    def _start_check(self, parent: ua.NodeId, kind: Any) -> list[ua.Variant] | ua.StatusCode:
        """StartCheck(Kind) on an actuator's MethodSet (asyncua's worker thread).

        Only authenticated users get here (:class:`~.security.Permissions`).
        """
        assert self._space is not None
        aid = self._space.method_sets.get(parent)
        k = kind.Value if isinstance(kind, ua.Variant) else kind
        if aid is None:
            return ua.StatusCode(ua.StatusCodes.BadNodeIdUnknown)
        if k not in ("homing", "self_check"):
            return ua.StatusCode(ua.StatusCodes.BadInvalidArgument)
        try:
            view = self.port.start_check(aid, str(k))
        except CheckRefused as exc:
            log.info("OPC UA: StartCheck(%s) on %s refused: %s", k, aid, exc.message)
            return refusal_status(exc)
        log.info("OPC UA: %s %s started as %s", aid, k, view.check_id)
        pos = view.position if view.position is not None else -1
        return [
            ua.Variant(view.check_id, ua.VariantType.String),
            ua.Variant(view.state, ua.VariantType.String),
            ua.Variant(pos, ua.VariantType.Int32),
        ]
