"""PROTOCOL.md payloads: strict decoding and encoding, no transport.

Every decoder takes the raw payload bytes and returns a typed value or raises
:class:`~service.core.errors.SampleError` saying why; receivers drop and count
(:class:`DropCounter`) and never act on what failed. Unknown fields are ignored.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from ..core.errors import SampleError
from ..core.types import PositionSample, PressureSample, ValveCommand, WindowState

__all__ = [
    "PROTOCOL_VERSION",
    "MAX_PRESSURE_PA",
    "MAX_PLANT_TIME_S",
    "decode_json",
    "decode_pressure",
    "decode_position",
    "decode_window",
    "decode_valves",
    "decode_release",
    "decode_window_request",
    "encode",
    "encode_pressure",
    "encode_position",
    "encode_window",
    "encode_valves",
    "encode_release",
    "encode_window_request",
    "WindowRequest",
    "Release",
    "DropCounter",
]

PROTOCOL_VERSION = 1
"""The description's ``protocol`` field; v1.1 only adds optional fields."""
MAX_LOAD_N = 1.0e6
"""An external axial force beyond 1 MN is outside any pneumatic actuator's range."""
MAX_PRESSURE_PA = 5.0e6
"""Absolute pressures above 50 bar are outside any pneumatic actuator's range."""
MAX_POSITION_M = 10.0
MAX_PLANT_TIME_S = 1.0e10
"""A plant clock beyond ≈ 300 years is no clock: where the service takes differences of
such times (lateness, deadlines) they would lose every digit of a millisecond, or
overflow. Bounds the samples the service reads (the adapter's own decoders keep theirs)."""
log = logging.getLogger(__name__)


def decode_json(payload: bytes | bytearray | memoryview | str) -> dict[str, Any]:
    """UTF-8 JSON object, or SampleError."""
    try:
        raw = payload if isinstance(payload, str) else bytes(payload).decode("utf-8")
        obj = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError, ValueError) as exc:
        raise SampleError(f"not UTF-8 JSON: {exc}") from None
    except RecursionError:
        raise SampleError("JSON nested too deeply") from None
    if not isinstance(obj, dict):
        raise SampleError(f"not a JSON object but {type(obj).__name__}")
    return obj


def _num(obj: Mapping[str, Any], key: str, lo: float = -math.inf, hi: float = math.inf) -> float:
    if key not in obj:
        raise SampleError(f"missing field {key!r}")
    v = obj[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SampleError(f"field {key!r} is not a number")
    try:
        f = float(v)
    except OverflowError:
        raise SampleError(f"field {key!r} is too large for a number") from None
    if not math.isfinite(f):
        raise SampleError(f"field {key!r} is not finite")
    if not lo <= f <= hi:
        raise SampleError(f"field {key!r} = {f!r} outside [{lo}, {hi}]")
    return f


def _int(obj: Mapping[str, Any], key: str) -> int:
    if key not in obj:
        raise SampleError(f"missing field {key!r}")
    v = obj[key]
    if isinstance(v, bool) or not isinstance(v, int):
        if isinstance(v, float) and v.is_integer() and abs(v) < 2**53:
            v = int(v)
        else:
            raise SampleError(f"field {key!r} is not an integer")
    if v < 0:
        raise SampleError(f"field {key!r} is negative")
    return v


def _str(obj: Mapping[str, Any], key: str, max_len: int = 256) -> str:
    if key not in obj:
        raise SampleError(f"missing field {key!r}")
    v = obj[key]
    if not isinstance(v, str) or len(v) > max_len:
        raise SampleError(f"field {key!r} is not a string of at most {max_len} characters")
    return v


def decode_pressure(payload: bytes | str) -> PressureSample:
    o = decode_json(payload)
    return PressureSample(
        t=_num(o, "t", 0.0, MAX_PLANT_TIME_S),
        seq=_int(o, "seq"),
        p_p=_num(o, "p_p", 0.0, MAX_PRESSURE_PA),
        p_n=_num(o, "p_n", 0.0, MAX_PRESSURE_PA),
    )


def decode_position(payload: bytes | str) -> PositionSample:
    o = decode_json(payload)
    kind = o.get("kind")
    if kind not in ("incremental", "absolute"):
        raise SampleError("field 'kind' must be 'incremental' or 'absolute'")
    return PositionSample(
        t=_num(o, "t", 0.0, MAX_PLANT_TIME_S),
        kind=kind,
        value=_num(o, "value", -MAX_POSITION_M, MAX_POSITION_M),
    )


def decode_window(payload: bytes | str) -> WindowState:
    o = decode_json(payload)
    g = o.get("granted")
    if not isinstance(g, bool):
        raise SampleError("field 'granted' must be a boolean")
    load = o.get("load_n")
    load_n = None if load is None else _num(o, "load_n", -MAX_LOAD_N, MAX_LOAD_N)
    return WindowState(t=_num(o, "t", 0.0, MAX_PLANT_TIME_S), granted=g, load_n=load_n)


def decode_valves(payload: bytes | str) -> ValveCommand:
    o = decode_json(payload)
    return ValveCommand(
        t=_num(o, "t", 0.0),
        seq=_int(o, "seq"),
        u_p=_num(o, "u_p", -1e3, 1e3),
        u_n=_num(o, "u_n", -1e3, 1e3),
        valid_for_s=_num(o, "valid_for_s", 0.0, 10.0),
    )


@dataclass(frozen=True)
class WindowRequest:
    check_id: str
    duration_s: float


@dataclass(frozen=True)
class Release:
    t: float
    check_id: str
    reason: str


def decode_window_request(payload: bytes | str) -> WindowRequest:
    o = decode_json(payload)
    return WindowRequest(
        check_id=_str(o, "check_id"), duration_s=_num(o, "duration_s", 0.0, 3600.0)
    )


def decode_release(payload: bytes | str) -> Release:
    o = decode_json(payload)
    reason = o.get("reason", "")
    return Release(
        t=_num(o, "t", 0.0),
        check_id=_str(o, "check_id"),
        reason=reason if isinstance(reason, str) else str(reason),
    )


def encode(obj: Mapping[str, Any]) -> bytes:
    """Compact UTF-8 JSON; NaN/inf are refused (they are not JSON)."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def encode_pressure(s: PressureSample) -> bytes:
    return encode({"t": s.t, "seq": s.seq, "p_p": s.p_p, "p_n": s.p_n})


def encode_position(s: PositionSample) -> bytes:
    return encode({"t": s.t, "kind": s.kind, "value": s.value})


def encode_window(s: WindowState) -> bytes:
    if s.load_n is None:
        return encode({"t": s.t, "granted": s.granted})
    return encode({"t": s.t, "granted": s.granted, "load_n": s.load_n})


def encode_valves(c: ValveCommand) -> bytes:
    return encode(
        {"t": c.t, "seq": c.seq, "u_p": c.u_p, "u_n": c.u_n, "valid_for_s": c.valid_for_s}
    )


def encode_release(t: float, check_id: str, reason: str) -> bytes:
    return encode({"t": t, "check_id": check_id, "reason": reason})


def encode_window_request(check_id: str, duration_s: float) -> bytes:
    return encode({"check_id": check_id, "duration_s": duration_s})


class DropCounter:
    """Counts dropped payloads per (key, reason) and logs them rate-limited. Thread-safe."""

    def __init__(self, log_interval_s: float = 5.0) -> None:
        self._lock = threading.Lock()
        self.counts: Counter[tuple[str, str]] = Counter()
        self._last_log: dict[str, float] = {}
        self._interval = log_interval_s

    def drop(self, key: str, reason: str) -> None:
        short = reason.split(":")[0][:80]
        now = time.monotonic()
        with self._lock:
            self.counts[(key, short)] += 1
            n = self.counts[(key, short)]
            last = self._last_log.get(key, -math.inf)
            due = now - last >= self._interval
            if due:
                self._last_log[key] = now
        if due:
            log.warning("dropped payload on %s: %s (%d so far for this reason)", key, reason, n)

    def add(self, key: str, reason: str, n: int) -> None:
        """Add ``n`` drops counted elsewhere (no log line)."""
        with self._lock:
            self.counts[(key, reason)] += n

    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return {f"{k}|{r}": n for (k, r), n in self.counts.items()}
