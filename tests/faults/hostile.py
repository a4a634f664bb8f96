"""Generated hostile payloads for the Zenoh keys the service reads or answers (seeded).

:class:`Hostile` mutates a valid payload of each key (a pressure or position sample, a
window message, an actuator description, a query's parameters and JSON body) by one of
many strategies — bytes that are no UTF-8, truncated or non-object JSON, wrong types,
non-finite and huge numbers, missing and extra fields, deep nesting, oversized values,
and values that parse but lie (stale or future times, seq jumps, impossible pressures,
an actuator id that is not the token's, a friction bound that would switch the force
guard off). Each call returns one payload and the name of its strategy, so a fuzz run
can say what it sent.
"""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["Hostile", "NASTY_STRINGS"]

NASTY_STRINGS = [
    "", " ", "\x00", "\u202e", "é" * 300, "../../etc/passwd", "'; DROP TABLE checks; --",
    "%s%s%s%n", "${jndi:ldap://x}", "\ud800".encode("utf-8", "surrogatepass").decode(
        "utf-8", "replace"), "NaN", "Infinity", "-1", "1e309", "true", "null", "[]", "{}",
    "homing ", "HOMING", "self_check\x00", "x" * 5000,
]
_NUMBERS: list[Any] = [
    0, -1, 1, 2**31, 2**63, -(2**63) - 1, 2**64, 10**400, 1e308, -1e308, 5e-324, 0.1,
    -0.0, 1e-300, True, False, None, "1.0", [], {}, [1.0], {"v": 1.0},
]


class Hostile:
    """A seeded source of hostile payloads (module docstring).

    Parameters
    ----------
    seed : int
        Seed of every draw.
    description : dict
        A valid actuator description to mutate.
    """

    def __init__(self, seed: int, description: dict[str, Any] | None = None) -> None:
        self.rng = np.random.default_rng(seed)
        self.base_description = description or {}
        self.strategies: dict[str, int] = {}

    # ------------------------------------------------------------ pieces
    def _pick(self, seq: list[Any]) -> Any:
        return seq[int(self.rng.integers(len(seq)))]

    def _garbage(self) -> bytes:
        n = int(self.rng.integers(0, 300))
        return bytes(self.rng.integers(0, 256, n, dtype=np.uint8))

    def _nested(self) -> bytes:
        depth = int(self._pick([50, 1000, 100_000]))
        return b"[" * depth + b"]" * depth if self.rng.random() < 0.5 else (
            b'{"a":' * depth + b"1" + b"}" * depth
        )

    def _number(self) -> Any:
        return self._pick(_NUMBERS)

    def _value(self) -> Any:
        r = self.rng.random()
        if r < 0.5:
            return self._number()
        if r < 0.8:
            return self._pick(NASTY_STRINGS)
        return [self._number() for _ in range(int(self.rng.integers(0, 5)))]

    def _dumps(self, obj: Any) -> bytes:
        # allow_nan: the wire may carry NaN/Infinity tokens (json's extension) on purpose
        return json.dumps(obj, allow_nan=True, default=str).encode()

    def _mutate_obj(self, obj: dict[str, Any]) -> tuple[str, bytes]:
        """One generic mutation of a JSON object payload."""
        o = copy.deepcopy(obj)
        keys = list(o)
        r = int(self.rng.integers(14))
        if r == 0:
            return "garbage", self._garbage()
        if r == 1:
            raw = self._dumps(o)
            return "truncated", raw[: int(self.rng.integers(0, max(1, len(raw))))]
        if r == 2:
            return "not an object", self._dumps(self._pick([[o], "x", 1, None, True, []]))
        if r == 3 and keys:
            del o[self._pick(keys)]
            return "missing field", self._dumps(o)
        if r == 4 and keys:
            o[self._pick(keys)] = self._value()
            return "wrong type", self._dumps(o)
        if r == 5 and keys:
            o[self._pick(keys)] = self._pick([math.nan, math.inf, -math.inf])
            return "non-finite", self._dumps(o)
        if r == 6:
            return "deep nesting", self._nested()
        if r == 7:
            o["pad"] = "x" * int(self._pick([5000, 70_000]))
            return "oversized", self._dumps(o)
        if r == 8:
            for _ in range(int(self.rng.integers(1, 20))):
                o[f"extra{int(self.rng.integers(1000))}"] = self._value()
            return "extra fields", self._dumps(o)
        if r == 9 and keys:
            k = self._pick(keys)
            dup = json.dumps(self._value(), default=str)
            return "duplicate key", self._dumps(o)[:-1] + f', "{k}": {dup}}}'.encode()
        if r == 10:
            return "invalid utf-8", b'{"t": "\xff\xfe", "seq": \xc3\x28}'
        if r == 11 and keys:
            o[self._pick(keys)] = int(self._pick([10**400, 2**64, -(2**63) - 1]))
            return "huge integer", self._dumps(o)
        if r == 12:
            return "empty", b""
        return "bom and whitespace", b"\xef\xbb\xbf  " + self._dumps(o) + b"\n\x00"

    def _count(self, name: str, raw: bytes) -> tuple[str, bytes]:
        self.strategies[name] = self.strategies.get(name, 0) + 1
        return name, raw

    # -------------------------------------------------------------- keys
    def pressure(self, t: float, seq: int) -> tuple[str, bytes]:
        """A hostile ``plant/<aid>/pressure`` payload near plant time ``t``, seq ``seq``."""
        ok = {"t": t, "seq": seq, "p_p": 1.5e5, "p_n": 1.5e5}
        lies: list[tuple[str, Callable[[], dict[str, Any]]]] = [
            ("stale t", lambda: {**ok, "t": t - float(self.rng.uniform(0.01, 100.0))}),
            ("future t", lambda: {**ok, "t": t + float(self.rng.uniform(0.01, 100.0)),
                                  "seq": seq + 1}),
            ("seq jump", lambda: {**ok, "seq": seq + int(self.rng.integers(2, 10**9))}),
            ("seq back", lambda: {**ok, "seq": max(0, seq - int(self.rng.integers(1, 1000)))}),
            ("pressure out of range", lambda: {**ok, "p_p": float(self._pick(
                [-1.0, 0.0, 2.0e6, 9.9e6, 1e12]))}),
            ("pressure spike", lambda: {**ok, "t": t + 1e-4, "seq": seq + 1,
                                        "p_n": 1.5e5 + float(self.rng.uniform(-1e5, 1e5))}),
            ("negative t", lambda: {**ok, "t": -abs(t)}),
        ]
        if self.rng.random() < 0.35:
            name, make = self._pick(lies)
            return self._count(name, self._dumps(make()))
        return self._count(*self._mutate_obj(ok))

    def position(self, t: float, value: float) -> tuple[str, bytes]:
        """A hostile ``plant/<aid>/position`` payload."""
        ok = {"t": t, "kind": "incremental", "value": value}
        lies: list[tuple[str, Callable[[], dict[str, Any]]]] = [
            ("stale t", lambda: {**ok, "t": t - float(self.rng.uniform(0.01, 100.0))}),
            ("future t", lambda: {**ok, "t": t + float(self.rng.uniform(0.06, 100.0))}),
            ("motion", lambda: {**ok, "value": value + float(self.rng.uniform(-0.02, 0.02))}),
            ("wrong kind", lambda: {**ok, "kind": self._pick(["absolute", "relative", ""])}),
            ("out of range", lambda: {**ok, "value": float(self._pick([1.0, -5.0, 1e300]))}),
        ]
        if self.rng.random() < 0.35:
            name, make = self._pick(lies)
            return self._count(name, self._dumps(make()))
        return self._count(*self._mutate_obj(ok))

    def window(self, t: float) -> tuple[str, bytes]:
        """A hostile ``plant/<aid>/window`` payload (never a well-formed revocation: that is
        the plant's to send, and an authorised one would end the check by design)."""
        ok = {"t": t, "granted": True, "load_n": 0.0}
        lies: list[tuple[str, Callable[[], dict[str, Any]]]] = [
            ("load out of range", lambda: {**ok, "load_n": float(self._pick(
                [1e9, -1e9, 5e4]))}),
            ("granted not a bool", lambda: {**ok, "granted": self._pick(
                ["false", 0, None, [], "no"])}),
            ("stale t", lambda: {**ok, "t": t - 50.0}),
        ]
        if self.rng.random() < 0.35:
            name, make = self._pick(lies)
            return self._count(name, self._dumps(make()))
        name, raw = self._mutate_obj(ok)
        try:
            o = json.loads(raw)
        except (ValueError, RecursionError):
            return self._count(name, raw)
        if isinstance(o, dict) and o.get("granted") is False:
            o["granted"] = "false"
            raw = self._dumps(o)
        return self._count(name, raw)

    def description(self, aid: str) -> tuple[str, bytes]:
        """A hostile ``plant/<aid>/info`` reply."""
        d = copy.deepcopy(self.base_description)
        d["aid"] = aid
        lies: list[tuple[str, Callable[[dict[str, Any]], None]]] = [
            ("friction switches the guard off",
             lambda o: o["cylinder"].__setitem__("static_friction_min_n", 1e9)),
            ("negative volume", lambda o: o["cylinder"].__setitem__("dead_volume_p_m3", -1e-5)),
            ("aid not the token's", lambda o: o.__setitem__("aid", aid + "-x")),
            ("supply below exhaust", lambda o: o.__setitem__("supply_pressure_pa", 5e4)),
            ("table not increasing", lambda o: o["valves"]["p"]["table"].__setitem__(
                "u_v", list(reversed(o["valves"]["p"]["table"]["u_v"])))),
            ("table shape", lambda o: o["valves"]["n"]["table"].__setitem__(
                "qm_kg_s", [[1.0]])),
            ("NaN in table", lambda o: o["valves"]["p"]["table"]["qm_kg_s"][0].__setitem__(
                0, math.nan)),
            ("sample rate", lambda o: o.__setitem__("sample_rate_hz", self._value())),
            ("sensor kind", lambda o: o["position_sensor"].__setitem__("kind", self._value())),
            ("protocol", lambda o: o.__setitem__("protocol", self._value())),
            ("section not an object", lambda o: o.__setitem__(
                self._pick(["cylinder", "gas", "valves", "position_sensor"]), self._value())),
            ("nested wrong type", lambda o: o[self._pick(["cylinder", "gas"])].__setitem__(
                self._pick(list(o["cylinder"]) + list(o["gas"])), self._value())),
        ]
        if d and self.rng.random() < 0.6:
            name, mutate = self._pick(lies)
            try:
                mutate(d)
            except (KeyError, TypeError, IndexError, AttributeError):
                name = name + " (on a broken section)"
            return self._count(name, self._dumps(d))
        return self._count(*self._mutate_obj(d))

    def parameters(self) -> tuple[str, str]:
        """Hostile query parameters (``kind=...`` and others)."""
        r = int(self.rng.integers(6))
        v = str(self._pick(NASTY_STRINGS))
        v = "".join(c for c in v if c not in "#?")[:2000]
        if r == 0:
            p = f"kind={v}"
        elif r == 1:
            p = f"kind={v};kind=homing"
        elif r == 2:
            p = ";".join(f"k{i}={v}" for i in range(int(self.rng.integers(1, 50))))
        elif r == 3:
            p = "kind"
        elif r == 4:
            p = "=" * int(self.rng.integers(1, 100))
        else:
            p = f"kind=homing&kind={v}"
        self.strategies["parameters"] = self.strategies.get("parameters", 0) + 1
        return "parameters", p

    def body(self, valid: dict[str, Any]) -> tuple[str, bytes]:
        """A hostile JSON body for a query whose valid body is ``valid``."""
        if self.rng.random() < 0.3:
            o = dict(valid)
            for k in ("limit", "offset", "since", "until", "check_id", "aid", "kind",
                      "check_ids", "reference_m", "owned", "adopt"):
                if self.rng.random() < 0.3:
                    o[k] = self._value()
            return self._count("hostile fields", self._dumps(o))
        return self._count(*self._mutate_obj(valid))
