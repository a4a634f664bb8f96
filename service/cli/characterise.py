"""``standstill characterise``: valve tables from characterisation runs (paper §2.3).

``run``   simulate a characterisation run on the simulated flow bench (the valve as it is,
          gain errors included) and write its raw samples as CSV (u_v, p_pa, qm_kg_s);
          a real bench writes the same columns.
``table`` rebuild both valves' tables from two such runs and write them as a service
          settings snippet: ``[actuators.overrides.<aid>.valves.<p|n>.table]``, merged into
          the adapter's description by ``standstill serve --settings``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["add_characterise_parser"]


def _write_run(path: Path, u: np.ndarray, p: np.ndarray, q: np.ndarray) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["u_v", "p_pa", "qm_kg_s"])
        for row in zip(u.tolist(), p.tolist(), q.tolist(), strict=True):
            w.writerow([f"{row[0]:.6g}", f"{row[1]:.8g}", f"{row[2]:.9g}"])


def _read_run(path: Path) -> tuple[list[float], list[float], list[float]]:
    u, p, q = [], [], []
    with path.open(newline="") as f:
        for i, row in enumerate(csv.DictReader(f)):
            try:
                u.append(float(row["u_v"]))
                p.append(float(row["p_pa"]))
                q.append(float(row["qm_kg_s"]))
            except (KeyError, TypeError, ValueError) as exc:
                raise ValueError(f"{path}: row {i + 2}: {exc}") from None
    return u, p, q


def cmd_run(args: argparse.Namespace) -> int:
    from plant_adapter.sim.characterise import characterisation_run
    from plant_adapter.sim.config import reference_bench

    bench = reference_bench()
    valve = bench.valve_p if args.valve == "p" else bench.valve_n
    valve = valve.with_gain_error(args.gain_error)
    u, p, q = characterisation_run(
        valve,
        bench.supply_pressure_pa,
        bench.exhaust_pressure_pa,
        bench.gas.supply_temperature_k,
        repeats=args.repeats,
        seed=args.seed,
    )
    _write_run(Path(args.out), u, p, q)
    print(
        f"{u.size} samples of valve {args.valve} (gain error {args.gain_error:+.3f}) in {args.out}"
    )
    return 0


def _toml_table(aid: str, side: str, t: dict[str, Any]) -> str:
    rows = ",\n  ".join(json.dumps([float(f"{v:.9g}") for v in r]) for r in t["qm_kg_s"])
    return (
        f'[actuators.overrides."{aid}".valves.{side}.table]\n'
        f"u_v = {json.dumps(t['u_v'])}\n"
        f"p_pa = {json.dumps(t['p_pa'])}\n"
        f"qm_kg_s = [\n  {rows},\n]\n"
    )


def cmd_table(args: argparse.Namespace) -> int:
    from service.core.characterisation import table_from_run
    from service.core.errors import ParameterError

    out = [f"# valve tables rebuilt by `standstill characterise table` for {args.aid}\n"]
    for side, path in (("p", args.run_p), ("n", args.run_n)):
        try:
            table = table_from_run(*_read_run(Path(path)))
        except (OSError, ValueError, ParameterError) as exc:
            print(f"standstill characterise: {exc}", file=sys.stderr)
            return 2
        out.append(_toml_table(args.aid, side, table.to_dict()))
    Path(args.out).write_text("\n".join(out))
    print(f"tables for {args.aid} in {args.out}; add them to the --settings file of `serve`")
    return 0


def add_characterise_parser(sub: Any) -> argparse.ArgumentParser:
    p: argparse.ArgumentParser = sub.add_parser(
        "characterise",
        help="valve tables from characterisation runs",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sp = p.add_subparsers(dest="what", required=True)
    r = sp.add_parser("run", help="simulate a characterisation run (CSV of raw samples)")
    r.add_argument("--valve", choices=["p", "n"], default="p")
    r.add_argument("--gain-error", type=float, default=0.0, help="the valve's real gain error")
    r.add_argument("--repeats", type=int, default=3)
    r.add_argument("--seed", type=int, default=1)
    r.add_argument("--out", required=True)
    r.set_defaults(func=cmd_run)
    t = sp.add_parser("table", help="rebuild the tables from two runs")
    t.add_argument("--aid", required=True)
    t.add_argument("--run-p", required=True)
    t.add_argument("--run-n", required=True)
    t.add_argument("--out", required=True, help="TOML snippet for the service settings")
    t.set_defaults(func=cmd_table)
    return p
