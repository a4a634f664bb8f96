"""Closed-loop checks on the simulated plant: convergence to the plant's true
position, the sensor comparisons, and every abort path."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from plant_adapter.sim.config import PlantConfig, reference_bench
from plant_adapter.sim.inprocess import LinkSettings, SimLink
from service.core.check import CheckConfig, CheckReport
from service.core.observer import ExcitationSettings, ObserverForm
from service.core.presets import paper_config, tuned_config
from service.core.types import Outcome, PressureSample, WindowState
from service.link import ActuatorLink, Event
from service.runner import RunSettings, run_check

BAND = 0.25e-3


def _bench(kind: str = "incremental", offset: float = 0.0, bias: float = 0.0) -> PlantConfig:
    cfg = reference_bench()
    return replace(
        cfg,
        sensors=replace(
            cfg.sensors, position_kind=kind, incremental_offset_m=offset, absolute_bias_m=bias
        ),
    )


def _run(
    link: ActuatorLink, config: CheckConfig | None = None, kind: str = "homing"
) -> CheckReport:
    return run_check(link, config or tuned_config(), kind, check_id="t")  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("y0", "form", "seed"),
    [
        (-15e-3, "eq58", 1),
        (-4e-3, "eq58", 2),
        (9e-3, "eq58", 3),
        (15e-3, "eq58", 4),
        (-10e-3, "eq50", 5),
        (12e-3, "eq50", 6),
    ],
)
def test_converges_to_true_position(y0: float, form: ObserverForm, seed: int) -> None:
    link = SimLink(_bench("absolute"), y0=y0, seed=seed)
    rep = _run(link, tuned_config(form), kind="self_check")
    assert rep.outcome is Outcome.OK, rep.reason
    assert rep.y_hat_m is not None and rep.uncertainty_m is not None
    assert abs(rep.y_hat_m - link.true_y) <= BAND
    assert link.true_y == y0  # stiction held the piston exactly
    assert rep.max_abs_force_n < 0.9 * 120.0
    assert rep.max_displacement_m < 1e-9  # the sensor saw no step of its 1 µm resolution
    assert rep.converged_at_s is not None and rep.converged_at_s < 3.5
    # the valves were handed back exactly once, and the chambers vented again
    assert link.counters["releases"] == 1
    assert rep.trace["p_t"][-1] < 1.3e5


def test_homing_finds_the_encoder_offset() -> None:
    true_offset = 8.42e-3
    link = SimLink(_bench("incremental", offset=true_offset), y0=-12e-3, seed=11)
    rep = _run(link, kind="homing")
    assert rep.outcome is Outcome.OK
    assert rep.offset_m is not None
    assert abs(rep.offset_m - true_offset) <= 0.3e-3
    assert rep.sensor_value_m == pytest.approx(-12e-3 - true_offset, abs=1e-6)


def test_self_check_healthy_and_biased_sensor() -> None:
    ok = _run(SimLink(_bench("absolute"), y0=6e-3, seed=12), kind="self_check")
    assert ok.outcome is Outcome.OK
    assert ok.residual_m is not None and abs(ok.residual_m) < 0.3e-3
    bad = _run(SimLink(_bench("absolute", bias=1.5e-3), y0=6e-3, seed=13), kind="self_check")
    assert bad.outcome is Outcome.FAULT
    assert bad.residual_m is not None and bad.residual_m == pytest.approx(1.5e-3, abs=0.3e-3)
    assert "residual" in bad.reason


# --------------------------------------------------------------------------- aborts


class PushAfter(SimLink):
    """Pushes the piston with an external force from plant time ``t_push`` on."""

    def __init__(self, cfg: PlantConfig, t_push: float, force: float, **kw: object) -> None:
        super().__init__(cfg, disturbance=self._push_hook, **kw)  # type: ignore[arg-type]
        self._t_push, self._force = t_push, force

    @staticmethod
    def _push_hook(link: SimLink) -> None:
        assert isinstance(link, PushAfter)
        if link.t >= link._t_push:
            link.plant.set_external_force(link._force)


def test_push_aborts_on_motion_and_releases() -> None:
    link = PushAfter(_bench("absolute"), t_push=1.0, force=600.0, y0=0.0, seed=21)
    truth: list[tuple[float, float]] = []
    rep = run_check(
        link,
        tuned_config(),
        "self_check",
        "t",
        on_step=lambda c: truth.append((link.t, link.true_y)),
    )
    assert rep.outcome is Outcome.ABORTED
    # a push shows as motion on the sensor or as the compression force it causes
    assert rep.reason.startswith(("motion", "force"))
    assert rep.duration_s < 1.2  # stopped within 0.2 s of the push at t = 1 s
    assert rep.offset_m is None and rep.residual_m is None
    assert link.counters["releases"] == 1
    assert not link.core.controlled  # the plant's controller has the valves back


class Corrupt(SimLink):
    """Corrupts or withholds pressure samples after plant time ``t_bad``."""

    def __init__(self, cfg: PlantConfig, t_bad: float, mode: str, **kw: object) -> None:
        super().__init__(cfg, **kw)  # type: ignore[arg-type]
        self.t_bad, self.mode = t_bad, mode
        self.commands_after_bad = 0

    def next_event(self, timeout_s: float) -> Event | None:
        while True:
            ev = super().next_event(timeout_s)
            if not isinstance(ev, PressureSample) or ev.t < self.t_bad:
                return ev
            if self.mode == "nan":
                return replace(ev, p_p=math.nan)
            if self.mode == "range":
                return replace(ev, p_n=-5.0)
            if self.mode == "backward":
                return replace(ev, t=self.t_bad - 0.5, seq=0)
            # "stop": pressure samples vanish, position and window go on

    def send_valves(self, cmd: object) -> None:
        if self.t >= self.t_bad + 0.002:
            self.commands_after_bad += 1
        super().send_valves(cmd)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("mode", "reason"),
    [
        ("nan", "consecutive bad pressure samples"),
        ("range", "consecutive bad pressure samples"),
        ("backward", "consecutive bad pressure samples"),
        ("stop", "stale"),
    ],
)
def test_bad_or_missing_samples_abort_without_commands(mode: str, reason: str) -> None:
    link = Corrupt(_bench("absolute"), t_bad=1.0, mode=mode, y0=3e-3, seed=31)
    rep = _run(link, kind="self_check")
    assert rep.outcome is Outcome.ABORTED
    assert reason in rep.reason
    assert link.commands_after_bad == 0  # nothing was commanded from a bad sample
    assert link.counters["releases"] == 1
    assert link.true_y == 3e-3


def test_starved_observability_aborts() -> None:
    cfg = tuned_config().with_(
        excitation=ExcitationSettings(a0_pa=3e5, amplitude_pa=100.0, ramp_rate_pa_s=6e5),
        min_excite_s=5.0,
    )
    link = SimLink(_bench("absolute"), y0=-8e-3, seed=41)
    rep = _run(link, cfg, kind="self_check")
    assert rep.outcome is Outcome.ABORTED
    assert rep.reason.startswith("observability lost")
    assert link.counters["releases"] == 1


def test_paper_settings_are_held_below_the_stiction_bound() -> None:
    """Table 2 exactly steps p_T^d to 3 bar: unguarded that pushes |F| to hundreds of
    newtons here (bench.paper); the service's limiter throttles q̂_T instead."""
    link = SimLink(_bench("absolute"), y0=-10e-3, seed=51)
    truth: list[float] = []
    rep = run_check(
        link, paper_config("eq50"), "self_check", "t", on_step=lambda c: truth.append(link.true_y)
    )
    assert rep.max_abs_force_n < 0.9 * 120.0  # the stated stiction bound was never reached
    assert set(truth) == {-10e-3}  # the piston never moved while the service drove it
    assert rep.counters["limited_samples"] > 0
    assert link.counters["releases"] == 1
    # throttled, the sliding-mode observer either settles or says it did not
    if rep.outcome is Outcome.OK:
        assert rep.y_hat_m is not None and abs(rep.y_hat_m - link.true_y) < 0.5e-3
    else:
        assert rep.outcome is Outcome.ABORTED and rep.reason.startswith("not converged")


def test_window_never_granted_drives_nothing() -> None:
    link = SimLink(_bench(), y0=0.0, seed=61, settings=LinkSettings(window_policy="never"))
    rep = run_check(link, tuned_config(), "homing", "t", settings=RunSettings(window_timeout_s=1.0))
    assert rep.outcome is Outcome.ABORTED
    assert "window not granted" in rep.reason
    assert link.counters["commands"] == 0
    assert link.counters["ignored_not_granted"] == 0


def test_window_revoked_mid_check() -> None:
    class Revoke(SimLink):
        def next_event(self, timeout_s: float) -> Event | None:
            ev = super().next_event(timeout_s)
            if isinstance(ev, PressureSample) and ev.t > 1.0 and self.granted:
                self.core.granted = False
                return WindowState(t=ev.t, granted=False)
            return ev

    link = Revoke(_bench(), y0=0.0, seed=62)
    rep = _run(link)
    assert rep.outcome is Outcome.ABORTED and rep.offset_m is None
    # believed on the evidence that follows (the adapter ignores commands since): the next
    # window message, or the pressures no longer following the commands
    assert rep.reason.startswith("window revoked by the plant"), rep.reason
    assert rep.counters["suspect_window"] == 1 and rep.reason_code is None


def test_the_simulated_plants_revocation_is_believed_at_once() -> None:
    """The simulated adapter says a revocation twice (the window's end here, mid-check): the
    check ends on it at once, without waiting for more evidence."""
    link = SimLink(_bench(), y0=0.0, seed=62)
    rep = run_check(link, tuned_config(), "homing", "w", RunSettings(window_duration_s=0.8))
    assert rep.outcome is Outcome.ABORTED and rep.offset_m is None
    assert rep.reason == "window revoked by the plant", rep.reason
    assert rep.counters["suspect_window"] == 1
    acc = link.core.accounts["w"]
    assert acc.released_t is not None and acc.granted_t is not None
    assert acc.released_t - acc.granted_t == pytest.approx(0.8, abs=2e-3)
    assert rep.trace["t"][-1] <= acc.released_t + 1e-9  # no sample judged after it


class Silent:
    """A link whose plant goes silent after ``n`` events (wall-clock staleness)."""

    def __init__(self, inner: SimLink, n: int) -> None:
        self.inner, self.n, self.released = inner, n, 0
        self.now = 0.0

    def describe(self):  # type: ignore[no-untyped-def]
        return self.inner.describe()

    def request_window(self, check_id: str, duration_s: float) -> None:
        self.inner.request_window(check_id, duration_s)

    def next_event(self, timeout_s: float) -> Event | None:
        self.now += 1e-3
        if self.n <= 0:
            self.now += timeout_s
            return None
        self.n -= 1
        return self.inner.next_event(timeout_s)

    def send_valves(self, cmd):  # type: ignore[no-untyped-def]
        self.inner.send_valves(cmd)

    def release(self, check_id: str, reason: str) -> None:
        self.released += 1
        self.inner.release(check_id, reason)


def test_total_silence_aborts_on_the_wall_clock() -> None:
    silent = Silent(SimLink(_bench(), y0=0.0, seed=71), n=800)
    rep = run_check(silent, tuned_config(), "homing", "t", clock=lambda: silent.now)
    assert rep.outcome is Outcome.ABORTED
    assert rep.reason.startswith("stale")
    assert silent.released == 1


def test_positions_outside_any_window_are_ignored_before_grant() -> None:
    link = SimLink(
        _bench(), y0=0.0, seed=81, settings=LinkSettings(window_policy="busy", busy_s=0.5)
    )
    rep = _run(link)
    assert rep.outcome is Outcome.OK
    first_cmd_t = rep.trace["t"][0]
    assert first_cmd_t >= 0.5  # nothing was driven while the plant was busy
