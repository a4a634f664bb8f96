"""The one settings model: sections, defaults, TOML, ``STANDSTILL_<SECTION>__<FIELD>``, refusals."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from service.cli.serve import describe_settings, load_settings
from service.core.presets import preset
from service.engine.history import open_store
from service.engine.service import zenoh_options
from service.protocol.zenoh_config import build_config
from service.settings import Settings, deep_merge, replace_nested

SECTIONS = ("keys", "actuators", "check", "engine", "health", "http", "store", "schedule", "zenoh")


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    import os

    for k in list(os.environ):
        if k.startswith("STANDSTILL_"):
            monkeypatch.delenv(k)


def test_defaults_have_every_section() -> None:
    s = Settings()
    assert set(SECTIONS) <= set(type(s).model_fields)
    assert s.keys.plant == "plant" and s.keys.diag == "diag"
    assert s.plant_keys.tokens() == "plant/*" and s.diag_keys.check("a") == "diag/a/check"
    assert s.actuators.serve == ["*"] and s.check.preset == "project"
    assert s.check.check_config() == preset("project", "eq58")
    assert s.engine.max_active == 24 and s.http.port == 8080 and s.http.host == "127.0.0.1"
    assert s.schedule.rules == [] and not s.zenoh.multicast_scouting
    assert s.http.tokens == [] and s.http.enabled
    # the instance id defaults to the host and pid, in the actuator-id alphabet
    assert s.instance and all(c.isalnum() or c in "_-" for c in s.instance)


def test_sections_from_a_mapping_as_in_a_toml_file() -> None:
    s = Settings.model_validate(
        {
            "instance": "diag-1",
            "keys": {"plant": "cell/plant", "diag": "cell/diag"},
            "actuators": {
                "serve": ["press-$*", "lift-2"],
                "overrides": {
                    "*": {"cylinder": {"static_friction_min_n": 100.0}},
                    "press-7": {"cylinder": {"half_stroke_m": 0.03}},
                },
            },
            "check": {
                "preset": "tuned",
                "window_timeout_s": 2,
                "config": {"max_excite_s": 6, "guards": {"timeout_s": 12.0}},
            },
            "health": {"interval_s": 5, "maintenance_after_aborts": 2},
            "engine": {"live_rate_hz": 25},
        }
    )
    assert s.plant_keys.tokens("x") == "cell/plant/x"
    assert s.actuators.serve == ["press-$*", "lift-2"]
    assert s.diag_keys.service_token("diag-1") == "cell/diag/service/diag-1"
    cfg = s.check.check_config()
    assert cfg.max_excite_s == 6.0 and cfg.guards.timeout_s == 12.0
    assert cfg.gains == preset("tuned", "eq58").gains  # the rest is the preset's
    assert s.check.window_timeout_s == 2.0 and s.check.silence_timeout_s == 0.25
    d = s.actuators.description_for(
        "press-7", {"cylinder": {"half_stroke_m": 0.025, "piston_area_m2": 1.0}}
    )
    assert d["cylinder"] == {
        "half_stroke_m": 0.03,
        "piston_area_m2": 1.0,
        "static_friction_min_n": 100.0,
    }
    other = s.actuators.description_for("lift-2", {"cylinder": {"half_stroke_m": 0.025}})
    assert other["cylinder"] == {"half_stroke_m": 0.025, "static_friction_min_n": 100.0}
    assert s.health.interval_s == 5.0 and s.health.maintenance_after_aborts == 2
    assert s.engine.live_rate_hz == 25.0


@pytest.mark.parametrize(
    "doc",
    [
        {"bogus": 1},
        {"check": {"bogus": 1}},
        {"live": {"rate_hz": 25}},  # a section of the old settings
        {"check": {"config": {"no_such_field": 1}}},
        {"check": {"config": {"guards": {"timeout_s": "long"}}}},
        {"check": {"config": {"guards": 3}}},
        {"check": {"config": {"abort_restore": 1}}},
        {"check": {"preset": "nope"}},
        {"actuators": {"serve": ["a/b"]}},
        {"actuators": {"serve": []}},
        {"actuators": {"overrides": {"bad id": {}}}},
        {"health": {"interval_s": 30}},
        {"keys": {"plant": "pl*nt"}},
        {"engine": {"max_active": 0}},
        {"engine": {"utilisation_limit": 1.5}},
        {"http": {"port": 70000}},
        {"instance": "has space"},
        {"zenoh": {"mode": "server"}},
    ],
)
def test_an_unknown_or_bad_setting_is_an_error(doc: Mapping[str, Any]) -> None:
    with pytest.raises(ValueError):
        Settings.model_validate(doc)


def test_environment_variables_per_section(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STANDSTILL_HTTP__PORT", "9001")
    monkeypatch.setenv("STANDSTILL_HTTP__TOKENS", "a, b")
    monkeypatch.setenv("STANDSTILL_HTTP__READ_TOKENS", '["r"]')
    monkeypatch.setenv("STANDSTILL_ENGINE__MAX_ACTIVE", "3")
    monkeypatch.setenv("STANDSTILL_INSTANCE", "from-env")
    monkeypatch.setenv(
        "STANDSTILL_SCHEDULE__RULES", '[{"match": "press-*", "kind": "self_check", "every_h": 8}]'
    )
    s = Settings()
    assert s.http.port == 9001 and s.http.host == "127.0.0.1"
    assert [t.get_secret_value() for t in s.http.tokens] == ["a", "b"]
    assert [t.get_secret_value() for t in s.http.read_tokens] == ["r"]
    assert "'a'" not in repr(s.http.tokens) and "'a'" not in repr(s)  # secrets are not printed
    assert s.engine.max_active == 3 and s.instance == "from-env"
    assert s.schedule.rules[0].every_h == 8 and s.schedule.rules[0].match == "press-*"
    # keyword arguments win over the environment
    assert Settings(instance="kw").instance == "kw"
    monkeypatch.setenv("STANDSTILL_ENGINE__MAX_ACTIVE", "zero")
    with pytest.raises(ValidationError):
        Settings()


def test_toml_file_under_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    toml = tmp_path / "standstill.toml"
    toml.write_text(
        'instance = "diag-7"\n'
        "[http]\n"
        'host = "0.0.0.0"\nport = 8123\n'
        "[store]\n"
        "retention_days = 30\n"
        "[check.config.guards]\n"
        "timeout_s = 15.0\n"
        "[[schedule.rules]]\n"
        'match = "**"\nkind = "homing"\non_appear = true\n'
    )
    monkeypatch.setenv("STANDSTILL_HTTP__PORT", "9001")
    t = Settings.load(toml)
    assert type(t) is Settings
    assert t.instance == "diag-7" and t.http.host == "0.0.0.0"
    assert t.http.port == 9001  # the environment wins over the file
    assert t.store.retention_days == 30.0
    assert t.check.check_config().guards.timeout_s == 15.0
    assert t.schedule.rules[0].on_appear is True and t.schedule.rules[0].kind == "homing"
    store = open_store(t.with_changes(store={"path": tmp_path / "r.sqlite3"}))
    try:
        assert store.retention.max_age_s == 30 * 86400
    finally:
        store.close()
    assert Settings.load(toml, instance="kw").instance == "kw"  # keywords win over both
    assert Settings.load(None).instance != "diag-7"
    with pytest.raises(FileNotFoundError):
        Settings.load(tmp_path / "missing.toml")
    (tmp_path / "typo.toml").write_text("[http]\nprot = 1\n")
    with pytest.raises(ValidationError):
        Settings.load(tmp_path / "typo.toml")
    with pytest.raises(ValueError, match="http.prot"):
        load_settings(str(tmp_path / "typo.toml"))


def test_with_changes_merges_sections_and_validates() -> None:
    s = Settings(instance="a", http={"tokens": ["w"], "port": 1})
    t = s.with_changes(http={"port": 0}, instance="b", engine={"max_active": 2})
    assert (t.instance, t.http.port, t.engine.max_active) == ("b", 0, 2)
    assert [x.get_secret_value() for x in t.http.tokens] == ["w"]  # merged, not replaced
    assert (s.instance, s.http.port) == ("a", 1)  # frozen: the original is unchanged
    with pytest.raises(ValueError, match="unknown setting"):
        s.with_changes(nothing={"x": 1})
    with pytest.raises(ValidationError):
        s.with_changes(http={"prot": 1})
    with pytest.raises(ValidationError):
        s.http.port = 2  # type: ignore[misc]


def test_zenoh_section_to_session_options() -> None:
    s = Settings(zenoh={"mode": "client", "connect": ["tcp/127.0.0.1:7447"]})
    o = zenoh_options(s)
    assert o.mode == "client" and list(o.connect or []) == ["tcp/127.0.0.1:7447"]
    assert o.listen is None and o.config_file is None
    # multicast scouting follows the setting explicitly, off unless asked for
    assert o.multicast_scouting is False
    assert zenoh_options(Settings(zenoh={"multicast_scouting": True})).multicast_scouting is True
    conf = build_config(o)
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("mode")) == "client"


def test_deep_merge_and_replace_nested_leave_their_arguments_alone() -> None:
    a = {"x": {"y": 1, "z": 2}}
    b = {"x": {"y": 3}, "w": 4}
    assert deep_merge(a, b) == {"x": {"y": 3, "z": 2}, "w": 4}
    assert a == {"x": {"y": 1, "z": 2}} and b == {"x": {"y": 3}, "w": 4}
    base = preset("project", "eq58")
    changed = replace_nested(base, {"guards": {"timeout_s": 9}})
    assert changed.guards.timeout_s == 9.0 and isinstance(changed.guards.timeout_s, float)
    assert base.guards.timeout_s != 9.0
    with pytest.raises(ValueError, match="unknown setting"):
        replace_nested(base, {"guards": {"nope": 1}})


def test_describe_settings_lists_every_field_without_secrets() -> None:
    lines = describe_settings(Settings(http={"tokens": ["s3cret"]}))
    text = "\n".join(lines)
    for section in SECTIONS:
        assert f"[{section}]" in text
    assert "s3cret" not in text and "tokens = ['***']" in text
    assert any(line.startswith("max_active = 24  # ") for line in lines)


def test_serve_hands_zenoh_one_worker_unless_told_otherwise() -> None:
    """``standstill serve`` sets ``ZENOH_RUNTIME`` for its process (one worker thread for
    every Zenoh task kind: less CPU per check, docs/performance.md), never over the
    operator's own, and not at all with ``zenoh_runtime`` unset; Zenoh parses it."""
    import subprocess
    import sys

    from service.cli.serve import use_zenoh_runtime
    from service.settings import ZENOH_RUNTIME_ONE_WORKER, Settings

    env: dict[str, str] = {}
    assert use_zenoh_runtime(Settings(), env) == ZENOH_RUNTIME_ONE_WORKER
    assert env == {"ZENOH_RUNTIME": ZENOH_RUNTIME_ONE_WORKER}
    mine = {"ZENOH_RUNTIME": "(app: (worker_threads: 2))"}
    assert use_zenoh_runtime(Settings(), mine) == "(app: (worker_threads: 2))"
    off: dict[str, str] = {}
    none = Settings.model_validate({"engine": {"zenoh_runtime": None}})
    assert use_zenoh_runtime(none, off) is None and off == {}
    with pytest.raises(ValueError):  # not RON's (…): refused before Zenoh would panic on it
        Settings.model_validate({"engine": {"zenoh_runtime": "one worker"}})
    code = "import zenoh; zenoh.open(zenoh.Config()).close(); print('opened')"
    run = subprocess.run(
        [sys.executable, "-c", code], env={**os.environ, **env}, capture_output=True,
        text=True, timeout=60, check=False,
    )  # fmt: skip
    assert run.returncode == 0 and "opened" in run.stdout, run.stderr
