"""In-process commands on the simulated plant: ``standstill check --sim`` and ``sim-demo``.

This is one of the two rooms allowed to compose the service's core with the
simulator (the other is ``demo``): the check runs through
:func:`service.runner.run_check` on an in-process :class:`~plant_adapter.sim.inprocess.SimLink`.
"""

from __future__ import annotations

import argparse
import json
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from service.core.types import CheckKind

__all__ = ["add_sim_parsers", "cmd_check", "cmd_sim_demo"]


def _fmt_mm(v: float | None) -> str:
    return "—" if v is None else f"{v * 1e3:+.3f} mm"


def cmd_check(args: argparse.Namespace) -> int:
    """An in-process check on the simulated reference bench."""
    from dataclasses import replace

    from plant_adapter.sim.config import reference_bench
    from plant_adapter.sim.inprocess import SimLink
    from service.core.presets import preset
    from service.runner import run_check

    if not args.sim:
        print("only --sim is available here; the networked check is `standstill serve`")
        return 2
    cfg = reference_bench()
    sensors = replace(
        cfg.sensors,
        position_kind=args.sensor,
        incremental_offset_m=args.encoder_offset_mm * 1e-3,
        absolute_bias_m=args.bias_mm * 1e-3,
    )
    cfg = replace(cfg, sensors=sensors)
    link = SimLink(cfg, y0=args.y_mm * 1e-3, seed=args.seed)
    config = preset(args.preset, args.form)
    kind: CheckKind = "homing" if args.sensor == "incremental" else "self_check"
    truth: list[float] = []
    report = run_check(
        link,
        config,
        kind,
        check_id=uuid.uuid4().hex[:12],
        on_step=lambda c: truth.append(link.true_y),
    )
    summary: dict[str, Any] = report.summary()
    summary["true_y_m"] = link.true_y
    if report.y_hat_m is not None:
        summary["error_m"] = report.y_hat_m - link.true_y
    print(f"check {report.check_id} ({kind}, {args.form}, {args.preset} preset)")
    print(f"  outcome        {report.outcome.value} {report.reason}")
    print(f"  true position  {_fmt_mm(link.true_y)}")
    print(f"  estimate       {_fmt_mm(report.y_hat_m)} ± {_fmt_mm(report.uncertainty_m)}")
    if report.offset_m is not None:
        true_off = _fmt_mm(args.encoder_offset_mm * 1e-3)
        print(f"  encoder offset {_fmt_mm(report.offset_m)} (true {true_off})")
    if report.residual_m is not None:
        print(f"  residual       {_fmt_mm(report.residual_m)}")
    print(f"  max |F - F0|   {report.max_abs_force_n:.1f} N")
    print(f"  max motion     {report.max_displacement_m * 1e6:.1f} µm (sensor)")
    conv = report.converged_at_s
    conv_s = "—" if conv is None else f"{conv:.2f} s"
    print(f"  converged at   {conv_s}; duration {report.duration_s:.2f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=2, default=str))
    if args.plot:
        from service.plots import plot_check

        plot_check(report, Path(args.plot), truth=truth)
        print(f"  plot           {args.plot}")
    return 0 if report.outcome.value != "aborted" else 1


def _recorder(link: Any, truth: list[float]) -> Any:
    """An on_step callback recording the simulated plant's true position."""

    def step(_check: object) -> None:
        truth.append(link.true_y)

    return step


def cmd_sim_demo(args: argparse.Namespace) -> int:
    """Homing and self-checks on three simulated actuators, in-process."""
    from dataclasses import replace

    from plant_adapter.sim.config import reference_bench
    from plant_adapter.sim.inprocess import SimLink
    from service.core.presets import preset
    from service.plots import plot_check
    from service.runner import run_check

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = reference_bench()
    cases: list[tuple[str, float, Any]] = [
        (
            "cyl-home",
            -12.0e-3,
            replace(base.sensors, position_kind="incremental", incremental_offset_m=8.42e-3),
        ),
        ("cyl-healthy", 6.0e-3, replace(base.sensors, position_kind="absolute")),
        (
            "cyl-drifted",
            15.0e-3,
            replace(base.sensors, position_kind="absolute", absolute_bias_m=1.5e-3),
        ),
    ]
    print(
        f"{'actuator':<12} {'kind':<10} {'outcome':<8} {'true y':>10} {'estimate':>16} "
        f"{'offset/residual':>16} {'max|F|':>8}  reason"
    )
    for i, (aid, y0, sensors) in enumerate(cases):
        cfg = replace(base, aid=aid, sensors=sensors)
        link = SimLink(cfg, y0=y0, seed=args.seed + i)
        kind: CheckKind = "homing" if sensors.position_kind == "incremental" else "self_check"
        truth: list[float] = []
        rep = run_check(
            link,
            preset(args.preset, args.form),
            kind,
            check_id=uuid.uuid4().hex[:12],
            on_step=_recorder(link, truth),
        )
        comp = rep.offset_m if rep.offset_m is not None else rep.residual_m
        est = (
            "—"
            if rep.y_hat_m is None
            else (f"{rep.y_hat_m * 1e3:+.3f}±{(rep.uncertainty_m or 0) * 1e3:.3f}")
        )
        print(
            f"{aid:<12} {kind:<10} {rep.outcome.value:<8} {link.true_y * 1e3:>+8.3f}mm "
            f"{est:>16} {_fmt_mm(comp):>16} {rep.max_abs_force_n:>7.1f}N  {rep.reason}"
        )
        plot_check(rep, out / f"{aid}.png", truth=truth)
    print(f"plots in {out}/")
    return 0



def add_sim_parsers(sub: Any) -> None:
    """Register ``check`` and ``sim-demo``."""
    c = sub.add_parser("check", help="run one check (in-process on the simulated bench with --sim)")
    c.add_argument(
        "--sim", action="store_true", help="use the simulated reference bench in-process"
    )
    c.add_argument("--y-mm", type=float, default=-10.0, help="true piston position (mm)")
    c.add_argument("--sensor", choices=["incremental", "absolute"], default="incremental")
    c.add_argument(
        "--encoder-offset-mm", type=float, default=7.3, help="incremental power-up offset"
    )
    c.add_argument("--bias-mm", type=float, default=0.0, help="absolute sensor bias (fault)")
    c.add_argument("--form", choices=["eq50", "eq58"], default="eq58")
    c.add_argument(
        "--preset", choices=["paper", "tuned", "project", "ekf"], default="project",
        help="check configuration (service.core.presets)",
    )
    c.add_argument("--seed", type=int, default=1)
    c.add_argument("--plot", default="out/check.png", help="write a PNG of the check ('' for none)")
    c.add_argument("--json", default="", help="write the result as JSON")
    c.set_defaults(func=cmd_check)

    d = sub.add_parser(
        "sim-demo", help="homing and self-checks on simulated actuators, in-process (fast)"
    )
    d.add_argument("--form", choices=["eq50", "eq58"], default="eq58")
    d.add_argument(
        "--preset", choices=["paper", "tuned", "project", "ekf"], default="project",
        help="check configuration (service.core.presets)",
    )
    d.add_argument("--seed", type=int, default=1)
    d.add_argument("--out", default="out/demo", help="directory for the plots")
    d.set_defaults(func=cmd_sim_demo)
