"""The one settings model of a standstill service: sections, a TOML file, ``STANDSTILL_*``.

Everything has a default; ``standstill serve --settings FILE.toml`` changes
what the file names and nothing else; an unknown key is an error (a typo must
not silently leave a default in force). Environment variables override the
file: ``STANDSTILL_<SECTION>__<FIELD>``, e.g. ``STANDSTILL_HTTP__PORT=8081``;
lists take JSON, tokens also a comma-separated string. Precedence:
keyword arguments > environment > file > defaults.

.. code-block:: toml

    instance = "diag-1"               # liveliness token diag/service/<instance>

    [keys]
    plant = "plant"                   # PROTOCOL.md prefixes
    diag = "diag"

    [actuators]
    serve = ["*"]                     # "*", ids, or chunks with "$*"
    [actuators.overrides."*"]         # merged into every description
    cylinder = { static_friction_min_n = 100.0 }

    [check]
    preset = "project"                # paper | tuned | project | ekf
    [check.config.guards]             # CheckConfig fields
    timeout_s = 15.0

    [engine]
    max_active = 24                   # checks at once; more wait in the queue

    [http]
    port = 8080
    token_file = "/etc/standstill/tokens"   # mode 0600 (or 0640 with the service's group)
    anonymous_read = false            # true: reads without a token (a kiosk dashboard)

    [store]
    path = "/var/lib/standstill/standstill.sqlite3"

    [[schedule.rules]]
    match = "**"
    kind = "homing"
    on_appear = true

    [fleet]                           # several instances on one plant
    pin = ["line1-$*"]                # actuators this instance drives while it lives

    [opcua]                           # in the REST process; off by default
    enabled = true
    endpoint = "opc.tcp://10.0.0.5:4840/standstill/"
    certificate = "/etc/standstill/pki/opcua/server-diag-1.pem"
    private_key = "/etc/standstill/pki/opcua/server-diag-1-key.pem"
    trust = ["/etc/standstill/pki/opcua/ca.pem"]

Every field is documented here once (``standstill settings`` prints them all).
"""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import os
import re
import socket
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal, cast
from urllib.parse import urlparse

from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from .core.check import CheckConfig
from .core.presets import preset as check_preset
from .engine.scheduler import ScheduleRule
from .protocol.keys import DiagKeys, PlantKeys, validate_aid, validate_prefix, validate_selector

__all__ = [
    "Settings",
    "KeysSettings",
    "ActuatorsSettings",
    "CheckSettings",
    "EngineSettings",
    "HealthSettings",
    "HttpSettings",
    "StoreSettings",
    "ScheduleRuleSettings",
    "ScheduleSettings",
    "ZenohSettings",
    "FleetSettings",
    "OpcUaSettings",
    "is_loopback_host",
    "default_instance",
    "deep_merge",
    "replace_nested",
]


def default_instance() -> str:
    """``<hostname>-<pid>``, reduced to the actuator-id alphabet."""
    host = re.sub(r"[^A-Za-z0-9_-]", "-", socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


def deep_merge(base: Mapping[str, Any], changes: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``changes`` merged in, tables recursively, other values replaced."""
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


def _split_list(value: Any) -> Any:
    """Comma-separated or JSON list text → list; anything else unchanged."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            return json.loads(text)
        return [t.strip() for t in text.split(",") if t.strip()]
    return value


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class KeysSettings(_Section):
    """PROTOCOL.md key prefixes."""

    plant: str = Field(default="plant", description="Plant key prefix (`plant/<aid>/...`).")
    diag: str = Field(default="diag", description="Service key prefix (`diag/<aid>/...`).")

    @field_validator("plant", "diag")
    @classmethod
    def _prefix(cls, v: str) -> str:
        return validate_prefix(v)


class ActuatorsSettings(_Section):
    """Which actuators this instance serves, and corrections to their descriptions."""

    serve: list[str] = Field(
        default_factory=lambda: ["*"],
        description="Actuator selectors, one key chunk each: `*`, an id, or `press-$*`.",
    )
    describe_timeout_s: float = Field(
        default=5.0, gt=0, description="Timeout of `plant/<aid>/info` queries, s."
    )
    overrides: dict[str, dict[str, Any]] = Field(
        default_factory=dict,
        description='Partial descriptions merged into the fetched ones: `"*"` first, '
        "then the actuator's own id.",
    )

    @field_validator("serve", mode="before")
    @classmethod
    def _serve_list(cls, v: Any) -> Any:
        return [v] if isinstance(v, str) else v

    @field_validator("serve")
    @classmethod
    def _selectors(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("serve must name at least one selector")
        for sel in v:
            validate_selector(sel)
        return v

    @field_validator("overrides")
    @classmethod
    def _override_ids(cls, v: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
        for aid in v:
            if aid != "*":
                validate_aid(aid)
        return v

    def description_for(self, aid: str, description: Mapping[str, Any]) -> dict[str, Any]:
        """``description`` with the ``"*"`` and then the ``aid`` overrides merged in."""
        out = dict(description)
        for key in ("*", aid):
            if key in self.overrides:
                out = deep_merge(out, self.overrides[key])
        return out


class CheckSettings(_Section):
    """How checks run: the estimator preset, its overrides, the window timeouts."""

    preset: Literal["paper", "tuned", "project", "ekf"] = Field(
        default="project", description="`service.core.presets`: the check configuration."
    )
    form: Literal["eq50", "eq58"] = Field(
        default="eq58", description="Observer form of the paper and tuned presets."
    )
    window_timeout_s: float = Field(
        default=5.0, gt=0, description="Give up when the window is not granted in this time, s."
    )
    silence_timeout_s: float = Field(
        default=0.25, gt=0, description="Abort (stale) after this long without samples, s."
    )
    window_duration_s: float = Field(default=20.0, gt=0, description="Window length asked, s.")
    config: dict[str, Any] = Field(
        default_factory=dict, description="`CheckConfig` fields changed from the preset."
    )

    @model_validator(mode="after")
    def _valid_config(self) -> CheckSettings:
        self.check_config()  # fail early on a bad override
        return self

    def check_config(self) -> CheckConfig:
        """The preset with ``config`` applied."""
        base = check_preset(self.preset, self.form)
        return cast(CheckConfig, replace_nested(base, self.config) if self.config else base)


ZENOH_RUNTIME_ONE_WORKER = (
    "(app: (worker_threads: 1), rx: (handover: app), tx: (handover: app), "
    "net: (handover: app), acc: (handover: app))"
)
"""Zenoh's runtime with every task kind handed over to one worker thread (RON)."""


class EngineSettings(_Section):
    """The real-time engine: admission, the loop, Zenoh QoS of the valves."""

    max_active: int = Field(
        default=24, ge=1, le=1000, description="Checks driving valves at once, at most."
    )
    utilisation_limit: float = Field(
        default=0.75,
        gt=0,
        le=1,
        description="Admit a check only while the loop's predicted busy fraction stays below.",
    )
    cost_s_per_sample: float = Field(
        default=5e-5,
        gt=0,
        description="Loop time per pressure sample assumed until measured, s.",
    )
    max_queued: int = Field(
        default=1000, ge=0, description="Checks waiting for room, at most (more are refused)."
    )
    cpu_cores: float | None = Field(
        default=1.0,
        gt=0,
        le=1024,
        description="Cores the whole service process may use, for admission (None: every CPU "
        "it may run on). Raise it only on a host with cores to spare: on a 2-core host with "
        "the simulated plant beside it, two checks at once let force loops fall behind "
        "(docs/performance.md).",
    )
    max_hold_s: float = Field(
        default=0.2,
        gt=0,
        lt=0.5,
        description="A check aborts for overload once the valves held this long without a "
        "live command (below the adapter's 0.5 s silence rule). Raise it for a simulated "
        "plant that lags on a crowded host.",
    )
    ramp_s: float = Field(
        default=0.5,
        ge=0,
        le=10,
        description="Slow start: while checks run, at most one more enters the loop per this "
        "many seconds (its load is measured before the next).",
    )
    live_rate_hz: float = Field(
        default=50.0, gt=0, le=50, description="`diag/<aid>/live` rate per check, Hz."
    )
    express_valves: bool = Field(
        default=True, description="Send each valve command at once (lower latency)."
    )
    zenoh_runtime: str | None = Field(
        default=ZENOH_RUNTIME_ONE_WORKER,
        max_length=1000,
        pattern=r"^\(.*\)$",
        description="`standstill serve` sets Zenoh's `ZENOH_RUNTIME` to this for its own "
        "process unless the environment already names one (None: Zenoh's default, a "
        "thread pool per task kind): every Zenoh task on one worker thread, which costs the "
        "engine less CPU per check on a small host (docs/performance.md).",
    )
    switch_interval_s: float | None = Field(
        default=2e-4,
        gt=0,
        le=0.1,
        description="`sys.setswitchinterval` while serving (None: leave it): the loop waits "
        "at most this long for the GIL.",
    )


class HealthSettings(_Section):
    """Device health (NE 107) policy and publication."""

    interval_s: float = Field(
        default=10.0, gt=0, le=10, description="Republish health at least this often, s."
    )
    maintenance_after_aborts: int = Field(
        default=3,
        ge=1,
        description="After this many checks in a row aborted after driving the valves, "
        "MAINTENANCE_REQUIRED.",
    )


class HttpSettings(_Section):
    """The REST API and the dashboard (a process of their own)."""

    enabled: bool = Field(default=True, description="Run the REST API and dashboard.")
    host: str = Field(default="127.0.0.1", description="Listen address.")
    port: int = Field(default=8080, ge=0, le=65535, description="Listen port (0: any free).")
    tokens: Annotated[list[SecretStr], NoDecode] = Field(
        default_factory=list, description="Bearer tokens allowed to read and to start checks."
    )
    read_tokens: Annotated[list[SecretStr], NoDecode] = Field(
        default_factory=list, description="Bearer tokens allowed to read only."
    )
    token_file: Path | None = Field(
        default=None,
        description="File of tokens, one a line; `read:` before a token makes it read-only; "
        "`#` starts a comment. Re-read when it changes.",
    )
    anonymous_read: bool = Field(
        default=False,
        description="Let anyone read without a token (a kiosk dashboard); off: every read "
        "needs a read or write token. `/healthz`, `/readyz`, the dashboard's page and the "
        "API docs are always open; starting or changing anything always needs a write token.",
    )
    max_body_bytes: int = Field(
        default=65536,
        ge=1024,
        le=16 * 1024 * 1024,
        description="Largest request body accepted; a larger one is refused with 413.",
    )
    sse_batch_hz: float = Field(
        default=20.0, gt=0, le=50, description="Live stream: batches per second to a browser."
    )
    web_dir: Path | None = Field(
        default=None, description="Dashboard files (default: the bundled ones)."
    )

    @field_validator("tokens", "read_tokens", mode="before")
    @classmethod
    def _tokens_list(cls, value: Any) -> Any:
        return _split_list(value)


class StoreSettings(_Section):
    """The check history (SQLite)."""

    path: Path = Field(default=Path("standstill.sqlite3"), description="SQLite file.")
    retention_days: float | None = Field(
        default=365.0, gt=0, description="Drop checks older than this."
    )
    retention_max_checks: int | None = Field(
        default=10_000, ge=1, description="Keep at most this many checks per actuator."
    )
    trace_max_points: int = Field(default=2000, ge=10, description="Rows kept of each trace.")


class ScheduleRuleSettings(_Section):
    """One schedule rule (see :class:`service.engine.scheduler.ScheduleRule`)."""

    match: str = Field(
        default="**", description="Key expression over `plant/<aid>` or over the aid."
    )
    kind: Literal["homing", "self_check"] = "self_check"
    every_h: float | None = Field(default=None, gt=0, description="Run every this many hours.")
    cron: str | None = Field(default=None, description="Or a five-field cron spec (UTC).")
    on_appear: bool = Field(
        default=False, description="Run once whenever a matching actuator appears."
    )
    jitter_s: float = Field(default=300.0, ge=0, description="Spread of the per-actuator phase.")
    name: str = ""

    @model_validator(mode="after")
    def _valid_rule(self) -> ScheduleRuleSettings:
        self.to_rule()  # a rule that can never fire is an error at load, with the reason
        return self

    def to_rule(self) -> ScheduleRule:
        """The scheduler's rule (``ValueError`` with the reason if it is not one)."""
        return ScheduleRule(
            match=self.match,
            kind=self.kind,
            every_s=self.every_h * 3600.0 if self.every_h is not None else None,
            cron=self.cron,
            on_appear=self.on_appear,
            jitter_s=self.jitter_s,
            name=self.name,
        )


class ScheduleSettings(_Section):
    """Scheduled self-checks and homings."""

    rules: list[ScheduleRuleSettings] = Field(default_factory=list)
    seed: int = Field(default=0, description="Seeds the schedule's phases and retry spreads.")
    tick_s: float = Field(default=1.0, gt=0, description="How often the schedule is polled, s.")
    retry_base_s: float = Field(default=60.0, gt=0, description="First retry delay, s.")
    retry_max_s: float = Field(default=3600.0, gt=0, description="Longest retry delay, s.")
    max_in_flight: int | None = Field(
        default=4, ge=1, description="At most this many scheduled checks at once."
    )

    @model_validator(mode="after")
    def _retry_order(self) -> ScheduleSettings:
        if self.retry_max_s < self.retry_base_s:
            raise ValueError("retry_max_s must be at least retry_base_s")
        return self


class FleetSettings(_Section):
    """Several instances on one plant: who drives what, and the REST fan-out."""

    pin: list[str] = Field(
        default_factory=list,
        description="Actuator selectors pinned to this instance (a line per host): `*`, an "
        "id, or `line1-$*`. While it lives it drives them; rendezvous hashing places the "
        "others (and these, when it is gone).",
    )
    settle_s: float = Field(
        default=1.0,
        ge=0.6,
        le=30.0,
        description="A claimed lease is used only after this long with no other holder, s "
        "(above the routers' token propagation and the adapter's 0.5 s silence rule).",
    )
    timeout_s: float = Field(
        default=1.0,
        gt=0,
        le=30.0,
        description="How long the REST process waits for the other instances' answers, s.",
    )

    @field_validator("pin", mode="before")
    @classmethod
    def _pin_list(cls, v: Any) -> Any:
        return [v] if isinstance(v, str) else v

    @field_validator("pin")
    @classmethod
    def _pins(cls, v: list[str]) -> list[str]:
        for sel in v:
            validate_selector(sel)
        return v


class ZenohSettings(_Section):
    """The Zenoh session (command-line flags override these)."""

    config_file: Path | None = Field(default=None, description="A Zenoh JSON5 config file.")
    mode: Literal["peer", "client", "router"] | None = Field(
        default=None, description="Session mode (the file's, or peer)."
    )
    connect: list[str] | None = Field(default=None, description="Endpoints to connect to.")
    listen: list[str] | None = Field(
        default=None, description="Endpoints to listen on (default: loopback only)."
    )
    multicast_scouting: bool = Field(default=False, description="Multicast scouting.")


def is_loopback_host(host: str | None) -> bool:
    """Is ``host`` (of a URL) a loopback address? Only literal addresses and ``localhost``."""
    if host is None:
        return False
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a name: it may resolve anywhere


class OpcUaSettings(_Section):
    """The OPC UA server beside REST (in `standstill web`): one DI-shaped object per actuator."""

    enabled: bool = Field(default=False, description="Run the OPC UA server.")
    endpoint: str = Field(
        default="opc.tcp://127.0.0.1:4840/standstill/",
        description="Endpoint URL to listen on. The None security policy is offered only on "
        "a loopback host; anywhere else Basic256Sha256 Sign & Encrypt alone.",
    )
    application_uri: str | None = Field(
        default=None,
        description="ApplicationUri (must be the URI SAN of `certificate`; "
        "default `urn:standstill:opcua:<instance>`).",
    )
    namespace_uri: str = Field(
        default="urn:standstill:actuators", description="Namespace of the actuator objects."
    )
    certificate: Path | None = Field(
        default=None,
        description="The server's application instance certificate (PEM `.pem` or DER), from "
        "deploy/pki/make-opcua-certs.sh -S NAME.",
    )
    private_key: Path | None = Field(
        default=None, description="Its private key (PEM `.pem` or DER)."
    )
    trust: list[Path] = Field(
        default_factory=list,
        description="Trusted certificates: CA certificates (or directories of them) that sign "
        "the clients' application and user certificates. Others are refused.",
    )
    crl: list[Path] = Field(
        default_factory=list, description="Certificate revocation lists (files or directories)."
    )
    users: dict[str, SecretStr] = Field(
        default_factory=dict,
        description="User name → password of the users who may start checks "
        '(environment: JSON, e.g. `{"operator": "..."}`).',
    )
    certificate_users: bool = Field(
        default=True,
        description="An X.509 user identity token whose certificate `trust` vouches for may "
        "start checks (its user name is the certificate's CN).",
    )
    anonymous: bool = Field(
        default=True,
        description="Anonymous sessions may browse, read and subscribe (never start checks).",
    )
    resync_s: float = Field(
        default=5.0,
        gt=0,
        le=3600,
        description="Re-read every actuator from the service this often, s.",
    )

    @model_validator(mode="after")
    def _secure_off_loopback(self) -> OpcUaSettings:
        url = urlparse(self.endpoint)
        if url.scheme != "opc.tcp" or not url.hostname or url.port is None:
            raise ValueError(f"endpoint must be opc.tcp://HOST:PORT/..., got {self.endpoint!r}")
        if (self.certificate is None) != (self.private_key is None):
            raise ValueError("certificate and private_key go together")
        if self.enabled and not is_loopback_host(url.hostname):
            if self.certificate is None or not self.trust:
                raise ValueError(
                    f"an OPC UA endpoint off loopback ({url.hostname}) needs certificate, "
                    "private_key and trust (Basic256Sha256 Sign & Encrypt only; "
                    "deploy/pki/make-opcua-certs.sh)"
                )
        return self


class Settings(BaseSettings):
    """Everything a standstill service reads from its configuration (module docstring)."""

    model_config = SettingsConfigDict(
        env_prefix="STANDSTILL_", env_nested_delimiter="__", extra="forbid", frozen=True
    )

    instance: str = Field(
        default_factory=default_instance,
        description="Instance id (liveliness token `<diag>/service/<instance>`).",
    )
    keys: KeysSettings = Field(default_factory=KeysSettings)
    actuators: ActuatorsSettings = Field(default_factory=ActuatorsSettings)
    check: CheckSettings = Field(default_factory=CheckSettings)
    engine: EngineSettings = Field(default_factory=EngineSettings)
    health: HealthSettings = Field(default_factory=HealthSettings)
    http: HttpSettings = Field(default_factory=HttpSettings)
    store: StoreSettings = Field(default_factory=StoreSettings)
    schedule: ScheduleSettings = Field(default_factory=ScheduleSettings)
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    fleet: FleetSettings = Field(default_factory=FleetSettings)
    opcua: OpcUaSettings = Field(default_factory=OpcUaSettings)

    @field_validator("instance")
    @classmethod
    def _instance(cls, v: str) -> str:
        return validate_aid(v)

    @property
    def plant_keys(self) -> PlantKeys:
        return PlantKeys(self.keys.plant)

    @property
    def diag_keys(self) -> DiagKeys:
        return DiagKeys(self.keys.diag)

    def with_changes(self, **sections: Mapping[str, Any] | Any) -> Settings:
        """A copy with sections changed: ``s.with_changes(http={"port": 0}, instance="x")``."""
        data = self.model_dump()
        for k, v in sections.items():
            if k not in type(self).model_fields:
                raise ValueError(f"unknown setting {k!r}")
            data[k] = deep_merge(data[k], v) if isinstance(v, Mapping) else v
        return type(self).model_validate(data)

    @classmethod
    def load(cls, config_file: Path | str | None = None, **values: Any) -> Settings:
        """Settings from keyword values, the environment, then ``config_file`` (TOML)."""
        if config_file is None:
            return cls(**values)
        path = Path(config_file)
        if not path.is_file():
            raise FileNotFoundError(f"settings file {path} does not exist")

        class _FromToml(cls):  # type: ignore[valid-type,misc]
            model_config = SettingsConfigDict(**{**cls.model_config, "toml_file": path})

            @classmethod
            def settings_customise_sources(
                cls,
                settings_cls: type[BaseSettings],
                init_settings: PydanticBaseSettingsSource,
                env_settings: PydanticBaseSettingsSource,
                dotenv_settings: PydanticBaseSettingsSource,
                file_secret_settings: PydanticBaseSettingsSource,
            ) -> tuple[PydanticBaseSettingsSource, ...]:
                return (
                    init_settings,
                    env_settings,
                    TomlConfigSettingsSource(settings_cls),
                    file_secret_settings,
                )

        loaded = _FromToml(**values)
        return cls.model_validate({name: getattr(loaded, name) for name in cls.model_fields})
