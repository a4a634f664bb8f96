"""The OPC UA address space of the actuators, shaped after OPC UA for Devices (DI).

::

    Objects/
      Actuators/                         (folder)
        <aid>/                           one object per actuator
          DeviceHealth                   DeviceHealthEnumeration (DI: NORMAL=0, FAILURE=1,
                                         CHECK_FUNCTION=2, OFF_SPEC=3, MAINTENANCE_REQUIRED=4)
          ParameterSet/                  the device's variables (DI's ParameterSet)
            HealthReason, Present, SensorKind,
            CheckState, QueuePosition, ActiveCheckId,
            LastCheckId, LastCheckKind, LastOutcome, LastReason, LastCheckTime, LastResult,
            Estimate_m, EstimateUncertainty_m, Calibrated, CalibrationVersion, Residual_m,
            EncoderOffset_m, EncoderOffsetUncertainty_m, EncoderResolution_m,
            EncoderOffsetCounts, HomeOffsetCounts, OffsetCheckId,
            Leaks/                       one variable per ``leak_*`` field results carry
          MethodSet/
            StartCheck(Kind) -> (CheckId, State, QueuePosition)

Node ids are strings in the actuators' namespace: ``<aid>``, ``<aid>.DeviceHealth``,
``<aid>.ParameterSet.<name>``, ``<aid>.MethodSet.StartCheck``. A value the service does
not have (no check yet, a residual on an incremental actuator, a leak a result does not
carry) is a null value with status ``BadNoData`` — never a made-up number. Values that
come from a result carry its end as their source timestamp.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from asyncua import Node, Server, ua
from asyncua.common.structures104 import new_enum

from ..core.results import CheckResult, Health
from ..port import ActuatorView, CheckView

__all__ = [
    "DEVICE_HEALTH",
    "PARAMETERS",
    "ActuatorNode",
    "AddressSpace",
    "health_values",
    "parse_time",
    "leak_values",
    "offset_values",
    "result_values",
    "state_values",
    "view_values",
]

DEVICE_HEALTH: dict[str, int] = {
    "NORMAL": 0,
    "FAILURE": 1,
    "CHECK_FUNCTION": 2,
    "OFF_SPEC": 3,
    "MAINTENANCE_REQUIRED": 4,
}
"""DI ``DeviceHealthEnumeration`` values of the health names (the same names, NE 107)."""

_S, _B, _I, _D, _T = (
    ua.VariantType.String,
    ua.VariantType.Boolean,
    ua.VariantType.Int32,
    ua.VariantType.Double,
    ua.VariantType.DateTime,
)

PARAMETERS: dict[str, tuple[ua.VariantType, str]] = {
    "HealthReason": (_S, "Why DeviceHealth is what it is."),
    "Present": (_B, "The plant adapter serves this actuator (its liveliness token is there)."),
    "SensorKind": (_S, "The position sensor: incremental or absolute."),
    "CheckState": (_S, "idle, queued or running."),
    "QueuePosition": (_I, "While queued: the place in the admission queue (0 is next)."),
    "ActiveCheckId": (_S, "The check queued or running, if any."),
    "LastCheckId": (_S, "The last finished check."),
    "LastCheckKind": (_S, "Its kind: homing or self_check."),
    "LastOutcome": (_S, "Its outcome: ok, fault or aborted."),
    "LastReason": (_S, "Why, in words, when it was not ok."),
    "LastCheckTime": (_T, "When it ended (UTC)."),
    "LastResult": (_S, "The whole result object (PROTOCOL.md JSON)."),
    "Estimate_m": (_D, "The piston position it found, m (PROTOCOL.md y, 0 at mid-stroke)."),
    "EstimateUncertainty_m": (_D, "Half-width of the estimate's 95 % interval, m."),
    "Calibrated": (_B, "A calibration was in force for it."),
    "CalibrationVersion": (_I, "The calibration's version, when one was in force."),
    "Residual_m": (_D, "Absolute sensor: its value minus the estimate, m (self-check)."),
    "EncoderOffset_m": (_D, "Incremental encoder, last successful homing: y = value + offset, m."),
    "EncoderOffsetUncertainty_m": (_D, "Half-width of the offset's 95 % interval, m."),
    "EncoderResolution_m": (_D, "The encoder's declared resolution, m per count."),
    "EncoderOffsetCounts": (_I, "The offset in counts: y in counts = encoder counts + this."),
    "HomeOffsetCounts": (
        _I,
        "CiA 402 home offset (0x607C) for homing method 37 with the piston where the homing "
        "found it: the drive then reports y in counts (docs/integration.md).",
    ),
    "OffsetCheckId": (_S, "The homing the offset comes from."),
}
"""ParameterSet variables: name → (type, description)."""

Values = dict[str, Any]
"""Variable name → value; None means "no value" (BadNoData)."""


# --------------------------------------------------------------- values
def parse_time(iso: str | None) -> datetime | None:
    """A result's UTC ISO 8601 time as an aware datetime (None if empty or not one)."""
    if not iso:
        return None
    try:
        return datetime.fromisoformat(iso.replace("Z", "+00:00")).astimezone(UTC)
    except ValueError:
        return None


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    f = float(v)
    return f if math.isfinite(f) else None


def health_values(h: Health) -> Values:
    """DeviceHealth (the DI value of the name; an unknown name counts as FAILURE) and why."""
    return {"DeviceHealth": DEVICE_HEALTH.get(h.status, DEVICE_HEALTH["FAILURE"]),
            "HealthReason": h.reason}  # fmt: skip


def view_values(v: ActuatorView) -> Values:
    """What only the actuator view tells (no event carries it)."""
    return {"Present": v.present, "SensorKind": v.sensor_kind}


def state_values(check: CheckView | None) -> Values:
    """Queue state of the actuator's check in progress (None or finished: idle)."""
    if check is None or check.state == "finished":
        return {"CheckState": "idle", "QueuePosition": None, "ActiveCheckId": None}
    pos = check.position if check.state == "queued" else None
    return {"CheckState": check.state, "QueuePosition": pos, "ActiveCheckId": check.check_id}


def result_values(r: CheckResult | None) -> Values:
    """The last result's variables (all None without one)."""
    if r is None:
        return dict.fromkeys(
            ("LastCheckKind", "LastOutcome", "LastReason", "LastCheckTime", "LastResult",
             "Estimate_m", "EstimateUncertainty_m", "Calibrated", "CalibrationVersion",
             "Residual_m", "LastCheckId")
        )  # fmt: skip
    return {
        "LastCheckKind": r.kind,
        "LastOutcome": r.outcome.value,
        "LastReason": r.reason,
        "LastCheckTime": parse_time(r.ended_at),
        "LastResult": json.dumps(r.to_json(), allow_nan=False, sort_keys=True),
        "Estimate_m": r.y_hat_m,
        "EstimateUncertainty_m": r.uncertainty_m,
        "Calibrated": r.calibrated,
        "CalibrationVersion": r.calibration_version,
        "Residual_m": r.residual_m,
        "LastCheckId": r.check_id,  # last: who sees the new id sees the rest of the result
    }


def offset_values(r: CheckResult | None) -> Values | None:
    """The hand-off of a successful homing; None if ``r`` is not one (keep the previous)."""
    if r is None or r.kind != "homing" or r.offset_m is None or r.outcome.value != "ok":
        return None
    return {
        "EncoderOffset_m": r.offset_m,
        "EncoderOffsetUncertainty_m": r.uncertainty_m,
        "EncoderResolution_m": r.resolution_m,
        "EncoderOffsetCounts": r.offset_counts,
        "HomeOffsetCounts": r.home_offset_counts,
        "OffsetCheckId": r.check_id,
    }


def leak_values(r: CheckResult | None) -> dict[str, float | None]:
    """The ``leak_*`` numbers a result carries (fields of its type, or of its JSON)."""
    if r is None:
        return {}
    out: dict[str, float | None] = {}
    for f in dataclasses.fields(r):
        if f.name.startswith("leak_"):
            out[f.name] = _num(getattr(r, f.name))
    for k, v in r.to_json().items():
        if k.startswith("leak_") and k not in out:
            out[k] = _num(v)
    return out


# --------------------------------------------------------------- nodes
def _datatype(vtype: ua.VariantType) -> ua.NodeId:
    """The built-in DataType of a scalar variant type (their numbers are the same)."""
    return ua.NodeId(vtype.value)


@dataclass
class ActuatorNode:
    """One actuator's nodes, and what was last written to them."""

    aid: str
    obj: Node
    variables: dict[str, Node]
    leaks: Node
    method_set: Node
    leak_variables: dict[str, Node] = field(default_factory=dict)
    written: dict[str, tuple[Any, bool]] = field(default_factory=dict)
    touched: dict[str, float] = field(default_factory=dict)
    """Group (health, state, result, offset) → monotonic time an event last wrote it."""
    offset_known: bool = False


class AddressSpace:
    """Builds the actuator objects and writes their values (module docstring)."""

    def __init__(
        self,
        server: Server,
        idx: int,
        start_check: Callable[[ua.NodeId, ua.Variant], list[ua.Variant] | ua.StatusCode],
    ) -> None:
        self.server = server
        self.idx = idx
        self._start_check = start_check
        self.actuators: dict[str, ActuatorNode] = {}
        self.method_sets: dict[ua.NodeId, str] = {}
        self._folder: Node | None = None
        self._health_type: ua.NodeId | None = None

    def _id(self, s: str) -> ua.NodeId:
        return ua.NodeId(s, self.idx)

    async def build(self) -> None:
        """The DeviceHealthEnumeration data type and the Actuators folder."""
        names = sorted(DEVICE_HEALTH, key=DEVICE_HEALTH.__getitem__)
        dtype = await new_enum(self.server, self.idx, "DeviceHealthEnumeration", list(names))
        await dtype.add_property(  # the standard property, for clients that read enums by it
            self._id("DeviceHealthEnumeration.EnumStrings"), ua.QualifiedName("EnumStrings", 0),
            [ua.LocalizedText(n) for n in names], varianttype=ua.VariantType.LocalizedText,
        )  # fmt: skip
        self._health_type = dtype.nodeid
        self._folder = await self.server.nodes.objects.add_folder(
            self._id("Actuators"), ua.QualifiedName("Actuators", self.idx)
        )
        await self._describe(self._folder, "Every actuator the standstill service has seen.")

    async def _describe(self, node: Node, text: str) -> None:
        await node.write_attribute(
            ua.AttributeIds.Description, ua.DataValue(ua.Variant(ua.LocalizedText(text)))
        )

    async def ensure(self, aid: str) -> ActuatorNode:
        """The actuator's nodes, made on first sight (every value BadNoData until written)."""
        got = self.actuators.get(aid)
        if got is not None:
            return got
        assert self._folder is not None and self._health_type is not None, "build() first"

        def q(name: str) -> Any:
            return ua.QualifiedName(name, self.idx)

        obj = await self._folder.add_object(self._id(aid), q(aid))
        await self._describe(obj, f"Pneumatic actuator {aid} (standstill diagnostics).")
        variables: dict[str, Node] = {}
        health = await obj.add_variable(
            self._id(f"{aid}.DeviceHealth"), q("DeviceHealth"),
            ua.Variant(0, ua.VariantType.Int32), datatype=self._health_type,
        )  # fmt: skip
        await self._describe(health, "DI DeviceHealthEnumeration, one to one with NAMUR NE 107.")
        variables["DeviceHealth"] = health
        params = await obj.add_object(self._id(f"{aid}.ParameterSet"), q("ParameterSet"))
        for name, (vtype, text) in PARAMETERS.items():
            v = await params.add_variable(
                self._id(f"{aid}.ParameterSet.{name}"), q(name), ua.Variant(),
                datatype=_datatype(vtype),
            )  # fmt: skip
            await self._describe(v, text)
            variables[name] = v
        leaks = await params.add_object(self._id(f"{aid}.ParameterSet.Leaks"), q("Leaks"))
        await self._describe(leaks, "Leak flows of the last check: one variable per leak_* field.")
        methods = await obj.add_object(self._id(f"{aid}.MethodSet"), q("MethodSet"))
        kind = ua.Argument(
            Name="Kind", DataType=ua.NodeId(ua.ObjectIds.String), ValueRank=-1,
            Description=ua.LocalizedText("homing or self_check"),
        )  # fmt: skip
        outs = [
            ua.Argument(Name="CheckId", DataType=ua.NodeId(ua.ObjectIds.String), ValueRank=-1),
            ua.Argument(Name="State", DataType=ua.NodeId(ua.ObjectIds.String), ValueRank=-1,
                        Description=ua.LocalizedText("queued or running")),
            ua.Argument(Name="QueuePosition", DataType=ua.NodeId(ua.ObjectIds.Int32),
                        ValueRank=-1, Description=ua.LocalizedText("0 is next; -1: running")),
        ]  # fmt: skip
        m = await methods.add_method(
            self._id(f"{aid}.MethodSet.StartCheck"), q("StartCheck"), self._start_check,
            [kind], outs,
        )  # fmt: skip
        await self._describe(m, "Start a homing or a self-check (needs an authenticated user).")
        node = ActuatorNode(aid, obj, variables, leaks, methods)
        self.method_sets[methods.nodeid] = aid
        self.actuators[aid] = node
        for name in variables:
            await self._write(node, name, variables[name], None, None)
        return node

    async def write(
        self, node: ActuatorNode, values: Mapping[str, Any], source: datetime | None = None
    ) -> None:
        """Write what changed (a value None is BadNoData)."""
        for name, value in values.items():
            var = node.variables.get(name)
            if var is not None:
                await self._write(node, name, var, value, source)

    async def write_leaks(
        self, node: ActuatorNode, leaks: Mapping[str, float | None], source: datetime | None
    ) -> None:
        """Leak variables: made on first sight; one a result no longer carries is BadNoData."""
        for name in leaks:
            if name not in node.leak_variables:
                v = await node.leaks.add_variable(
                    self._id(f"{node.aid}.ParameterSet.Leaks.{name}"),
                    ua.QualifiedName(name, self.idx), ua.Variant(), datatype=_datatype(_D),
                )  # fmt: skip
                await self._describe(v, f"The result's {name} (its unit is in its name).")
                node.leak_variables[name] = v
        for name, var in node.leak_variables.items():
            await self._write(node, f"Leaks.{name}", var, leaks.get(name), source)

    async def _write(
        self, node: ActuatorNode, key: str, var: Node, value: Any, source: datetime | None
    ) -> None:
        good = value is not None
        if node.written.get(key) == (value, good):
            return
        node.written[key] = (value, good)
        vtype = _I if key == "DeviceHealth" else PARAMETERS.get(key, (_D, ""))[0]
        now = datetime.now(UTC)
        dv = ua.DataValue(
            Value=ua.Variant(value, vtype) if good else ua.Variant(),
            StatusCode=ua.StatusCode(ua.StatusCodes.Good if good else ua.StatusCodes.BadNoData),
            SourceTimestamp=source or now,
            ServerTimestamp=now,
        )
        await self.server.write_attribute_value(var.nodeid, dv)
