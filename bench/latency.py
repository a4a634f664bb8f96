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
import sys

from .fleet import add_run_arguments, run_rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_run_arguments(ap, [1, 10])
    run_rows(ap.parse_args(argv), "latency")
    return 0


if __name__ == "__main__":
    sys.exit(main())
