"""Schemathesis against the app's own OpenAPI document: no 5xx, every response as documented.

Every operation of the schema is fuzzed in front of a scripted port
(:class:`tests.support.fake_service.FakePort`) with actuators and finished checks whose
ids are the schema's examples, with schemathesis's checks: no server error, status codes,
content types, headers and bodies as documented, declared auth enforced (a request without
the token must be refused where the schema says a token is needed), invalid data refused.
It runs twice: reads need a token (the default) and reads are anonymous (a kiosk).

The bounded form (CI) runs ``EXAMPLES`` cases per operation and mode, well over 1,000 in
all; ``STANDSTILL_FUZZ=long`` runs ``LONG_EXAMPLES``. The counts are asserted at the end.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any, cast

import pytest
import schemathesis  # a dev dependency: the suite fails, not skips, without it
from hypothesis import HealthCheck, settings

from service.api import create_app
from service.port import ServicePort
from service.settings import Settings

from ..support.fake_service import FakePort

WRITE = "fuzz-write-token-0123"
READ = "fuzz-read-token-0123"
AUTH = {"Authorization": f"Bearer {WRITE}"}
LONG = os.environ.get("STANDSTILL_FUZZ", "") == "long"
EXAMPLES = 40
LONG_EXAMPLES = 1000
CASES: Counter[str] = Counter()
"""Responses by mode and status class ("token 2xx", "anonymous 4xx", ...)."""
PHASES: Counter[str] = Counter()
"""Cases by schemathesis phase (examples, coverage, fuzzing)."""
OPERATIONS: set[tuple[str, str]] = set()
"""(mode, operation) fuzzed."""


def _settings(tmp: Path, anonymous_read: bool) -> Settings:
    return Settings(
        instance="fuzz",
        store={"path": tmp / "checks.sqlite3"},
        http={"tokens": [WRITE], "read_tokens": [READ], "anonymous_read": anonymous_read},
    )


def _schema(anonymous_read: bool) -> Any:
    """The schema of the app as configured (the document needs no service behind it)."""
    app = create_app(_settings(Path("/nonexistent"), anonymous_read), cast(ServicePort, None))
    return schemathesis.openapi.from_dict(app.openapi())


def _api(tmp: Path, anonymous_read: bool) -> Iterator[Any]:
    """The app in front of a scripted port with the schema's example actuators."""
    with FakePort(_settings(tmp, anonymous_read)) as fake:
        fake.add("press-7", "incremental")  # the schema's example id
        fake.add("press-8", "absolute")
        for aid, kind in (("press-7", "homing"), ("press-8", "self_check")):
            fake.finish(fake.start_check(aid, kind).check_id)
        yield create_app(fake.settings, fake)


@pytest.fixture(scope="module")
def token_app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    yield from _api(tmp_path_factory.mktemp("fuzz"), anonymous_read=False)


@pytest.fixture(scope="module")
def anonymous_app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    yield from _api(tmp_path_factory.mktemp("fuzz"), anonymous_read=True)


CROSS_PARAMETER = {("query", "until")}
"""Rules across parameters that a schema cannot state: ``until`` later than ``since``."""


def valid_data_accepted(ctx: Any, response: Any, case: Any) -> bool | None:
    """Schemathesis's ``positive_data_acceptance``, but a 422 with a code of the service's
    own (``wrong_sensor``, ``calibration_refused``: documented refusals of a well-formed
    request) or for a :data:`CROSS_PARAMETER` rule is an answer; any other 422
    ``validation_error`` for valid data is still a failure."""
    if response.status_code == 422:
        try:
            error = response.json()["error"]
        except (ValueError, KeyError, TypeError):
            error = {}
        if error.get("code", "validation_error") != "validation_error":
            return None
        locs = {tuple(d.get("loc", ())) for d in error.get("details") or []}
        if locs and locs <= CROSS_PARAMETER:
            return None
    result: bool | None = schemathesis.checks.positive_data_acceptance(ctx, response, case)
    return result


_c = schemathesis.checks
CHECKS = [
    _c.not_a_server_error,
    _c.status_code_conformance,
    _c.content_type_conformance,
    _c.response_headers_conformance,
    _c.response_schema_conformance,
    _c.negative_data_rejection,
    _c.ignored_auth,
    _c.missing_required_header,
    _c.unsupported_method,
    _c.allow_header_conformance,
    valid_data_accepted,
]
"""Every response: no 5xx, status, content type, headers and body as documented; invalid
data refused, valid data taken; auth as declared; methods and ``Allow`` as documented."""

_FUZZ = settings(
    max_examples=LONG_EXAMPLES if LONG else EXAMPLES,
    deadline=None,
    database=None,
    derandomize=not LONG,
    suppress_health_check=list(HealthCheck),
)


def _run(case: Any, app: Any, mode: str) -> None:
    case.operation.schema.app = app  # the ASGI transport, for the checks' own probes too
    response = case.call_and_validate(headers=AUTH, app=app, checks=CHECKS)
    CASES[f"{mode} {response.status_code // 100}xx"] += 1
    PHASES[case.meta.phase.name.value if case.meta is not None else "?"] += 1
    OPERATIONS.add((mode, case.operation.label))
    assert response.status_code < 500, response.text


token_schema = _schema(anonymous_read=False)
anonymous_schema = _schema(anonymous_read=True)


@token_schema.parametrize()
@_FUZZ
def test_reads_need_tokens(case: Any, token_app: Any) -> None:
    _run(case, token_app, "token")


@anonymous_schema.parametrize()
@_FUZZ
def test_anonymous_reads(case: Any, anonymous_app: Any) -> None:
    _run(case, anonymous_app, "anonymous")


def test_enough_cases_ran_and_none_was_a_server_error() -> None:
    """After the two fuzz tests (file order): at least 1,000 cases over every operation."""
    expected = {("token", op.label) for op in _operations(token_schema)} | {
        ("anonymous", op.label) for op in _operations(anonymous_schema)
    }
    if OPERATIONS != expected:
        pytest.skip(f"only {len(OPERATIONS)} of {len(expected)} operations were fuzzed here")
    total = sum(CASES.values())
    print(f"\nschemathesis: {total} cases, {dict(sorted(CASES.items()))}, {dict(PHASES)}")
    assert total >= 1000, CASES
    assert not any(k.endswith("5xx") for k in CASES), CASES


def _operations(schema: Any) -> list[Any]:
    return [r.ok() for r in schema.get_all_operations()]
