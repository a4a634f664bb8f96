""":class:`ZenohChannels`: a :class:`~service.link.PollingLink` speaking PROTOCOL.md over Zenoh.

One per active check, on the service's shared session. Its subscribers use
Zenoh's own FIFO channels (the Rust side queues; no Python thread runs per
sample), so the real-time loop drains them with ``try_recv``. A payload that
fails to decode is counted (:class:`~service.protocol.codec.DropCounter`),
logged rate-limited and dropped.

QoS of what it publishes (reasons in ``docs/protocol.md``):

* ``valves``: priority REAL_TIME, congestion DROP (express by settings). A
  command is worth something only until its deadline and is superseded a
  sample period later; BLOCK would let a congested link stall the loop, while
  the adapter's deadline already makes a lost command safe.
* ``valves/release`` and ``window/request``: REAL_TIME, BLOCK, express: one
  message each per check that must not be lost.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import zenoh

from ..core.errors import SampleError
from ..core.types import PositionSample, PressureSample, ValveCommand, WindowState
from ..link import SideEvent
from ..protocol.codec import (
    MAX_PLANT_TIME_S,
    MAX_PRESSURE_PA,
    DropCounter,
    decode_position,
    decode_pressure,
    decode_window,
    encode_release,
    encode_window_request,
)
from ..protocol.handles import undeclare
from ..protocol.keys import PlantKeys

__all__ = ["ZenohChannels", "MAX_SAMPLE_BYTES"]

_JSON = zenoh.Encoding.APPLICATION_JSON
MAX_SAMPLE_BYTES = 4096
"""Samples longer than this are dropped unparsed (a sample is ~80 bytes)."""


class ZenohChannels:
    """One actuator over Zenoh for one check (module docstring).

    Parameters
    ----------
    session : zenoh.Session
        The service's open session.
    keys : PlantKeys
        Plant key builder.
    aid : str
        Actuator id.
    express_valves : bool
        Write each valve command to the socket at once.
    capacity : int
        Pressure samples Zenoh holds before its receive task blocks.
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: PlantKeys,
        aid: str,
        express_valves: bool = True,
        capacity: int = 8192,
    ) -> None:
        self.session = session
        self.keys = keys
        self.aid = aid
        self.drops = DropCounter()
        self._express = express_valves
        self._capacity = capacity
        self._decls: list[Any] = []
        self._sub_p: Any = None
        self._sub_pos: Any = None
        self._sub_win: Any = None
        self._valves: zenoh.Publisher | None = None
        self._key_p = keys.pressure(aid)
        self._key_pos = keys.position(aid)
        self._key_win = keys.window(aid)

    def open(self, check_id: str, duration_s: float) -> None:
        s, k, aid = self.session, self.keys, self.aid
        self._valves = s.declare_publisher(
            k.valves(aid),
            encoding=_JSON,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.DROP,
            express=self._express,
        )
        self._sub_p = s.declare_subscriber(self._key_p, zenoh.handlers.FifoChannel(self._capacity))
        self._sub_pos = s.declare_subscriber(self._key_pos, zenoh.handlers.FifoChannel(1024))
        self._sub_win = s.declare_subscriber(self._key_win, zenoh.handlers.FifoChannel(256))
        self._decls = [self._sub_p, self._sub_pos, self._sub_win, self._valves]
        s.put(
            k.window_request(aid),
            encode_window_request(check_id, duration_s),
            encoding=_JSON,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )

    def drain(self) -> tuple[list[PressureSample], list[SideEvent]]:
        side: list[SideEvent] = []
        for sub, key, decode in (
            (self._sub_pos, self._key_pos, decode_position),
            (self._sub_win, self._key_win, decode_window),
        ):
            while (sample := sub.try_recv()) is not None:
                ev = self._decode(sample, key, decode)
                if ev is not None:
                    side.append(ev)
        if len(side) > 1:
            side.sort(key=_t)
        pressure: list[PressureSample] = []
        sub_p = self._sub_p
        loads = json.loads
        key = self._key_p
        while (sample := sub_p.try_recv()) is not None:
            s = _fast_pressure(sample, loads)
            if s is None:
                s = self._decode(sample, key, decode_pressure)
                if s is None:
                    continue
            pressure.append(s)
        return pressure, side

    def _decode(self, sample: zenoh.Sample, key: str, decode: Callable[[bytes], Any]) -> Any:
        try:
            raw = sample.payload.to_bytes()
            if len(raw) > MAX_SAMPLE_BYTES:
                raise SampleError(f"payload of {len(raw)} bytes is too large")
            if sample.kind != zenoh.SampleKind.PUT:
                raise SampleError("not a PUT sample")
            return decode(raw)
        except SampleError as exc:
            self.drops.drop(key, str(exc))
        except Exception as exc:  # noqa: BLE001 - a bad payload never stops the loop
            self.drops.drop(key, f"undecodable: {type(exc).__name__}: {exc}")
        return None

    def send_valves(self, cmd: ValveCommand) -> None:
        pub = self._valves
        if pub is None:
            raise RuntimeError("the link is not open")
        pub.put(
            f'{{"t":{cmd.t!r},"seq":{cmd.seq},"u_p":{cmd.u_p!r},"u_n":{cmd.u_n!r},'
            f'"valid_for_s":{cmd.valid_for_s!r}}}'
        )

    def release(self, t: float, check_id: str, reason: str) -> None:
        self.session.put(
            self.keys.release(self.aid),
            encode_release(t, check_id, reason),
            encoding=_JSON,
            priority=zenoh.Priority.REAL_TIME,
            congestion_control=zenoh.CongestionControl.BLOCK,
            express=True,
        )

    def close(self) -> None:
        undeclare(*self._decls)
        self._decls = []
        self._valves = None


def _t(ev: PositionSample | WindowState) -> float:
    return ev.t


def _fast_pressure(sample: zenoh.Sample, loads: Callable[[bytes], Any]) -> PressureSample | None:
    """The common case of ``decode_pressure`` without its per-field error reporting.

    Returns None when anything is unusual; the caller then decodes it the slow way,
    which says why it is dropped (or accepts it).
    """
    try:
        raw = sample.payload.to_bytes()
        if len(raw) > MAX_SAMPLE_BYTES:
            return None
        o = loads(raw)
        t = o["t"]
        seq = o["seq"]
        p_p = o["p_p"]
        p_n = o["p_n"]
    except Exception:  # noqa: BLE001 - the slow path reports it
        return None
    if (
        type(t) is float
        and type(p_p) is float
        and type(p_n) is float
        and type(seq) is int
        and seq >= 0
        and 0.0 <= t <= MAX_PLANT_TIME_S
        and 0.0 <= p_p <= MAX_PRESSURE_PA
        and 0.0 <= p_n <= MAX_PRESSURE_PA
        and sample.kind == zenoh.SampleKind.PUT
    ):
        return PressureSample(t, seq, p_p, p_n)
    return None
