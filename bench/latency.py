"""Command latency against a bare Zenoh ping-pong, measured in the same run.

The rows of :mod:`bench.fleet` that issue 8's latency figures come from (N = 1 and 10 by
default): the service homes N simulated actuators at once over Zenoh, and each row gives
the valve commands' latency (median, p99) beside a bare zenoh-python ping-pong on the
same host, with the late ticks and the checks' outcomes. Prints the table and writes
``bench/out/latency.json`` and ``latency.png``.

    python -m bench.latency [--n 1 10] [--ping-s 3] [--seed 1]
"""

from __future__ import annotations

import argparse
import json
import sys

from .fleet import OUT, figure, ping_pong, run_fleet, table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, nargs="+", default=[1, 10])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--ping-s", type=float, default=3.0, help="ping-pong duration per row")
    ap.add_argument("--timeout-s", type=float, default=180.0)
    args = ap.parse_args(argv)
    OUT.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in args.n:
        row = run_fleet(n, args.seed, args.timeout_s)
        row["ping"] = ping_pong(args.ping_s)
        rows.append(row)
    print(table(rows))
    (OUT / "latency.json").write_text(
        json.dumps([{k: v for k, v in r.items() if k != "latencies_s"} for r in rows], indent=2)
    )
    figure(rows, OUT / "latency.png")
    print(f"\nwrote {OUT / 'latency.json'} and {OUT / 'latency.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
