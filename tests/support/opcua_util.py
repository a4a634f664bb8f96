"""Helpers of the OPC UA tests: asyncua's own client, subscriptions that can be awaited."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from asyncua import Client, Node, ua

NAMESPACE = "urn:standstill:actuators"


@dataclass
class Change:
    value: Any
    at: float
    """Wall-clock time (``time.time()``) the client was told."""
    status: int


@dataclass
class Watch:
    """Data changes of subscribed nodes, in order, awaitable."""

    changes: dict[str, list[Change]] = field(default_factory=dict)
    names: dict[Any, str] = field(default_factory=dict)
    _cond: asyncio.Condition = field(default_factory=asyncio.Condition)

    def datachange_notification(self, node: Node, val: Any, data: Any) -> None:
        name = self.names.get(node.nodeid, str(node.nodeid))
        status = data.monitored_item.Value.StatusCode.value
        self.changes.setdefault(name, []).append(Change(val, time.time(), status))
        asyncio.get_running_loop().create_task(self._notify())

    async def _notify(self) -> None:
        async with self._cond:
            self._cond.notify_all()

    async def wait_for(
        self, name: str, pred: Callable[[Change], bool], timeout_s: float, after: int = 0
    ) -> Change:
        """The first change of ``name`` (from index ``after``) that ``pred`` accepts."""

        def found() -> Change | None:
            return next((c for c in self.changes.get(name, [])[after:] if pred(c)), None)

        async with self._cond:
            await asyncio.wait_for(self._cond.wait_for(lambda: found() is not None), timeout_s)
        got = found()
        assert got is not None
        return got

    def count(self, name: str) -> int:
        return len(self.changes.get(name, []))


async def subscribe(
    client: Client, nodes: dict[str, Node], period_ms: float = 50.0
) -> tuple[Watch, Any]:
    """Subscribe to ``nodes`` (name → node); the watch and the subscription."""
    watch = Watch()
    for name, n in nodes.items():
        watch.names[n.nodeid] = name
    sub = await client.create_subscription(period_ms, watch)
    await sub.subscribe_data_change(list(nodes.values()))
    return watch, sub


async def ns(client: Client) -> int:
    idx: int = await client.get_namespace_index(NAMESPACE)
    return idx


def node(client: Client, idx: int, ident: str) -> Node:
    return client.get_node(ua.NodeId(ident, idx))


async def read(client: Client, idx: int, ident: str) -> ua.DataValue:
    return await node(client, idx, ident).read_data_value(raise_on_bad_status=False)


async def start_check(client: Client, idx: int, aid: str, kind: str) -> list[Any]:
    out: list[Any] = await node(client, idx, f"{aid}.MethodSet").call_method(
        ua.QualifiedName("StartCheck", idx), kind
    )
    return out
