"""Service settings: environment (``STANDSTILL_*``), an optional TOML file, defaults.

Nothing is read at import: build a :class:`StandstillSettings` where the
process starts (``StandstillSettings()`` or :meth:`StandstillSettings.load`)
and hand it to the factories. Environment variables override the TOML file,
which overrides the defaults. Lists take JSON (``STANDSTILL_SCHEDULES='[...]'``)
or, for tokens, a comma-separated string (``STANDSTILL_TOKENS=a,b``).

Example TOML::

    host = "0.0.0.0"
    port = 8080
    token_file = "/etc/standstill/tokens"
    db_path = "/var/lib/standstill/checks.sqlite3"
    retention_days = 365

    [[schedules]]
    match = "plant/**"
    kind = "self_check"
    every_h = 8
    jitter_s = 600

    [[schedules]]
    match = "**"
    kind = "homing"
    on_appear = true
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator, model_validator
from pydantic_settings import (
    BaseSettings,
    NoDecode,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

from .scheduler import Backoff, ScheduleRule
from .store import Retention

__all__ = ["ScheduleRuleSettings", "StandstillSettings"]


class ScheduleRuleSettings(BaseModel):
    """One schedule rule as configured (see :class:`service.scheduler.ScheduleRule`)."""

    model_config = ConfigDict(extra="forbid")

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
        self.to_rule()  # raises ValueError with the reason
        return self

    def to_rule(self) -> ScheduleRule:
        """The scheduler's rule."""
        return ScheduleRule(
            match=self.match,
            kind=self.kind,
            every_s=self.every_h * 3600.0 if self.every_h is not None else None,
            cron=self.cron,
            on_appear=self.on_appear,
            jitter_s=self.jitter_s,
            name=self.name,
        )


def _split_list(value: Any) -> Any:
    """Comma-separated or JSON list text → list; anything else unchanged."""
    if isinstance(value, str):
        text = value.strip()
        if text.startswith("["):
            return json.loads(text)
        return [t.strip() for t in text.split(",") if t.strip()]
    return value


class StandstillSettings(BaseSettings):
    """Everything the service process reads from its configuration."""

    model_config = SettingsConfigDict(
        env_prefix="STANDSTILL_", env_nested_delimiter="__", extra="ignore"
    )

    host: str = Field(default="127.0.0.1", description="Listen address of the HTTP server.")
    port: int = Field(default=8080, ge=0, le=65535, description="Listen port (0: any free port).")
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
    read_auth: bool = Field(default=False, description="Require a token for reads too.")
    db_path: Path = Field(default=Path("standstill.sqlite3"), description="SQLite check history.")
    retention_days: float | None = Field(
        default=365.0, gt=0, description="Drop checks older than this."
    )
    retention_max_checks: int | None = Field(
        default=10_000, ge=1, description="Keep at most this many checks per actuator."
    )
    trace_max_points: int = Field(
        default=2000, ge=10, description="Rows kept of each stored trace."
    )
    schedules: list[ScheduleRuleSettings] = Field(default_factory=list)
    schedule_seed: int = Field(
        default=0, description="Seeds the schedule's phases and retry spreads."
    )
    schedule_tick_s: float = Field(
        default=1.0, gt=0, description="How often the schedule is polled."
    )
    retry_base_s: float = Field(default=60.0, gt=0, description="First retry delay of a due check.")
    retry_max_s: float = Field(default=3600.0, gt=0, description="Longest retry delay.")
    max_scheduled_in_flight: int | None = Field(
        default=4, ge=1, description="At most this many scheduled checks at once."
    )
    plant_prefix: str = Field(
        default="plant", description="Plant key prefix for schedule patterns."
    )
    live_rate_hz: float = Field(
        default=20.0, gt=0, le=50, description="Live stream: batches per second sent to a browser."
    )
    web_dir: Path | None = Field(
        default=None, description="Dashboard files (default: the bundled ones)."
    )

    @field_validator("tokens", "read_tokens", mode="before")
    @classmethod
    def _tokens_list(cls, value: Any) -> Any:
        return _split_list(value)

    @model_validator(mode="after")
    def _retry_order(self) -> StandstillSettings:
        if self.retry_max_s < self.retry_base_s:
            raise ValueError("retry_max_s must be at least retry_base_s")
        return self

    # --------------------------------------------------------------- derived
    def retention(self) -> Retention:
        """The store's retention policy."""
        return Retention(
            max_age_s=self.retention_days * 86400.0 if self.retention_days is not None else None,
            max_rows_per_actuator=self.retention_max_checks,
        )

    def schedule_rules(self) -> list[ScheduleRule]:
        """The scheduler's rules, in order."""
        return [r.to_rule() for r in self.schedules]

    def backoff(self) -> Backoff:
        """The scheduler's retry policy."""
        return Backoff(base_s=self.retry_base_s, max_s=self.retry_max_s)

    @classmethod
    def load(cls, config_file: Path | str | None = None, **values: Any) -> StandstillSettings:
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
        return cls.model_validate(
            {name: getattr(loaded, name) for name in cls.model_fields},
        )
