"""A standstill check as a pure state machine over samples.

Samples go in (:meth:`StandstillCheck.on_pressure`, :meth:`on_position`,
:meth:`on_window`), valve commands come out; no clock but the plant's ``t``,
no I/O. The phases::

    BASELINE ─▶ PRESSURISE ─▶ EXCITE ─▶ RESTORE ─▶ DONE
        └──────────┴────────────┴──────────┴──────▶ ABORTED (with a reason)

* BASELINE: hold the chamber masses (zero flow through the inverse valve
  model) and record F0, p_T0 and the position sensor's value.
* PRESSURISE: ramp p_T^d from p_T0 to A0 (paper: straight to eq. 57).
* EXCITE: p_T^d = A0 + A sin(ωt) (eq. 57) until converged (or for a fixed time).
* RESTORE: ramp p_T^d back to p_T0 with the force held at F0, then finish.

Standstill guards, checked on every sample: |F − F0| below
``force_abort_fraction · static_friction_min_n`` (eq. 23), no motion on the
position sensor, no gap in the plant clock longer than ``max_gap_s``, no run of
bad samples, observability (eq. 41) not lost for longer than
``observability_timeout_s``, the window still granted, the check within its
time budget. Any breach ends the check as ABORTED; the runner then releases.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field, replace
from typing import Any, Literal

from .differentiator import Differentiator, LevantDifferentiator, LinearDifferentiator
from .ekf import EKFEstimator, EKFSettings
from .estimator import PycnometerEstimator, PycnometerSettings
from .observer import (
    ExcitationSettings,
    Normalisation,
    ObserverGains,
    PaperObserver,
    ZeroSpeedModel,
    control_law,
)
from .params import ActuatorParams
from .types import CheckKind, Outcome, Phase, PositionSample, PressureSample, ValveCommand
from .valve_model import ValveModel

__all__ = ["CheckConfig", "GuardSettings", "StandstillCheck", "CheckReport", "TRACE_FIELDS"]

TRACE_FIELDS = (
    "t",
    "p_p",
    "p_n",
    "force_n",
    "p_t",
    "p_t_d",
    "y_hat",
    "criterion_n",
    "dforce_dt",
    "dpt_dt",
    "u_p",
    "u_n",
    "position",
    "phase",
)
PHASE_CODES = {p: i for i, p in enumerate(Phase)}


@dataclass(frozen=True)
class GuardSettings:
    """Standstill guards (all in plant time)."""

    force_abort_fraction: float = 0.9
    """Abort when |F − F0| exceeds this fraction of ``static_friction_min_n`` (eq. 23)."""
    governor_start_fraction: float = 0.35
    """Slow the excitation down linearly from this fraction of the bound ..."""
    governor_stop_fraction: float = 0.7
    """... to a standstill of the trajectory at this fraction (None-like if >= abort)."""
    governor: bool = True
    motion_threshold_m: float = 5e-6
    """Abort when the position sensor moves more than this from its baseline value."""
    max_gap_s: float = 0.05
    """Abort when the plant clock jumps by more than this between two pressure samples."""
    max_bad_samples: int = 20
    """Abort after this many consecutive malformed / non-finite / out-of-range samples."""
    position_timeout_s: float = 0.5
    """Abort when the position sensor has been silent this long."""
    observability_min_rate_pa_s: float = 1.0e5
    """Unobservable (eq. 41) while B2·√|q̂_A² − q̂_T²| is below this rate, Pa/s: the
    excitation then moves p_T slower than the sensor noise can resolve."""
    max_pressurisation_rate_pa_s: float = 2.0e6
    """Safety limiter on q̂_T: |B2·q̂_T| may not exceed this rate, scaled down linearly to
    0 as |F − F0| approaches ``force_abort_fraction`` of the bound (active with ``enforce``)."""
    force_horizon_s: float = 0.005
    """The force guard looks ahead: it trips on |F − F0| + |dF/dt|·horizon."""
    observability_timeout_s: float = 0.5
    """Abort when unobservable this long while the observer should be converging."""
    timeout_s: float = 15.0
    """Abort when the check has run this long (plant time) without finishing."""
    enforce: bool = True
    """False only for experiments that must see what an unguarded law does (benchmarks)."""


@dataclass(frozen=True)
class CheckConfig:
    """Everything a check needs besides the actuator description."""

    estimator: Literal["paper", "pycnometer", "ekf"] = "paper"
    """The paper's observer (eq. 50/58, ``gains.form``), the project's pycnometer, or the
    EKF baseline."""
    pycnometer: PycnometerSettings = field(default_factory=PycnometerSettings)
    ekf: EKFSettings = field(default_factory=EKFSettings)
    gains: ObserverGains = field(default_factory=ObserverGains)
    excitation: ExcitationSettings = field(default_factory=ExcitationSettings)
    guards: GuardSettings = field(default_factory=GuardSettings)
    baseline_s: float = 0.1
    min_excite_s: float = 0.5
    max_excite_s: float = 8.0
    stop_on_convergence: bool = True
    convergence_band_m: float = 2e-4
    """Converged when ŷ stays within this band (max − min) over one excitation period."""
    settle_periods: int = 2
    """Periods averaged after convergence for the final estimate."""
    restore: bool = True
    restore_rate_pa_s: float = 8.0e5
    systematic_uncertainty_m: float = 1.5e-4
    """Model-error floor of the 95 % interval (valve table, thermal model), m."""
    valid_for_periods: float = 20.0
    """Valve command deadline in sample periods."""
    differentiator: Literal["levant", "linear"] = "levant"
    """The paper's sliding-mode differentiator, or a linear second-order one."""
    differentiator_margin: float = 3.0
    """Safety factor on the Lipschitz bounds of the Levant differentiator."""
    linear_cutoff_hz: float = 30.0
    """Bandwidth of the linear differentiator."""
    y0: float = 0.0
    """Initial estimate (absolute, m); the paper starts from 0."""
    tolerance_m: float = 5e-4
    """Self-check: residual beyond uncertainty + this is a fault."""

    def with_(self, **changes: Any) -> CheckConfig:
        return replace(self, **changes)


@dataclass
class CheckReport:
    """What a finished (or aborted) check found."""

    check_id: str
    aid: str
    kind: CheckKind
    outcome: Outcome
    reason: str
    y_hat_m: float | None
    uncertainty_m: float | None
    sensor_kind: str
    sensor_value_m: float | None
    offset_m: float | None
    residual_m: float | None
    max_abs_force_n: float
    max_displacement_m: float
    duration_s: float
    converged_at_s: float | None
    counters: dict[str, int]
    trace: dict[str, list[float]]

    @classmethod
    def aborted(
        cls, check_id: str, aid: str, kind: CheckKind, sensor_kind: str, reason: str
    ) -> CheckReport:
        """A check that ended before it drove the valves (no window, bad description, ...)."""
        return cls(
            check_id=check_id,
            aid=aid,
            kind=kind,
            outcome=Outcome.ABORTED,
            reason=reason,
            y_hat_m=None,
            uncertainty_m=None,
            sensor_kind=sensor_kind,
            sensor_value_m=None,
            offset_m=None,
            residual_m=None,
            max_abs_force_n=0.0,
            max_displacement_m=0.0,
            duration_s=0.0,
            converged_at_s=None,
            counters={},
            trace={},
        )

    def summary(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k != "trace"}
        d["outcome"] = self.outcome.value
        return d


def _ramp(p0: float, p1: float, rate: float) -> tuple[float, float]:
    """(duration, peak-rate) of a half-cosine ramp from p0 to p1 with peak slope ``rate``."""
    dur = math.pi * abs(p1 - p0) / (2.0 * rate)
    return dur, rate


class StandstillCheck:
    """One check of one actuator (pure: samples in, commands out)."""

    def __init__(
        self,
        params: ActuatorParams,
        config: CheckConfig,
        check_id: str,
        kind: CheckKind = "self_check",
    ) -> None:
        self.params = params
        self.config = config
        self.check_id = check_id
        self.kind = kind
        self.model = ZeroSpeedModel.from_params(params)
        self.norm = Normalisation.for_excitation(self.model, config.excitation)
        self.observer = PaperObserver(self.model, config.gains, self.norm, y0=config.y0)
        self.pycnometer: PycnometerEstimator | EKFEstimator | None = None
        if config.estimator == "ekf":
            self.pycnometer = EKFEstimator(self.model, config.ekf, y0=config.y0)
        elif config.estimator == "pycnometer":
            self.pycnometer = PycnometerEstimator(
                self.model,
                config.pycnometer,
                y0=config.y0,
                temperature_k=params.gas.supply_temperature_k,
            )
        self._q_prev = (0.0, 0.0)
        self._period_index = 0
        self._batch_from = -1
        self._cmd_seqs: deque[int] = deque(maxlen=2)
        self.valve_p = ValveModel(params.valve_p)
        self.valve_n = ValveModel(params.valve_n)
        ex = config.excitation
        fs = params.sample_rate_hz
        dt = 1.0 / fs
        # Derivative bounds (Lipschitz constants of the differentiated signals):
        # p_T: |p̈_T| ≈ A ω² on the sine plus the ramp's curvature; F: C1 times its slew.
        l_pt = config.differentiator_margin * max(ex.amplitude_pa * ex.omega_rad_s**2, 1e6)
        l_f = config.differentiator_margin * max(
            params.cylinder.piston_area_m2 * ex.amplitude_pa * ex.omega_rad_s**2, 1e5
        )
        self.diff_f: Differentiator
        self.diff_pt: Differentiator
        if config.differentiator == "linear":
            wc = 2.0 * math.pi * config.linear_cutoff_hz
            self.diff_f = LinearDifferentiator(wc)
            self.diff_pt = LinearDifferentiator(wc)
        else:
            self.diff_f = LevantDifferentiator.from_bounds(l_f, sample_period=dt)
            self.diff_pt = LevantDifferentiator.from_bounds(l_pt, sample_period=dt)
        self.phase = Phase.BASELINE
        self.outcome: Outcome | None = None
        self.reason = ""
        self.counters = {
            "samples": 0,
            "dropped_nonfinite": 0,
            "dropped_out_of_range": 0,
            "dropped_out_of_order": 0,
            "lost_samples": 0,
            "commands": 0,
            "governor_samples": 0,
            "limited_samples": 0,
        }
        self.trace: dict[str, list[float]] = {k: [] for k in TRACE_FIELDS}
        self._t0: float | None = None
        self._last_t: float | None = None
        self._last_seq: int | None = None
        self._bad_run = 0
        self._base_f: list[float] = []
        self._base_pt: list[float] = []
        self._base_pos: list[float] = []
        self.f0 = 0.0
        self.p_t0 = 0.0
        self.pos0: float | None = None
        self.position: float | None = None
        self._last_pos_t: float | None = None
        self.max_abs_df = 0.0
        self.max_disp = 0.0
        self._tau = 0.0  # trajectory time (slowed by the governor)
        self._phase_t0 = 0.0
        self._ramp_dur = 0.0
        self._unobs_since: float | None = None
        self._hist: deque[tuple[float, float]] = deque()
        self.converged_at: float | None = None
        self._settle_end: float | None = None
        self._settle_vals: list[float] = []
        self._excite_end_tau: float | None = None
        self.y_final: float | None = None
        self.u95: float | None = None
        self._started_excite_t = 0.0
        self._exit_at_tau: float | None = None
        self._crit_avg = 0.0

    # ------------------------------------------------------------------ inputs
    @property
    def finished(self) -> bool:
        return self.phase in (Phase.DONE, Phase.ABORTED)

    @property
    def elapsed_s(self) -> float:
        if self._t0 is None or self._last_t is None:
            return 0.0
        return self._last_t - self._t0

    def on_position(self, sample: PositionSample) -> None:
        v = sample.value
        if not (isinstance(v, float) and math.isfinite(v) and math.isfinite(sample.t)):
            self.counters["dropped_nonfinite"] += 1
            return
        self.position = v
        self._last_pos_t = sample.t
        g = self.config.guards
        if (
            g.enforce
            and self._last_t is not None
            and not self.finished
            and sample.t - self._last_t > g.max_gap_s
        ):
            self.abort(f"stale: no pressure sample for {(sample.t - self._last_t) * 1e3:.0f} ms")
            return
        if self.pos0 is not None and self.phase not in (Phase.DONE, Phase.ABORTED):
            disp = abs(v - self.pos0)
            self.max_disp = max(self.max_disp, disp)
            if g.enforce and disp > g.motion_threshold_m:
                self.abort(f"motion: the position sensor moved {disp * 1e6:.1f} µm")

    def on_window(self, granted: bool) -> None:
        if not granted and not self.finished:
            self.abort("window revoked by the plant")

    def command_superseded(self, cmd: ValveCommand) -> None:
        """The runner replaced ``cmd`` by a newer command before sending it (it fell behind
        the samples); the valves kept the previous command, so the estimator must too."""
        self.counters["superseded"] = self.counters.get("superseded", 0) + 1
        if (
            self.pycnometer is not None
            and len(self._cmd_seqs) == 2
            and self._cmd_seqs[0] == cmd.seq
        ):
            self.pycnometer.supersede_previous()

    def abort(self, reason: str) -> None:
        if self.finished:
            return
        self.phase = Phase.ABORTED
        self.outcome = Outcome.ABORTED
        self.reason = reason

    def _valid(self, s: PressureSample) -> bool:
        ok_num = all(isinstance(x, float) and math.isfinite(x) for x in (s.t, s.p_p, s.p_n))
        if not ok_num:
            self.counters["dropped_nonfinite"] += 1
            return False
        top = 2.0 * self.params.supply_pressure_pa
        if not (0.0 < s.p_p < top and 0.0 < s.p_n < top):
            self.counters["dropped_out_of_range"] += 1
            return False
        if self._last_t is not None and (
            s.t <= self._last_t or (self._last_seq is not None and s.seq <= self._last_seq)
        ):
            self.counters["dropped_out_of_order"] += 1
            return False
        return True

    def on_pressure(self, s: PressureSample) -> ValveCommand | None:
        """Process one pressure sample; return the valve command answering it (or None)."""
        if self.finished:
            return None
        if not self._valid(s):
            self._bad_run += 1
            if self._bad_run > self.config.guards.max_bad_samples:
                self.abort(f"{self._bad_run} consecutive bad pressure samples")
            return None
        self._bad_run = 0
        g = self.config.guards
        dt = 0.0
        if self._last_t is not None:
            dt = s.t - self._last_t
            if self._last_seq is not None and s.seq > self._last_seq + 1:
                self.counters["lost_samples"] += s.seq - self._last_seq - 1
            if dt > g.max_gap_s:
                self._last_t, self._last_seq = s.t, s.seq
                self.abort(f"stale: {dt * 1e3:.0f} ms gap in the pressure samples")
                return None
        else:
            self._t0 = s.t
        self._last_t, self._last_seq = s.t, s.seq
        self.counters["samples"] += 1
        if self._t0 is not None and s.t - self._t0 > g.timeout_s:
            self.abort(f"timeout: not finished after {g.timeout_s:.1f} s")
            return None
        if (
            self._last_pos_t is not None
            and s.t - self._last_pos_t > g.position_timeout_s
            and g.enforce
        ) or (self._last_pos_t is None and self.elapsed_s > g.position_timeout_s):
            self.abort("stale: no position sample for too long")
            return None

        c = self.params.cylinder
        force = c.piston_area_m2 * (s.p_p - s.p_n)  # eq. 4
        p_t = 0.5 * (s.p_p + s.p_n)  # eq. 13
        if dt == 0.0:
            self.diff_f.reset(force, s.t)
            self.diff_pt.reset(p_t, s.t)
            dforce, dpt = 0.0, 0.0
        else:
            dforce = self.diff_f.update(force, s.t)
            dpt = self.diff_pt.update(p_t, s.t)

        if self.phase is Phase.BASELINE:
            return self._baseline(s, force, p_t, dforce, dpt)

        z1 = force - self.f0
        self.max_abs_df = max(self.max_abs_df, abs(z1))
        bound = c.static_friction_min_n
        predicted = abs(z1) + abs(dforce) * g.force_horizon_s
        if g.enforce and predicted > g.force_abort_fraction * bound:
            self.abort(
                f"force: |F - F0| = {abs(z1):.0f} N, heading for {predicted:.0f} N within "
                f"{g.force_horizon_s * 1e3:.0f} ms, beyond {g.force_abort_fraction:.0%} of the "
                f"stiction bound {bound:.0f} N"
            )
            return None

        # Trajectory time advances at rate `speed` (the excitation governor slows it).
        speed = 1.0
        if g.governor:
            lo, hi = g.governor_start_fraction * bound, g.governor_stop_fraction * bound
            if abs(z1) > lo:
                speed = max(0.0, 1.0 - (abs(z1) - lo) / max(hi - lo, 1e-9))
                self.counters["governor_samples"] += 1
        self._tau += speed * dt
        p_d, dp_d = self._trajectory()
        dp_d *= speed
        z2 = p_t - p_d

        # Estimate ŷ from what the previous commands produced (frozen once final).
        if self.phase is Phase.RESTORE and self.y_final is not None:
            y_hat, crit, crit_n = self.y_final, 0.0, 0.0
        elif self.pycnometer is not None:
            y_hat = self.pycnometer.update(dt, s.p_p, s.p_n)
            qa_prev, qt_prev = self._q_prev
            crit = qa_prev * qa_prev - qt_prev * qt_prev
            crit_n = crit / self.norm.flow_kg_s**2
        else:
            step = self.observer.update(dt, dforce, dpt, z1, z2, dp_d)  # eq. 50 / 58
            y_hat, crit, crit_n = step.y_hat, step.criterion, step.criterion_n
        if self.phase in (Phase.PRESSURISE, Phase.EXCITE):
            a = min(1.0, dt / 0.05)  # 50 ms average of |q̂_A² − q̂_T²|
            self._crit_avg += a * (abs(crit) - self._crit_avg)
            self._watch_observability(s.t, math.sqrt(self._crit_avg) * self.model.b2)
            if self.finished:
                return None
        # Control law (eqs. 48, 49) and the inverse A-T transform at ŷ (eq. 24).
        q_a, q_t = control_law(z1, z2, dp_d, self.config.gains, self.model)
        if g.enforce:
            # Safety limiter: while ŷ may be wrong, pressurising leaks into the force
            # (eq. 26); throttle q̂_T as the force margin shrinks.
            room = max(0.0, 1.0 - abs(z1) / (g.force_abort_fraction * bound))
            q_lim = g.max_pressurisation_rate_pa_s * room / self.model.b2
            if abs(q_t) > q_lim:
                q_t = math.copysign(q_lim, q_t)
                self.counters["limited_samples"] += 1
        self.observer.push_flows(q_a, q_t)
        self._q_prev = (q_a, q_t)
        cmd = self._command(s, q_a, q_t)
        self._record(s, force, p_t, p_d, y_hat, crit_n, dforce, dpt, cmd)
        self._advance_phase(s.t, y_hat)
        if self.phase is Phase.DONE:
            return None
        return cmd

    # ----------------------------------------------------------------- phases
    def _baseline(
        self, s: PressureSample, force: float, p_t: float, dforce: float, dpt: float
    ) -> ValveCommand | None:
        self._base_f.append(force)
        self._base_pt.append(p_t)
        if self.position is not None:
            self._base_pos.append(self.position)
        cmd = self._command(s, 0.0, 0.0, hold=True)
        self._record(s, force, p_t, p_t, self.y_hat, 0.0, dforce, dpt, cmd)
        if self.elapsed_s >= self.config.baseline_s:
            if not self._base_pos:
                self.abort("no position sample during the baseline")
                return None
            n = len(self._base_f)
            self.f0 = sum(self._base_f) / n
            self.p_t0 = sum(self._base_pt) / n
            self.pos0 = sum(self._base_pos) / len(self._base_pos)
            if self.pycnometer is not None:
                self.pycnometer.start(s.p_p, s.p_n)
            ex = self.config.excitation
            self._phase_t0 = s.t
            self._tau = 0.0
            if ex.ramp_rate_pa_s is None:
                self._ramp_dur = 0.0
                self.phase = Phase.EXCITE
                self._started_excite_t = s.t
            else:
                self._ramp_dur, _ = _ramp(self.p_t0, ex.a0_pa, ex.ramp_rate_pa_s)
                self.phase = Phase.PRESSURISE
        return cmd

    def _trajectory(self) -> tuple[float, float]:
        """(p_T^d, dp_T^d/dτ) at trajectory time τ."""
        ex = self.config.excitation
        tau = self._tau
        if self.phase is Phase.PRESSURISE:
            if self._ramp_dur <= 0.0:
                return ex.a0_pa, 0.0
            x = min(tau / self._ramp_dur, 1.0)
            dp = ex.a0_pa - self.p_t0
            return (
                self.p_t0 + dp * 0.5 * (1.0 - math.cos(math.pi * x)),
                dp * 0.5 * math.pi / self._ramp_dur * math.sin(math.pi * x),
            )
        if self.phase is Phase.EXCITE:
            te = tau - self._ramp_dur
            w = ex.omega_rad_s
            return ex.a0_pa + ex.amplitude_pa * math.sin(w * te), ex.amplitude_pa * w * math.cos(
                w * te
            )
        if self.phase is Phase.RESTORE:
            te = tau - (self._excite_end_tau or tau)
            dur = self._restore_dur
            if dur <= 0.0:
                return self.p_t0, 0.0
            x = min(te / dur, 1.0)
            dp = self.p_t0 - ex.a0_pa
            return (
                ex.a0_pa + dp * 0.5 * (1.0 - math.cos(math.pi * x)),
                dp * 0.5 * math.pi / dur * math.sin(math.pi * x),
            )
        return self.p_t0, 0.0

    def _watch_observability(self, t: float, rate: float) -> None:
        g = self.config.guards
        if rate < g.observability_min_rate_pa_s:
            if self._unobs_since is None:
                self._unobs_since = t
            elif g.enforce and t - self._unobs_since > g.observability_timeout_s:
                self.abort(
                    f"observability lost: B2·√|q̂_A² − q̂_T²| stayed below "
                    f"{g.observability_min_rate_pa_s:.0f} Pa/s for {t - self._unobs_since:.2f} s"
                    " (eq. 41)"
                )
        else:
            self._unobs_since = None

    def _advance_phase(self, t: float, y_hat: float) -> None:
        cfg, ex = self.config, self.config.excitation
        if self.phase is Phase.PRESSURISE and self._tau >= self._ramp_dur:
            self.phase = Phase.EXCITE
            self._started_excite_t = t
        if self.phase is Phase.EXCITE:
            period = ex.period_s
            excite_t = t - self._started_excite_t
            self._hist.append((t, y_hat))
            while self._hist and self._hist[0][0] < t - period:
                self._hist.popleft()
            idx = int((self._tau - self._ramp_dur) / period)
            if idx > self._period_index:
                self._period_index = idx
                if self.pycnometer is not None:
                    self.pycnometer.end_period()
                    if self._batch_from == idx:
                        self.pycnometer.discard_periods()  # batches start after convergence
            if self.converged_at is None and excite_t >= cfg.min_excite_s:
                ys = [y for _, y in self._hist]
                if max(ys) - min(ys) <= cfg.convergence_band_m:
                    self.converged_at = t
                    if self.pycnometer is not None:
                        # whole periods only: from the next boundary, settle_periods of them
                        self._batch_from = idx + 1
                        t_next = (idx + 1) * period - (self._tau - self._ramp_dur)
                        self._settle_end = t + t_next + cfg.settle_periods * period - 1e-9
                    else:
                        self._settle_end = t + cfg.settle_periods * period
            if self._settle_end is not None and t <= self._settle_end:
                self._settle_vals.append(y_hat)
            done_settle = self._settle_end is not None and t > self._settle_end
            timed_out = excite_t >= cfg.max_excite_s
            if self._exit_at_tau is None and (
                (cfg.stop_on_convergence and done_settle) or timed_out
            ):
                self._finish_estimate()
                if self.converged_at is None and cfg.stop_on_convergence and cfg.guards.enforce:
                    self.abort(
                        f"not converged: ŷ still moving after {cfg.max_excite_s:.1f} s "
                        "of excitation"
                    )
                    return
                # Leave the sine at the end of a whole period, where p_T^d = A0.
                te = self._tau - self._ramp_dur
                self._exit_at_tau = self._ramp_dur + math.ceil(te / period) * period
            if self._exit_at_tau is not None and self._tau >= self._exit_at_tau:
                self._start_restore()
        elif self.phase is Phase.RESTORE:
            if self._tau - (self._excite_end_tau or 0.0) >= self._restore_dur + 0.05:
                self.phase = Phase.DONE
                self._finalise()

    def _finish_estimate(self) -> None:
        if self.pycnometer is not None:
            iv = self.pycnometer.interval()
            if iv is not None:
                self.y_final, self.u95 = iv
                return
        vals = self._settle_vals or [y for _, y in self._hist]
        self.y_final = sum(vals) / len(vals)
        spread = (max(vals) - min(vals)) / 2.0 if len(vals) > 1 else 0.0
        self.u95 = math.hypot(spread, self.config.systematic_uncertainty_m)

    def _start_restore(self) -> None:
        self._excite_end_tau = self._exit_at_tau if self._exit_at_tau is not None else self._tau
        if self.config.restore:
            a0 = self.config.excitation.a0_pa
            # Restore starts from wherever the sine is; ramp from its current value.
            self._restore_dur, _ = _ramp(a0, self.p_t0, self.config.restore_rate_pa_s)
            self.phase = Phase.RESTORE
        else:
            self.phase = Phase.DONE
            self._finalise()

    _restore_dur = 0.0

    def _finalise(self) -> None:
        self.outcome = Outcome.OK  # refined by evaluation against the sensor

    # ---------------------------------------------------------------- outputs
    def _command(
        self, s: PressureSample, q_a: float, q_t: float, hold: bool = False
    ) -> ValveCommand:
        if hold:
            q_p = q_n = 0.0
        else:
            y_c = self.y_hat_centred
            m = self.model
            q_p = (m.v0 + m.s * y_c) * (q_a + q_t) / (2.0 * m.v0)  # eq. 24
            q_n = (m.v0 - m.s * y_c) * (q_t - q_a) / (2.0 * m.v0)
        u_p = self.valve_p.command(q_p, s.p_p)
        u_n = self.valve_n.command(q_n, s.p_n)
        if self.pycnometer is not None:
            # the flows the table says these (possibly saturated) commands give
            self.pycnometer.push_flows(self.valve_p.flow(u_p, s.p_p), self.valve_n.flow(u_n, s.p_n))
        self.counters["commands"] += 1
        self._cmd_seqs.append(s.seq)
        return ValveCommand(
            t=s.t,
            seq=s.seq,
            u_p=u_p,
            u_n=u_n,
            valid_for_s=self.config.valid_for_periods / self.params.sample_rate_hz,
        )

    @property
    def y_hat(self) -> float:
        """The active estimate ŷ (absolute, m)."""
        if self.phase is Phase.RESTORE and self.y_final is not None:
            return self.y_final
        return self.pycnometer.y_hat if self.pycnometer is not None else self.observer.y_hat

    @property
    def y_hat_centred(self) -> float:
        if self.phase is Phase.RESTORE and self.y_final is not None:
            return self.y_final - self.model.y_c
        if self.pycnometer is not None:
            return self.pycnometer.y_hat_centred
        return self.observer.y_hat_centred

    def _record(
        self,
        s: PressureSample,
        force: float,
        p_t: float,
        p_d: float,
        y_hat: float,
        crit: float,
        dforce: float,
        dpt: float,
        cmd: ValveCommand,
    ) -> None:
        tr = self.trace
        tr["t"].append(s.t)
        tr["p_p"].append(s.p_p)
        tr["p_n"].append(s.p_n)
        tr["force_n"].append(force)
        tr["p_t"].append(p_t)
        tr["p_t_d"].append(p_d)
        tr["y_hat"].append(y_hat)
        tr["criterion_n"].append(crit)
        tr["dforce_dt"].append(dforce)
        tr["dpt_dt"].append(dpt)
        tr["u_p"].append(cmd.u_p)
        tr["u_n"].append(cmd.u_n)
        tr["position"].append(self.position if self.position is not None else math.nan)
        tr["phase"].append(float(PHASE_CODES[self.phase]))

    def report(self) -> CheckReport:
        """The check's result, comparing the estimate with the position sensor."""
        sensor_kind = self.params.position_sensor.kind
        outcome = self.outcome or Outcome.ABORTED
        reason = self.reason if outcome is Outcome.ABORTED else ""
        if self.outcome is None:
            reason = "check did not finish"
        y_hat = self.y_final
        u95 = self.u95
        offset = residual = None
        sensor = self.pos0
        if outcome is not Outcome.ABORTED and y_hat is not None and u95 is not None:
            if sensor is None:
                outcome, reason = Outcome.ABORTED, "no position sensor value"
            elif sensor_kind == "incremental":
                offset = y_hat - sensor  # absolute = value + offset
            else:
                residual = sensor - y_hat
                limit = u95 + self.config.tolerance_m
                if abs(residual) > limit:
                    outcome = Outcome.FAULT
                    reason = (
                        f"residual {residual * 1e3:+.3f} mm beyond ±{limit * 1e3:.3f} mm "
                        "(uncertainty + tolerance)"
                    )
        return CheckReport(
            check_id=self.check_id,
            aid=self.params.aid,
            kind=self.kind,
            outcome=outcome,
            reason=reason,
            y_hat_m=y_hat if outcome is not Outcome.ABORTED else self.y_hat,
            uncertainty_m=u95 if outcome is not Outcome.ABORTED else None,
            sensor_kind=sensor_kind,
            sensor_value_m=sensor,
            offset_m=offset,
            residual_m=residual,
            max_abs_force_n=self.max_abs_df,
            max_displacement_m=self.max_disp,
            duration_s=self.elapsed_s,
            converged_at_s=(self.converged_at - self._t0)
            if self.converged_at is not None and self._t0 is not None
            else None,
            counters=dict(self.counters),
            trace=self.trace,
        )
