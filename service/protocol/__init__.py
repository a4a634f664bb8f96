"""The plant ⇄ service wire contract (PROTOCOL.md) in one place.

* :mod:`.codec` — strict decoding and encoding of every payload, drop counting;
* :mod:`.keys` — key expressions with configurable prefixes, the actuator-id rule;
* :mod:`.zenoh_config` — a ``zenoh.Config`` from a JSON5 file plus the usual flags;
* :mod:`.handles` — undeclaring Zenoh entities safely.

Plant adapters import only this package and :mod:`service.core` types.
"""

from .codec import (
    MAX_PRESSURE_PA,
    PROTOCOL_VERSION,
    DropCounter,
    Release,
    WindowRequest,
    decode_json,
    decode_position,
    decode_pressure,
    decode_release,
    decode_valves,
    decode_window,
    decode_window_request,
    encode,
    encode_position,
    encode_pressure,
    encode_release,
    encode_valves,
    encode_window,
    encode_window_request,
)
from .keys import AID_RE, DiagKeys, PlantKeys, validate_aid, validate_prefix, validate_selector

__all__ = [
    "PROTOCOL_VERSION",
    "MAX_PRESSURE_PA",
    "DropCounter",
    "Release",
    "WindowRequest",
    "decode_json",
    "decode_position",
    "decode_pressure",
    "decode_release",
    "decode_valves",
    "decode_window",
    "decode_window_request",
    "encode",
    "encode_position",
    "encode_pressure",
    "encode_release",
    "encode_valves",
    "encode_window",
    "encode_window_request",
    "AID_RE",
    "DiagKeys",
    "PlantKeys",
    "validate_aid",
    "validate_prefix",
    "validate_selector",
]
