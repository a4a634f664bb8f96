"""Settings of the networked service (``standstill serve --settings FILE.toml``).

Everything has a default; a TOML file changes what it names and nothing else.
Unknown keys are errors (a typo must not silently leave a default in force).

.. code-block:: toml

    instance = "diag-1"             # liveliness token diag/service/<instance>
    switch_interval_s = 2e-4        # sys.setswitchinterval while serving (0: leave it)

    [keys]
    plant = "plant"                 # PROTOCOL.md prefixes
    diag = "diag"

    [actuators]
    serve = ["*"]                   # actuator ids to serve: "*", ids, or chunks with "$*"
    describe_timeout_s = 5.0
    [actuators.overrides."*"]       # merged into every actuator description
    cylinder = { static_friction_min_n = 100.0 }
    [actuators.overrides.press-7]   # and into this actuator's (after "*")
    sample_rate_hz = 1000

    [check]
    preset = "project"              # service.core.presets: paper | tuned | project
    form = "eq58"                   # observer form of the paper/tuned presets
    window_timeout_s = 5.0          # RunSettings
    silence_timeout_s = 0.25
    window_duration_s = 20.0
    [check.config]                  # CheckConfig fields (nested tables for gains, guards, ...)
    max_excite_s = 8.0
    [check.config.guards]
    timeout_s = 15.0

    [health]
    interval_s = 10.0               # republish at least this often
    maintenance_after_aborts = 3    # consecutive aborted checks that drove the valves

    [live]
    rate_hz = 50.0
"""

from __future__ import annotations

import dataclasses
import os
import re
import socket
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, cast

from service.core.check import CheckConfig
from service.core.presets import preset
from service.runner import RunSettings

from .protocol.keys import DiagKeys, PlantKeys, validate_aid, validate_selector

__all__ = [
    "ServiceSettings",
    "load_settings",
    "settings_from_mapping",
    "replace_nested",
    "deep_merge",
    "default_instance",
]


def default_instance() -> str:
    """``<hostname>-<pid>``, reduced to the actuator-id alphabet."""
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


def deep_merge(base: Mapping[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``changes`` merged in, tables recursively, other values replaced.

    Parameters
    ----------
    base, changes : mapping
        JSON-like objects.

    Returns
    -------
    dict
        A new object; neither argument is modified.
    """
    out = dict(base)
    for k, v in changes.items():
        cur = out.get(k)
        if isinstance(cur, Mapping) and isinstance(v, Mapping):
            out[k] = deep_merge(cur, v)
        else:
            out[k] = v
    return out


def replace_nested(obj: Any, changes: Mapping[str, Any], where: str = "check.config") -> Any:
    """A copy of the dataclass ``obj`` with ``changes`` applied, nested tables recursively.

    Parameters
    ----------
    obj : dataclass instance
        E.g. a :class:`~service.core.check.CheckConfig`.
    changes : mapping
        Field names to new values; a mapping for a dataclass field changes its fields.
    where : str
        Name of ``obj`` in error messages.

    Returns
    -------
    dataclass instance

    Raises
    ------
    ValueError
        An unknown field, or a value of the wrong type.
    """
    if not dataclasses.is_dataclass(obj) or isinstance(obj, type):
        raise ValueError(f"{where} is not a settings table")
    names = {f.name for f in dataclasses.fields(obj)}
    kw: dict[str, Any] = {}
    for k, v in changes.items():
        if k not in names:
            raise ValueError(f"{where}.{k}: unknown setting (known: {', '.join(sorted(names))})")
        cur = getattr(obj, k)
        if dataclasses.is_dataclass(cur) and not isinstance(cur, type):
            if not isinstance(v, Mapping):
                raise ValueError(f"{where}.{k} must be a table")
            kw[k] = replace_nested(cur, v, f"{where}.{k}")
        elif isinstance(cur, bool) or isinstance(v, bool):
            if not (isinstance(cur, bool) and isinstance(v, bool)):
                raise ValueError(f"{where}.{k} must be {type(cur).__name__}, got {v!r}")
            kw[k] = v
        elif isinstance(cur, float) and isinstance(v, int):
            kw[k] = float(v)
        elif cur is not None and not isinstance(v, type(cur)):
            raise ValueError(f"{where}.{k} must be {type(cur).__name__}, got {v!r}")
        else:
            kw[k] = v
    try:
        return dataclasses.replace(obj, **kw)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class ServiceSettings:
    """What the networked service does (module docstring for the TOML form).

    Parameters
    ----------
    instance : str
        Service instance id (liveliness token ``<diag>/service/<instance>``).
    plant_prefix, diag_prefix : str
        PROTOCOL.md prefixes.
    serve : tuple of str
        Actuator selectors (one key chunk each: ``*``, an id, or ``press-$*``).
    describe_timeout_s : float, s
        Timeout of ``plant/<aid>/info`` queries.
    description_overrides : mapping
        ``"*"`` and/or actuator ids to partial descriptions merged into the
        fetched ones (``"*"`` first).
    preset, form : str
        The check configuration: :func:`service.core.presets.preset` ``(preset, form)``;
        ``project`` by default, the ``standstill check`` default too (the paper
        observer of ``tuned`` is the more sensitive of the two to the timing
        hiccups of a networked loop on a loaded host).
    check_overrides : mapping
        :class:`~service.core.check.CheckConfig` fields changed from the preset.
    run : RunSettings
        Window and silence timeouts, window length asked for.
    health_interval_s : float, s
        Health is republished at least this often.
    maintenance_after_aborts : int
        After this many consecutive aborted checks that drove the valves, the
        health becomes MAINTENANCE_REQUIRED.
    live_rate_hz : float, Hz
        Rate of ``diag/<aid>/live`` (at most 50 Hz).
    queue_limit : int
        Per-check event queue bound.
    switch_interval_s : float or None, s
        ``sys.setswitchinterval`` while the service runs (None leaves it). The
        service owns its process: its check threads compute while Zenoh's
        callback threads wait for the GIL to queue the next sample; CPython's
        default 5 ms would let a sample wait up to that long.
    """

    instance: str = field(default_factory=default_instance)
    plant_prefix: str = "plant"
    diag_prefix: str = "diag"
    serve: tuple[str, ...] = ("*",)
    describe_timeout_s: float = 5.0
    description_overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    preset: str = "project"
    form: Literal["eq50", "eq58"] = "eq58"
    check_overrides: Mapping[str, Any] = field(default_factory=dict)
    run: RunSettings = field(default_factory=RunSettings)
    health_interval_s: float = 10.0
    maintenance_after_aborts: int = 3
    live_rate_hz: float = 50.0
    queue_limit: int = 8192
    switch_interval_s: float | None = 2e-4

    def __post_init__(self) -> None:
        validate_aid(self.instance)
        PlantKeys(self.plant_prefix)
        DiagKeys(self.diag_prefix)
        if not self.serve:
            raise ValueError("actuators.serve must name at least one selector")
        for sel in self.serve:
            validate_selector(sel)
        for aid in self.description_overrides:
            if aid != "*":
                validate_aid(aid)
        if self.form not in ("eq50", "eq58"):
            raise ValueError(f"check.form must be 'eq50' or 'eq58', got {self.form!r}")
        if not (0.0 < self.live_rate_hz <= 50.0):
            raise ValueError("live.rate_hz must lie in (0, 50]")
        if not (0.0 < self.health_interval_s <= 10.0):
            raise ValueError("health.interval_s must lie in (0, 10] (PROTOCOL.md)")
        if self.describe_timeout_s <= 0.0:
            raise ValueError("actuators.describe_timeout_s must be > 0")
        if self.maintenance_after_aborts < 1:
            raise ValueError("health.maintenance_after_aborts must be >= 1")
        if self.queue_limit < 16:
            raise ValueError("queue_limit must be >= 16")
        if self.switch_interval_s is not None and not (0.0 < self.switch_interval_s <= 0.1):
            raise ValueError("switch_interval_s must lie in (0, 0.1] s")
        self.check_config()  # fail early on a bad preset or override

    @property
    def plant_keys(self) -> PlantKeys:
        """Key builder of the plant side."""
        return PlantKeys(self.plant_prefix)

    @property
    def diag_keys(self) -> DiagKeys:
        """Key builder of the service side."""
        return DiagKeys(self.diag_prefix)

    def check_config(self) -> CheckConfig:
        """The check configuration: the preset with :attr:`check_overrides` applied."""
        base = preset(self.preset, self.form)
        out = replace_nested(base, self.check_overrides) if self.check_overrides else base
        return cast(CheckConfig, out)

    def description_for(self, aid: str, description: Mapping[str, Any]) -> dict[str, Any]:
        """``description`` with the ``"*"`` and then the ``aid`` overrides merged in."""
        out = dict(description)
        for key in ("*", aid):
            if key in self.description_overrides:
                out = deep_merge(out, self.description_overrides[key])
        return out


def _table(d: Mapping[str, Any], key: str, where: str) -> Mapping[str, Any]:
    v = d.get(key, {})
    if not isinstance(v, Mapping):
        raise ValueError(f"{where}{key} must be a table")
    return v


def _only(d: Mapping[str, Any], allowed: set[str], where: str) -> None:
    extra = set(d) - allowed
    if extra:
        raise ValueError(f"unknown setting(s) {', '.join(sorted(where + k for k in extra))}")


def settings_from_mapping(d: Mapping[str, Any]) -> ServiceSettings:
    """:class:`ServiceSettings` from a parsed TOML document (module docstring).

    Parameters
    ----------
    d : mapping
        The document.

    Returns
    -------
    ServiceSettings

    Raises
    ------
    ValueError
        Unknown keys or invalid values.
    """
    _only(
        d,
        {
            "instance",
            "keys",
            "actuators",
            "check",
            "health",
            "live",
            "queue_limit",
            "switch_interval_s",
        },
        "",
    )
    kw: dict[str, Any] = {}
    if "switch_interval_s" in d:
        v = d["switch_interval_s"]
        kw["switch_interval_s"] = None if v in (0, False) else float(v)
    if "instance" in d:
        kw["instance"] = d["instance"]
    if "queue_limit" in d:
        kw["queue_limit"] = d["queue_limit"]
    keys = _table(d, "keys", "")
    _only(keys, {"plant", "diag"}, "keys.")
    if "plant" in keys:
        kw["plant_prefix"] = keys["plant"]
    if "diag" in keys:
        kw["diag_prefix"] = keys["diag"]
    act = _table(d, "actuators", "")
    _only(act, {"serve", "describe_timeout_s", "overrides"}, "actuators.")
    if "serve" in act:
        serve = act["serve"]
        kw["serve"] = (serve,) if isinstance(serve, str) else tuple(serve)
    if "describe_timeout_s" in act:
        kw["describe_timeout_s"] = float(act["describe_timeout_s"])
    if "overrides" in act:
        ov = _table(act, "overrides", "actuators.")
        for k, v in ov.items():
            if not isinstance(v, Mapping):
                raise ValueError(f"actuators.overrides.{k} must be a table")
        kw["description_overrides"] = {k: dict(v) for k, v in ov.items()}
    chk = _table(d, "check", "")
    run_fields = {f.name for f in dataclasses.fields(RunSettings)}
    _only(chk, {"preset", "form", "config"} | run_fields, "check.")
    for k in ("preset", "form"):
        if k in chk:
            kw[k] = chk[k]
    run_kw = {k: float(v) for k, v in chk.items() if k in run_fields}
    if run_kw:
        kw["run"] = RunSettings(**run_kw)
    if "config" in chk:
        kw["check_overrides"] = dict(_table(chk, "config", "check."))
    health = _table(d, "health", "")
    _only(health, {"interval_s", "maintenance_after_aborts"}, "health.")
    if "interval_s" in health:
        kw["health_interval_s"] = float(health["interval_s"])
    if "maintenance_after_aborts" in health:
        kw["maintenance_after_aborts"] = int(health["maintenance_after_aborts"])
    live = _table(d, "live", "")
    _only(live, {"rate_hz"}, "live.")
    if "rate_hz" in live:
        kw["live_rate_hz"] = float(live["rate_hz"])
    return ServiceSettings(**kw)


def load_settings(path: str | Path | None) -> ServiceSettings:
    """Read a settings TOML file (defaults if ``path`` is None).

    Parameters
    ----------
    path : str or Path, optional
        The file.

    Returns
    -------
    ServiceSettings
    """
    if path is None:
        return ServiceSettings()
    with open(path, "rb") as f:
        return settings_from_mapping(tomllib.load(f))
