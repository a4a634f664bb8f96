"""``standstill status | run | history``: a terminal client of a running service's REST API.

For people at the machine and for scripts. It speaks only HTTP to the REST API
(``standstill serve`` or ``standstill web``), so it works from any host that reaches it.

::

    standstill status
    standstill run press-7 --kind homing --wait
    standstill history press-7 --limit 20

The API's address is ``--url`` or ``STANDSTILL_URL`` (default ``http://127.0.0.1:8080``).
The bearer token, needed to start checks (and to read where the service asks for it),
comes from ``--token-file FILE`` or ``STANDSTILL_TOKEN_FILE`` (the first line that is not
blank or a ``#`` comment; a ``write:``/``read:`` prefix is allowed), else from
``STANDSTILL_TOKEN`` — never from the command line, where ``ps`` would show it.

Exit codes, for scripts::

    0  ok          the command did its job; run --wait: the check's outcome is ok
    1  fault       run --wait: the check found a fault (a self-check's sensor is off)
    2  usage       bad arguments (also a token file that cannot be read)
    3  aborted     run --wait: the check was aborted (or refused to run: unsafe, no window)
    4  refused     the service refused the request (unknown actuator, busy, wrong kind for
                   its sensor, absent, queue full, missing or wrong token)
    5  unreachable no answer from the API (connection refused, timeout, server error)
    6  timeout     run --wait --wait-timeout: the check had not ended in time (it may still run)
  130  interrupted Ctrl-C while waiting (the check goes on)
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
from rich.console import Console
from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

__all__ = [
    "EXIT_OK",
    "EXIT_FAULT",
    "EXIT_USAGE",
    "EXIT_ABORTED",
    "EXIT_REFUSED",
    "EXIT_UNREACHABLE",
    "EXIT_TIMEOUT",
    "EXIT_INTERRUPTED",
    "add_client_parsers",
    "read_token",
]

EXIT_OK = 0
EXIT_FAULT = 1
EXIT_USAGE = 2
EXIT_ABORTED = 3
EXIT_REFUSED = 4
EXIT_UNREACHABLE = 5
EXIT_TIMEOUT = 6
EXIT_INTERRUPTED = 130
OUTCOME_EXIT = {"ok": EXIT_OK, "fault": EXIT_FAULT, "aborted": EXIT_ABORTED}

DEFAULT_URL = "http://127.0.0.1:8080"
PHASES = ("baseline", "pressurise", "excite", "restore")
"""A check's phases in order (``done`` or ``aborted`` end it)."""
_EPILOG = __doc__[__doc__.index("Exit codes") :].replace("scripts::", "scripts:")


class ClientError(Exception):
    """The command cannot go on; ``exit_code`` says why."""

    def __init__(self, message: str, exit_code: int) -> None:
        super().__init__(message)
        self.exit_code = exit_code


# ------------------------------------------------------------------- token, http
def read_token(token_file: str | None, env: Mapping[str, str] | None = None) -> str | None:
    """The bearer token: the file (option, then ``STANDSTILL_TOKEN_FILE``), else the variable.

    Raises
    ------
    ClientError
        The file cannot be read or holds no token (exit code ``usage``).
    """
    env = os.environ if env is None else env
    path = token_file or env.get("STANDSTILL_TOKEN_FILE")
    if path:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ClientError(f"token file {path}: {exc}", EXIT_USAGE) from None
        for raw in text.splitlines():
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            for prefix in ("write:", "read:"):
                if line.startswith(prefix):
                    line = line[len(prefix) :].strip()
            if line:
                return line
        raise ClientError(f"token file {path} holds no token", EXIT_USAGE)
    token = env.get("STANDSTILL_TOKEN", "").strip()
    return token or None


@dataclass
class Api:
    """The REST API of one service."""

    base: str
    token: str | None
    timeout_s: float

    def client(self) -> httpx.Client:
        headers = {"Accept": "application/json", "User-Agent": "standstill-cli"}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        return httpx.Client(
            base_url=self.base.rstrip("/"), headers=headers, timeout=httpx.Timeout(self.timeout_s)
        )

    def request(self, c: httpx.Client, method: str, path: str, **kw: Any) -> Any:
        """One call's JSON body; a refusal or an unreachable API as :class:`ClientError`."""
        try:
            r = c.request(method, path, **kw)
        except httpx.TransportError as exc:
            raise ClientError(
                f"{self.base}: {exc or type(exc).__name__}", EXIT_UNREACHABLE
            ) from None
        return self.body(r)

    def body(self, r: httpx.Response) -> Any:
        if r.status_code >= 500 and r.status_code != 503:
            raise ClientError(f"{self.base}: HTTP {r.status_code}", EXIT_UNREACHABLE)
        if r.status_code >= 400:
            raise ClientError(refusal_text(r), EXIT_REFUSED)
        try:
            return r.json()
        except ValueError:
            raise ClientError(
                f"{self.base}: not the standstill API (no JSON)", EXIT_UNREACHABLE
            ) from None


def refusal_text(r: httpx.Response) -> str:
    """``code: message`` of the API's error body (or the status line)."""
    try:
        err = r.json()["error"]
        return f"refused ({r.status_code} {err['code']}): {err['message']}"
    except (ValueError, KeyError, TypeError):
        return f"refused: HTTP {r.status_code}"


# ------------------------------------------------------------------- formatting
def mm(v: Any, signed: bool = True) -> str:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
        return "—"
    return f"{v * 1e3:+.3f}" if signed else f"{v * 1e3:.3f}"


def summary(r: Mapping[str, Any]) -> str:
    """One line of a result: outcome, estimate, offset or residual, reason."""
    parts = [f"{r.get('kind')} {r.get('outcome')}"]
    if r.get("y_hat_m") is not None:
        parts.append(f"y {mm(r['y_hat_m'])} ± {mm(r.get('uncertainty_m'), False)} mm")
    if r.get("offset_m") is not None:
        off = f"offset {mm(r['offset_m'])} mm"
        if r.get("offset_counts") is not None:
            off += f" ({r['offset_counts']} counts; CiA 402 home offset {r['home_offset_counts']})"
        parts.append(off)
    if r.get("residual_m") is not None:
        parts.append(f"residual {mm(r['residual_m'])} mm")
    if r.get("reason"):
        parts.append(str(r["reason"]))
    return " · ".join(parts)


def brief(r: Mapping[str, Any]) -> str:
    """A result in a table cell: kind, outcome, and its one number that matters."""
    s = f"{r.get('kind')} {r.get('outcome')}"
    if r.get("offset_m") is not None:
        return f"{s}, offset {mm(r['offset_m'])} mm"
    if r.get("residual_m") is not None:
        return f"{s}, residual {mm(r['residual_m'])} mm"
    return s


def _console(args: argparse.Namespace, stderr: bool = False) -> Console:
    return Console(
        stderr=stderr,
        highlight=False,
        markup=False,
        no_color=bool(getattr(args, "no_color", False)),
    )


# ------------------------------------------------------------------- commands
def cmd_status(args: argparse.Namespace, api: Api) -> int:
    with api.client() as c:
        ready = api.request(c, "GET", "/readyz")
        body = api.request(c, "GET", "/api/v1/actuators")
    if args.json:
        print(json.dumps({"ready": ready, "actuators": body["items"]}, indent=2))
        return EXIT_OK
    out = _console(args)
    why = "; ".join(ready.get("reasons") or [])
    out.print(
        f"service {ready.get('details', {}).get('instance', '?')} at {api.base}: "
        f"{'ready' if ready.get('ready') else 'NOT ready'}" + (f" ({why})" if why else "")
    )
    t = Table(show_edge=False, pad_edge=False)
    for col in ("actuator", "present", "health", "sensor", "check", "last result", "reason"):
        t.add_column(col)
    for a in body["items"]:
        h = a["health"]
        last = a.get("last_result") or {}
        t.add_row(
            a["aid"],
            "yes" if a["present"] else "no",
            f"{h['ne107']['letter']} {h['status']}",
            a.get("sensor_kind") or "—",
            a.get("active_check_id") or "—",
            brief(last) if last else "—",
            h.get("reason") or "",
        )
    out.print(t)
    return EXIT_OK


def cmd_history(args: argparse.Namespace, api: Api) -> int:
    params: dict[str, Any] = {"limit": args.limit}
    if args.kind:
        params["kind"] = args.kind
    if args.outcome:
        params["outcome"] = args.outcome
    with api.client() as c:
        page = api.request(c, "GET", f"/api/v1/actuators/{args.aid}/checks", params=params)
    if args.json:
        print(json.dumps(page, indent=2))
        return EXIT_OK
    out = _console(args)
    t = Table(show_edge=False, pad_edge=False, title=f"{args.aid}: {page['total']} checks")
    for col in ("started", "kind", "outcome", "y, mm", "offset / residual, mm", "check", "reason"):
        t.add_column(col)
    for chk in page["items"]:
        r = chk.get("result") or {}
        other = r.get("offset_m") if r.get("offset_m") is not None else r.get("residual_m")
        t.add_row(
            chk.get("started_at") or "—",
            chk["kind"],
            chk.get("outcome") or chk["state"],
            mm(r.get("y_hat_m")),
            mm(other),
            chk["check_id"],
            chk.get("reason") or "",
        )
    out.print(t)
    return EXIT_OK


def cmd_run(args: argparse.Namespace, api: Api) -> int:
    with api.client() as c:
        acc = api.request(
            c, "POST", f"/api/v1/actuators/{args.aid}/checks", json={"kind": args.kind}
        )
        cid = acc["check_id"]
        err = _console(args, stderr=True)
        pos = acc.get("position")
        err.print(
            f"{args.aid}: {args.kind} {cid} {acc['state']}"
            + (f" (place {pos} in the queue)" if acc["state"] == "queued" else "")
        )
        if not args.wait:
            if args.json:
                print(json.dumps(acc, indent=2))
            return EXIT_OK
        deadline = time.monotonic() + args.wait_timeout if args.wait_timeout else None
        try:
            result = _follow(api, c, cid, acc, deadline, err)
        except KeyboardInterrupt:
            err.print(f"interrupted; {cid} goes on (standstill history {args.aid})")
            return EXIT_INTERRUPTED
    if result is None:
        err.print(f"{cid} had not ended after {args.wait_timeout} s; it may still run")
        return EXIT_TIMEOUT
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _console(args).print(f"{args.aid} {cid}: {summary(result)}")
    return OUTCOME_EXIT.get(str(result.get("outcome")), EXIT_ABORTED)


def _follow(
    api: Api,
    c: httpx.Client,
    cid: str,
    acc: Mapping[str, Any],
    deadline: float | None,
    err: Console,
) -> dict[str, Any] | None:
    """The check's result, with a progress bar while it runs; None at the deadline."""
    with _progress(err) as bar:
        task = bar.add_task(f"{cid} {acc['state']}", total=len(PHASES), detail="")
        while True:  # a stream that drops is reconnected; an API that is gone ends it (exit 5)
            got = _stream(api, c, acc["links"]["live"], bar, task, deadline)
            if got is None and (deadline is None or time.monotonic() < deadline):
                chk = api.request(c, "GET", acc["links"]["self"])
                if chk["state"] == "finished" and chk.get("result") is not None:
                    got = chk["result"]
                else:
                    time.sleep(1.0)  # the API answers but its stream does not: once a second
                    continue
            if got is not None:
                bar.update(task, completed=len(PHASES), description=f"{cid} {got.get('outcome')}")
            return got


@contextmanager
def _progress(console: Console) -> Iterator[Progress]:
    p = Progress(
        SpinnerColumn(),
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[detail]}"),
        TimeElapsedColumn(),
        console=console,
    )
    with p:
        yield p


def _stream(
    api: Api, c: httpx.Client, url: str, bar: Progress, task: Any, deadline: float | None
) -> dict[str, Any] | None:
    """Follow ``/checks/{id}/live`` (SSE) to its result; None if it stops first."""
    event: str | None = None
    try:
        with c.stream(
            "GET",
            url,
            headers={"Accept": "text/event-stream"},
            # the server pings every 15 s: a silent minute is a dead stream; and a read
            # never outlasts the deadline
            timeout=httpx.Timeout(api.timeout_s, read=_read_timeout(deadline)),
        ) as r:
            if r.status_code >= 400:
                r.read()
                api.body(r)  # raises the refusal (or unreachable)
            for line in r.iter_lines():
                if deadline is not None and time.monotonic() >= deadline:
                    return None
                if line.startswith("event: "):
                    event = line[len("event: ") :]
                    continue
                if not line.startswith("data: ") or event is None:
                    continue
                data = json.loads(line[len("data: ") :])
                if event == "status" and isinstance(data, dict):
                    _show_state(bar, task, data)
                elif event == "samples" and isinstance(data, list) and data:
                    _show_sample(bar, task, data[-1])
                elif event == "result" and isinstance(data, dict):
                    return data
                event = None
    except httpx.TransportError:
        return None  # the caller polls, then reconnects
    return None


def _read_timeout(deadline: float | None) -> float:
    if deadline is None:
        return 60.0
    return min(60.0, max(0.05, deadline - time.monotonic()))


def _show_state(bar: Progress, task: Any, chk: Mapping[str, Any]) -> None:
    state = chk.get("state")
    cid = chk.get("check_id", "")
    if state == "queued":
        bar.update(task, description=f"{cid} queued", detail=f"place {chk.get('position')}")
    elif state == "running":
        phase = chk.get("phase") or "baseline"
        done = PHASES.index(phase) if phase in PHASES else 0
        bar.update(task, description=f"{cid} {phase}", completed=done, detail="")


def _show_sample(bar: Progress, task: Any, s: Mapping[str, Any]) -> None:
    phase = str(s.get("phase") or "")
    cid = str(s.get("check_id") or "")
    y = s.get("y_hat")
    done = PHASES.index(phase) if phase in PHASES else None
    detail = f"ŷ {mm(y)} mm" if isinstance(y, (int, float)) else ""
    if done is not None:
        bar.update(task, description=f"{cid} {phase}", completed=done, detail=detail)
    else:
        bar.update(task, detail=detail)


# ------------------------------------------------------------ commissioning
_AT_OF_STOP = {-1: "end_stop_minus", 1: "end_stop_plus"}


def _show_plan(console: Console, st: Mapping[str, Any]) -> None:
    """The commissioning plan as a table, and the calibration in force."""
    t = Table(title=f"{st['aid']}: commissioning" + (" (session)" if st.get("session") else ""))
    for col in ("step", "where", "check", "position"):
        t.add_column(col)
    for s in st["plan"]["steps"]:
        lo, hi = s["range"]
        where = f"{lo:+.0%} … {hi:+.0%} of the half-stroke"
        if s["end_stop"]:
            where += f" (anchored at the {'−' if s['end_stop'] < 0 else '+'} end stop)"
        t.add_row(
            ("✓ " if s["done"] else "  ") + s["name"],
            where,
            s["check_id"] or "—",
            mm(s["position_m"]) if s["position_m"] is not None else "—",
        )
    console.print(t)
    cal = st.get("calibration")
    if cal:
        console.print(
            f"calibration v{cal['version']} in force: valve ratio {cal['ratio_error']:+.2%} "
            f"± {cal['sigma_ratio']:.2%}, {cal['points']} points, {cal.get('end_stops', 0)} "
            "at end stops"
        )
    if st.get("drift"):
        console.print(f"drift: {st['drift']}", style="bold red")  # markup is off
    if st.get("note"):
        console.print(st["note"])


def _wait_check(api: Api, c: httpx.Client, cid: str, timeout_s: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        chk = api.request(c, "GET", f"/api/v1/checks/{cid}")
        if chk.get("state") == "finished" and chk.get("result") is not None:
            return dict(chk["result"])
        time.sleep(0.5)
    raise ClientError(f"{cid} had not ended after {timeout_s:.0f} s", EXIT_TIMEOUT)


def _settled(
    api: Api, c: httpx.Client, base: str, cid: str, timeout_s: float = 30.0
) -> dict[str, Any]:
    """The commissioning status once the service has taken ``cid``'s result: its point is
    in the plan and the fit it may complete is decided (the self-calibration works on a
    thread of its own, after the result is visible)."""
    deadline = time.monotonic() + timeout_s
    while True:
        st: dict[str, Any] = api.request(c, "GET", base)
        if (cid not in st.get("pending_checks", ()) and not st.get("deciding")) or (
            time.monotonic() > deadline
        ):
            return st
        time.sleep(0.1)


def cmd_commission(args: argparse.Namespace, api: Api) -> int:
    """Guide a person through an actuator's commissioning (module docstring, REST
    ``/api/v1/actuators/{aid}/commissioning``)."""
    console = _console(args, stderr=bool(args.json))  # --json: stdout holds only the JSON
    base = f"/api/v1/actuators/{args.aid}/commissioning"
    with api.client() as c:
        st = api.request(c, "GET", base)
        if args.status:
            print(json.dumps(st, indent=2)) if args.json else _show_plan(console, st)
            return EXIT_OK
        if args.finish:
            st = api.request(c, "POST", f"{base}/finish")
            print(json.dumps(st, indent=2)) if args.json else _show_plan(console, st)
            return EXIT_OK
        if args.mark is not None:  # one end-stop mark, not interactive
            st = api.request(c, "POST", f"{base}/stops", json={"at": args.mark})
            print(json.dumps(st, indent=2)) if args.json else _show_plan(console, st)
            return EXIT_OK
        if args.at is not None:  # one point, not interactive
            st = api.request(c, "POST", f"{base}/points", json={"at": args.at})
            res = _wait_check(api, c, st["check_id"])
            console.print(f"{st['check_id']}: {summary(res)}")
            st = _settled(api, c, base, st["check_id"])
            print(json.dumps(st, indent=2)) if args.json else _show_plan(console, st)
            return EXIT_OK if res.get("outcome") == "ok" else EXIT_ABORTED
        if args.restart or not st.get("session"):
            st = api.request(c, "POST", base)
        while not st["plan"]["complete"]:
            _show_plan(console, st)
            todo = next(s for s in st["plan"]["steps"] if not s["done"])
            console.print(f"\nnext: {st['plan']['next']}", style="bold")
            mark = st["plan"].get("next_action") == "mark"
            try:
                answer = input(
                    "press Enter when the piston rests against the stop (q to stop): "
                    if mark else "press Enter when the piston is there (q to stop): "
                ).strip()
            except EOFError:
                answer = "q"
            if answer.lower().startswith("q"):
                console.print("stopped; run `standstill commission` again to go on")
                return EXIT_INTERRUPTED
            if mark:  # the encoder read against the stop; no check runs
                st = api.request(
                    c, "POST", f"{base}/stops", json={"at": _AT_OF_STOP[int(todo["end_stop"])]}
                )
                console.print(st.get("note", ""))
                continue
            st = api.request(c, "POST", f"{base}/points", json={"at": "inside"})
            console.print(f"{st['check_id']} running …")
            res = _wait_check(api, c, st["check_id"])
            console.print(f"{st['check_id']}: {summary(res)}")
            st = _settled(api, c, base, st["check_id"])
        _show_plan(console, st)
        return EXIT_OK if st.get("calibration") else EXIT_ABORTED


# ------------------------------------------------------------------- parsers
def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--url",
        default=os.environ.get("STANDSTILL_URL", DEFAULT_URL),
        help=f"the REST API (default: $STANDSTILL_URL or {DEFAULT_URL})",
    )
    p.add_argument(
        "--token-file",
        metavar="FILE",
        help="bearer token file (default: $STANDSTILL_TOKEN_FILE, else $STANDSTILL_TOKEN)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="HTTP timeout per request, s (default 10)",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    p.add_argument("--no-color", action="store_true", help="no colours")


def add_client_parsers(sub: Any) -> None:
    """Register ``status``, ``run``, ``history`` and ``commission``."""
    fmt = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser(
        "status",
        help="actuators, their health and last results (REST client)",
        description="Every actuator of a running service: presence, NE 107 "
        "health, sensor, check in progress, last result.",
        epilog=_EPILOG,
        formatter_class=fmt,
    )
    _common(p)
    p.set_defaults(func=_entry(cmd_status))

    p = sub.add_parser(
        "run",
        help="start a homing or self-check, optionally wait for it",
        description="Start a check; with --wait, follow it with a progress bar "
        "and exit with its outcome.",
        epilog=_EPILOG,
        formatter_class=fmt,
    )
    p.add_argument("aid", help="actuator id")
    p.add_argument("--kind", required=True, choices=("homing", "self_check"))
    p.add_argument("--wait", action="store_true", help="follow the check to its end")
    p.add_argument(
        "--wait-timeout",
        type=float,
        default=None,
        metavar="S",
        help="with --wait: give up after this long (exit 6)",
    )
    _common(p)
    p.set_defaults(func=_entry(cmd_run))

    p = sub.add_parser(
        "history",
        help="an actuator's checks, newest first (REST client)",
        epilog=_EPILOG,
        formatter_class=fmt,
    )
    p.add_argument("aid", help="actuator id")
    p.add_argument("--limit", type=int, default=20, help="how many (default 20, at most 500)")
    p.add_argument("--kind", choices=("homing", "self_check"))
    p.add_argument("--outcome", choices=("ok", "fault", "aborted", "running"))
    _common(p)
    p.set_defaults(func=_entry(cmd_history))

    p = sub.add_parser(
        "commission",
        help="guide the commissioning of an actuator's self-calibration (REST client)",
        description="Collect the checks the service's self-calibration needs: it says where "
        "to move the piston (for an encoder, against each end stop first: it marks the encoder "
        "there, no check), runs the check there, "
        "and fits, versions and applies the calibration when the plan is complete.",
        epilog=_EPILOG,
        formatter_class=fmt,
    )
    p.add_argument("aid", help="actuator id")
    p.add_argument("--status", action="store_true", help="only show where it stands")
    p.add_argument("--restart", action="store_true", help="start a new session")
    p.add_argument(
        "--at",
        choices=("inside", "end_stop_minus", "end_stop_plus"),
        help="run one point where the piston is now, without prompting",
    )
    p.add_argument(
        "--mark",
        choices=("end_stop_minus", "end_stop_plus"),
        help="mark that end stop (the piston rests against it now), without prompting",
    )
    p.add_argument("--finish", action="store_true", help="fit from the points so far")
    _common(p)
    p.set_defaults(func=_entry(cmd_commission))


def _entry(fn: Any) -> Any:
    def run(args: argparse.Namespace) -> int:
        logging.getLogger("httpx").setLevel(logging.WARNING)  # no line per request
        logging.getLogger("httpcore").setLevel(logging.WARNING)
        try:
            api = Api(args.url, read_token(args.token_file), args.timeout)
            rc: int = fn(args, api)
            return rc
        except ClientError as exc:
            print(f"standstill {args.cmd}: {exc}", file=sys.stderr)
            return exc.exit_code
        except KeyboardInterrupt:
            return EXIT_INTERRUPTED

    return run
