"""A standstill check as a pure state machine over samples.

Samples go in (:meth:`StandstillCheck.on_pressure`, :meth:`on_position`,
:meth:`on_window`), valve commands come out; no clock but the plant's ``t``,
no I/O. The phases::

    BASELINE ─▶ PRESSURISE ─▶ EXCITE ─▶ RESTORE ─▶ DONE
        │            └───────────┴──▶ RESTORE (aborting) ─▶ ABORTED
        └───────────────────────────────────────────────────▶ ABORTED

* BASELINE: hold the chamber masses (zero flow through the inverse valve
  model) and record F0, p_T0 and the position sensor's value; then the force
  margin ``static_friction_min_n − |F0 + load_n|`` (:mod:`.guards`): below
  ``min_margin_n`` the check is refused.
* PRESSURISE: ramp p_T^d from p_T0 to A0 (paper: straight to eq. 57).
* EXCITE: p_T^d = A0 + A sin(ωt) (eq. 57) until converged (or for a fixed time).
* RESTORE: ramp p_T^d back to p_T0 with the force held at F0, then finish.

Standstill guards, checked on every sample: |F − F0| below a fraction of the
margin (eq. 23 generalised), no motion on the position sensor, no gap in the
plant clock longer than ``max_gap_s``, no run of bad samples, observability
(eq. 41) not lost for longer than ``observability_timeout_s``, the window
still granted, the check within its time budget; and during the excitation the
pressures consistent with the commanded flows (eq. 1: a pressure sensor the force
loop follows, :class:`~.guards.FlowConsistency`; a ``sensor:`` abort releases at once).

An abort while the data still flows (force, motion, observability, timeout,
overload, cancel) runs the **controlled restore** first: the outcome is
decided (ABORTED), p_T^d ramps from the measured p_T back to p_T0 with the
force held at F0 and ŷ frozen, within ``abort_restore_max_s``; then the check
is finished and the runner releases. When the data is gone (a gap, stale or
bad samples, the window revoked) it is finished at once.

On a **motion** (the abort's, or one seen during the restore) the restore also
**arrests** the piston (:class:`~.guards.Arrest`): the force reference ramps
against the motion, within ``arrest_fraction`` of the margin, until the position
sensor shows it still; then the restore ends. When the pressures no longer follow
the commanded flows (``doubt_ratio``), the arrest holds p_T where it is instead of
restoring it.
"""

from __future__ import annotations

import math
from array import array
from collections import deque
from dataclasses import replace

from ..differentiator import Differentiator, LevantDifferentiator, LinearDifferentiator
from ..ekf import EKFEstimator
from ..estimator import DescriptionQuality, LeakEstimate, PycnometerEstimator
from ..observer import Normalisation, PaperObserver, ZeroSpeedModel, control_law
from ..params import ActuatorParams
from ..types import CheckKind, Outcome, Phase, PositionSample, PressureSample, ValveCommand
from ..valve_model import ValveModel
from .config import CheckConfig
from .guards import (
    BELIEVED,
    HELD,
    WITHIN,
    Arrest,
    FlowConsistency,
    PositionEvidence,
    flow_consistency,
    force_margin,
    force_trip,
    governor_speed,
    limit_pressurisation,
)
from .report import PHASE_CODES, TRACE_FIELDS, CheckReport
from .trajectory import half_cosine, ramp_duration, sine, two_level_sine

__all__ = ["StandstillCheck"]

_RESTORE_SETTLE_S = 0.05
"""The restore holds p_T0 this long after its ramp before the check finishes."""
_DP_SENS = 1.0e3  # Pa: the step of the tables' ∂q/∂p (the sensors' offsets in the budget)
_SEQ_RING = 64
"""Samples remembered by ``seq`` to tell a second source from a duplicate."""
_POS_AHEAD_PAIR_S = 0.1
"""Two position samples ahead of the pressure stream say it stopped only when they follow
each other within this long (PROTOCOL.md: positions at ≥ 50 Hz)."""
_NO_RESTORE_INVALID = (
    "released at once: the model does not explain the pressures, so no restore on them"
)
"""Why a check that ends "model invalid" lets go without the controlled restore: the
restore would follow the very readings the model does not explain (a drifting sensor
looks so), and one driven by a drifting reading pushes the true force out (on 30 seeded
20 kPa/s drifts on uncalibrated datasheet plants such restores slid 13 pistons by
0.4-15 mm within 1 s; released at once, 29 of 30 stay put). The adapter's own hand-back
(PROTOCOL.md) takes the chambers back."""
# module-level aliases: an enum member lookup costs more than a global on the hot path
_BASELINE, _PRESSURISE, _EXCITE = Phase.BASELINE, Phase.PRESSURISE, Phase.EXCITE
_RESTORE, _DONE, _ABORTED = Phase.RESTORE, Phase.DONE, Phase.ABORTED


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
        self.observer: PaperObserver | None = None
        self.estimator: PycnometerEstimator | EKFEstimator | None = None
        """The active estimator unless it is the paper's observer (``observer``)."""
        if config.estimator == "ekf":
            self.estimator = EKFEstimator(self.model, config.ekf, y0=config.y0)
        elif config.estimator == "pycnometer":
            self.estimator = PycnometerEstimator(
                self.model,
                config.pycnometer,
                y0=config.y0,
                temperature_k=params.gas.supply_temperature_k,
                quality=DescriptionQuality.from_params(params),
                wall_perimeter_m=(
                    params.cylinder.wall_perimeter_m if params.cylinder.bore_m else None
                ),
                gas_r=params.gas.r_j_per_kg_k,
            )
        else:
            self.observer = PaperObserver(self.model, config.gains, self.norm, y0=config.y0)
        est = self.estimator
        self._sensitive = (
            est if isinstance(est, PycnometerEstimator) and est.wants_sensitivity else None
        )
        self._q_prev = (0.0, 0.0)
        g = config.gains
        self._hold_gains = replace(
            g, c1=g.c1 * config.baseline_hold_gain, c2=g.c2 * config.baseline_hold_gain
        )
        self._period_index = 0
        self._batch_from = -1
        self._cmd_seqs: deque[int] = deque(maxlen=2)
        self.valve_p = ValveModel(params.valve_p)
        self.valve_n = ValveModel(params.valve_n)
        self._area = params.cylinder.piston_area_m2
        self._top = 2.0 * params.supply_pressure_pa
        h = params.cylinder.half_stroke_m
        self._pos_limit = h * (2.25 if params.position_sensor.kind == "incremental" else 1.25)
        """|value| beyond this is no reading of this stroke (incremental: the power-up zero
        lies within the stroke, so |value| ≤ 2h; absolute: ≤ h), with a quarter stroke to
        spare for a sensor's bias (a fault the check reports, not drops)."""
        self._fs = params.sample_rate_hz
        self._taken: list[PressureSample | None] = [None] * _SEQ_RING
        """The last ``_SEQ_RING`` samples taken, by ``seq % _SEQ_RING``: a later sample with a
        taken ``seq`` and other values is a second source (``conflicting_samples``)."""
        self.reaction_s = 0.0
        """How late the answers to the samples reach the valves now, s (the runner says:
        its lateness, recent peaks kept); the force guard looks this far ahead."""
        self.consistency: FlowConsistency | None = flow_consistency(params, config)
        """The flow-consistency guard (:class:`~.guards.FlowConsistency`), when enabled."""
        period = 1.0 / params.sample_rate_hz
        self._valid_for = max(
            min(config.valid_for_periods * period, config.valid_for_max_s), 2.0 * period
        )
        ex = config.excitation
        fs = params.sample_rate_hz
        dt = 1.0 / fs
        # Derivative bounds (Lipschitz constants of the differentiated signals):
        # p_T: |p̈_T| ≈ A ω² on the sine plus the ramp's curvature; F: C1 times its slew.
        l_pt = config.differentiator_margin * max(ex.peak_amplitude_pa * ex.omega_rad_s**2, 1e6)
        l_f = config.differentiator_margin * max(
            params.cylinder.piston_area_m2 * ex.peak_amplitude_pa * ex.omega_rad_s**2, 1e5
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
        self.phase = _BASELINE
        self.finished = False
        """The check has ended (DONE or ABORTED); the runner then releases."""
        self.outcome: Outcome | None = None
        self.reason = ""
        self.reason_code: str | None = None
        self.refused = False
        self.budget: dict[str, object] = {}
        self.validity: dict[str, object] = {}
        self.leak: dict[str, object] = {}
        self._excited = False
        self.counters = {
            "samples": 0,
            "dropped_nonfinite": 0,
            "dropped_out_of_range": 0,
            "dropped_out_of_order": 0,
            "conflicting_samples": 0,
            "lost_samples": 0,
            "commands": 0,
            "governor_samples": 0,
            "limited_samples": 0,
            "superseded": 0,
            "suspect_samples": 0,
            "held_samples": 0,
            "dropped_outliers": 0,
            "dropped_position_out_of_order": 0,
            "dropped_position_out_of_range": 0,
            "dropped_position_ahead": 0,
            "dropped_position_outlier": 0,
            "suspect_position": 0,
            "suspect_window": 0,
            "dropped_window_outlier": 0,
            "dropped_window_out_of_range": 0,
            "blind_samples": 0,
        }
        # float arrays, not lists: no float object per value, nothing for the collector to
        # walk, and the history takes them as they are (the buffer protocol)
        self.trace: dict[str, array[float]] = {k: array("d") for k in TRACE_FIELDS}
        self._t0: float | None = None
        self._last_t: float | None = None
        self._last_seq: int | None = None
        self.rebases = 0
        """Times the check forgot its first sample (a forged one): the driver restarts the
        clock it judges lateness by."""
        self._bad_run = 0
        self._base_f: list[float] = []
        self._base_pt: list[float] = []
        self._base_pp: list[float] = []
        self._base_pn: list[float] = []
        self._base_pos: list[float] = []
        self.f0 = 0.0
        self.p_t0 = 0.0
        self.load_n: float | None = None
        self._loads: tuple[float, float] | None = None
        """The lowest and highest load declared during the baseline."""
        self._load_limit = params.max_pneumatic_force_n + params.cylinder.static_friction_min_n
        """A declared load beyond the largest pneumatic force plus friction cannot stand
        still: the window message is dropped (``dropped_window_out_of_range``)."""
        self.margin = params.cylinder.static_friction_min_n
        """Force margin of the guards (the whole bound until the baseline has F0)."""
        self.pos0: float | None = None
        self.position: float | None = None
        self._last_pos_t: float | None = None
        self.max_abs_df = 0.0
        self.max_disp = 0.0
        self._tau = 0.0  # trajectory time (slowed by the governor)
        self._ramp_dur = 0.0
        self._unobs_since: float | None = None
        self._hist: deque[tuple[float, float]] = deque()
        self._hmax: deque[tuple[float, float]] = deque()
        self._hmin: deque[tuple[float, float]] = deque()
        self.converged_at: float | None = None
        self._settle_end: float | None = None
        self._settle_vals: list[float] = []
        self.y_final: float | None = None
        self.u95: float | None = None
        self._started_excite_t = 0.0
        self._exit_at_tau: float | None = None
        self._switch_te: float | None = None
        """A two-level check: the excitation time at which the estimate stage's amplitude
        blends in (None: still in the leak stage, or one level)."""
        self._stage_leak: LeakEstimate | None = None
        """A two-level check's leak, from its leak stage."""
        self._crit_avg = 0.0
        # restore (after success, or after an abort while the data still flows)
        self._restore_tau0 = 0.0
        self._restore_t0 = 0.0
        self._restore_from = 0.0
        self._restore_to = 0.0
        self._restore_dur = 0.0
        self._restore_rate = config.restore_rate_pa_s
        self._aborting = False
        self._abort_t: float | None = None
        self._y_frozen: float | None = None
        self.restore_info: dict[str, object] = {}
        self._live: tuple[float, float, float, float, float, str] | None = None
        self._force = 0.0
        self._p_t = 0.0
        self._slope_f = 0.0
        self._slope_pt = 0.0
        self._pending: tuple[PressureSample, bool] | None = None
        self._rebase: tuple[PressureSample, bool] | None = None
        """A sample that contradicts the check's first, held to see whether the next agrees
        with it (:meth:`_rebase_on`)."""
        self._pos_evidence = PositionEvidence(config.guards.motion_threshold_m)
        """Position samples are believed on two in a row (:class:`~.guards.PositionEvidence`)."""
        self._pos_ahead_t: float | None = None
        """Plant time of the last position sample ahead of the pressure stream, while no
        sample in time came after it."""
        self._arrest: Arrest | None = None
        """After a motion abort: the force pushed against the motion (``guards.arrest``)."""
        self._pos_ref: float | None = None
        """Before pos0: the position two samples in a row agree on (what the baseline takes)."""
        self._revoked_at: float | None = None
        """Plant time of a lone revocation not yet confirmed (``guards.window_confirm_s``)."""

    # ------------------------------------------------------------------ inputs
    def _set_phase(self, phase: Phase) -> None:
        self.phase = phase
        self.finished = phase is _DONE or phase is _ABORTED

    @property
    def last_t(self) -> float | None:
        """Plant time of the newest pressure sample the check accepted."""
        return self._last_t

    @property
    def aborting(self) -> bool:
        """The outcome is decided (aborted) and the controlled restore is running."""
        return self._aborting

    @property
    def elapsed_s(self) -> float:
        if self._t0 is None or self._last_t is None:
            return 0.0
        return self._last_t - self._t0

    def on_position(self, sample: PositionSample) -> None:
        """A position sample: held to the pressure stream's rules (finite, in time order,
        not ahead of the plant clock), and a motion needs two samples to be believed."""
        v, t = sample.value, sample.t
        c = self.counters
        if not (isinstance(v, float) and math.isfinite(v) and math.isfinite(t)):
            c["dropped_nonfinite"] += 1
            return
        if not -self._pos_limit <= v <= self._pos_limit:
            c["dropped_position_out_of_range"] += 1
            return
        g = self.config.guards
        if (self._last_pos_t is not None and t <= self._last_pos_t) or (
            self._last_t is not None and t < self._last_t - g.position_timeout_s
        ):
            c["dropped_position_out_of_order"] += 1  # (or stale against the plant clock)
            return
        if self._last_t is not None and t - self._last_t > g.max_gap_s and not self.finished:
            # ahead of the pressure stream: a forged or stale-clock sample, or the pressure
            # stream has stopped; two in a row that follow each other say the latter
            prev, self._pos_ahead_t = self._pos_ahead_t, t
            c["dropped_position_ahead"] += 1
            if g.enforce and prev is not None and 0.0 < t - prev <= _POS_AHEAD_PAIR_S:
                self.abort(
                    f"stale: no pressure sample for {(t - self._last_t) * 1e3:.0f} ms",
                    restore=False,
                )
            return
        self._pos_ahead_t = None
        arrest = self._arrest
        if arrest is not None and not self.finished:
            # the motion is known: follow it (to push against it), never abort on it again
            arrest.on_position(t, v)
            if self.pos0 is not None:
                self.max_disp = max(self.max_disp, abs(v - self.pos0))
            self.position = v
            self._last_pos_t = t
            return
        if self.pos0 is None and not self.finished and g.enforce:
            if not self._believed_before_pos0(t, v):
                return
        if self.pos0 is not None and not self.finished:
            disp = abs(v - self.pos0)
            verdict = self._judge_position(self.pos0, v) if g.enforce else WITHIN
            if verdict == HELD:
                c["suspect_position"] += 1
                return
            if verdict == BELIEVED:
                agreed = self._pos_evidence.agreed
                v_prev = agreed if agreed is not None else v
                self.position = v
                self._last_pos_t = t
                self.max_disp = max(self.max_disp, disp)
                why = f"motion: the position sensor moved {disp * 1e6:.1f} µm"
                if self._revoked_at is not None:
                    # the plant revoked the window and the piston moves: it is the plant's
                    self.abort(f"window revoked by the plant ({why})", restore=False)
                    return
                if self._aborting and g.arrest:
                    # during an abort's restore: push against it rather than let go
                    self.reason += f"; {why} during the restore"
                else:
                    self._abort_unless_in_doubt(why)
                self._start_arrest(t, v, v_prev)
                return
            self.max_disp = max(self.max_disp, disp)
        self.position = v
        self._last_pos_t = t

    def _positions_meet_the_clock(self, t: float) -> None:
        """At the first pressure sample (plant time ``t``): positions taken before it that
        do not keep the plant's clock (stale, or ahead by more than ``max_gap_s``) were
        forged or stale; they are forgotten, so none of them decides the baseline."""
        g, lp = self.config.guards, self._last_pos_t
        if lp is None or t - g.position_timeout_s <= lp <= t + g.max_gap_s:
            return
        key = "dropped_position_ahead" if lp > t else "dropped_position_out_of_order"
        self.counters[key] += 1
        self._last_pos_t = self.position = self._pos_ref = None
        self._pos_evidence.forget()

    def _judge_position(self, ref: float | None, v: float) -> int:
        """:meth:`PositionEvidence.judge`, counting a held reading not confirmed."""
        ev = self._pos_evidence
        had = ev.held is not None
        verdict = ev.judge(ref, v)
        if had and verdict != BELIEVED:
            self.counters["dropped_position_outlier"] += 1
        return verdict

    def _believed_before_pos0(self, t: float, v: float) -> bool:
        """Before the baseline has its position pos0, a sample is believed when it agrees
        with the reference (two samples in a row within ``motion_threshold_m``, or beyond it
        on the same side): a lone forged reading never enters pos0. Before the grant the
        reference follows a piston the plant moved; once the pressures flow (granted), a
        believed move is a motion (an abort); a sample not believed is held as the suspect.
        Returns whether ``v`` is believed (it then becomes the position)."""
        ref = self._pos_ref
        verdict = self._judge_position(ref, v)
        if verdict == WITHIN:
            if self._last_t is None:
                self._pos_ref = v
            return True
        if verdict == HELD:
            if ref is not None:  # (the first sample is only the reference's first half)
                self.counters["suspect_position"] += 1
            return False
        if ref is None or self._last_t is None:
            self._pos_ref = v  # the reference, or a piston the plant moved before the grant
            return True
        self.position = v
        self._last_pos_t = t
        self.abort(
            f"motion: the position sensor moved {abs(v - ref) * 1e6:.1f} µm during the baseline"
        )
        return False

    def on_window(
        self, granted: bool, load_n: float | None = None, t: float | None = None
    ) -> None:
        """A window message: the grant state and the plant's declared load (v1.1).

        A revocation is believed on a second window message that says so, on motion, or
        when none says the window is granted within ``guards.window_confirm_s``; a lone
        one followed by a grant is dropped and counted (no single message decides)."""
        if load_n is not None and abs(load_n) > self._load_limit:
            self.counters["dropped_window_out_of_range"] += 1  # no cylinder holds it
            return
        if not granted:
            if self.finished:
                return
            g = self.config.guards
            if self._revoked_at is None and g.enforce and g.window_confirm_s > 0.0:
                self._revoked_at = t if t is not None else (self._last_t or 0.0)
                self.counters["suspect_window"] += 1
                return
            self.abort("window revoked by the plant", restore=False)
            return
        if self._revoked_at is not None:
            self._revoked_at = None
            self.counters["dropped_window_outlier"] += 1
        if self.phase is _BASELINE and load_n is not None:
            # the least favourable of the loads declared during the baseline decides the
            # margin (baseline end): a forged load can only narrow it
            lo, hi = self._loads or (load_n, load_n)
            self._loads = (min(lo, load_n), max(hi, load_n))
            self.load_n = load_n

    def command_superseded(self, cmd: ValveCommand) -> None:
        """The runner replaced ``cmd`` by a newer command before sending it (it fell behind
        the samples); the valves kept the previous command, so the estimator must too."""
        self.counters["superseded"] += 1
        if self.consistency is not None and len(self._cmd_seqs) == 2 and (
            self._cmd_seqs[0] == cmd.seq
        ):
            self.consistency.supersede_previous()
        est = self.estimator
        if est is not None and len(self._cmd_seqs) == 2 and self._cmd_seqs[0] == cmd.seq:
            est.supersede_previous()

    def _abort_unless_in_doubt(self, reason: str) -> None:
        """Abort (on motion) with the controlled restore, unless the pressures no longer
        follow the commanded flows (the consistency guard's last |φ| above ``doubt_ratio``
        of its allowance): a reading may be drifting, and a restore driven by it would push
        the true force further out; then release at once."""
        fc = self.consistency
        g = self.config.guards
        if fc is not None and fc.allowed > 0.0 and abs(fc.phi) > g.doubt_ratio * fc.allowed:
            doubt = (
                f"the pressures do not follow the flows (|φ| at "
                f"{abs(fc.phi) / fc.allowed:.0%} of its allowance), so no restore on them"
            )
            if g.arrest and g.enforce and self.phase in (_PRESSURISE, _EXCITE, _RESTORE):
                # the piston slides on the true force: stop it on the position sensor,
                # holding p_T where it is, then let go
                self.abort(
                    f"{reason}; {doubt}: arrested on the position sensor, then released",
                    hold_p_t=True,
                )
                return
            self.abort(f"{reason}; released at once: {doubt}", restore=False)
        else:
            self.abort(reason)

    def _start_arrest(self, t: float, v: float, v_prev: float) -> None:
        """After a motion abort whose controlled restore runs: push against the motion (the
        way the last two samples went: a piston the air springs carry back is heading for
        its start)."""
        g = self.config.guards
        if not (g.arrest and g.enforce and self._aborting and not self.finished):
            return
        if self.pos0 is None or self._arrest is not None:
            return
        self._arrest = Arrest(
            direction=1.0 if (v - v_prev if v != v_prev else v - self.pos0) > 0.0 else -1.0,
            ref_t=t,
            ref_y=v,
            threshold_m=g.motion_threshold_m,
            still_s=g.arrest_still_s,
            limit_n=g.arrest_fraction * self.margin,
            rate_n_s=g.arrest_rate_n_s,
        )
        self.restore_info["arrest"] = self._arrest.info()

    def abort(self, reason: str, restore: bool | None = None, hold_p_t: bool = False) -> None:
        """End the check as ABORTED with ``reason``.

        Parameters
        ----------
        reason : str
            Why, in words.
        restore : bool, optional
            Run the controlled restore first (the data still flows). None: when the
            configuration allows it and the check has driven the chambers away from
            their window-start state. False: finish at once (the data is gone).
        hold_p_t : bool
            The restore holds p_T where it is rather than bringing it back to p_T0 (its
            ``kind`` is ``arrest``: the pressures are in doubt, only the arrest runs).
        """
        if self.finished:
            return
        if self._aborting:
            # a second breach while restoring: stop driving at once
            self._set_phase(_ABORTED)
            self.reason = f"{self.reason}; restore stopped: {reason}"
            self.restore_info.update(completed=False, stopped_by=reason)
            if self._arrest is not None:
                self.restore_info["arrest"] = self._arrest.info()
            return
        if self._revoked_at is not None and not reason.startswith("window revoked"):
            # a revocation, then anything wrong: the adapter ignores commands since (the
            # pressures no longer follow them), so no restore either
            reason = f"window revoked by the plant (then {reason})"
            restore, self.reason_code = False, None
        self.outcome = Outcome.ABORTED
        self.reason = reason
        drove = self.phase in (_PRESSURISE, _EXCITE, _RESTORE)
        if restore is None:
            restore = self.config.abort_restore and self.config.guards.enforce
        if drove and restore and self._last_t is not None:
            self._aborting = True
            self._abort_t = self._last_t
            self._y_frozen = self._clamped_y(self.y_hat)
            rate = self.config.abort_restore_rate_pa_s
            self._start_restore(self._p_t, rate, self._p_t if hold_p_t else None)
            kind = "arrest" if hold_p_t else "controlled"
            self.restore_info = {"kind": kind, "completed": False}
            return
        self._set_phase(_ABORTED)
        self.restore_info = (
            {"kind": "immediate", "completed": False} if drove else {"kind": "not_needed"}
        )

    def _clamped_y(self, y: float) -> float:
        h = self.params.cylinder.half_stroke_m
        return min(max(y, -h), h)

    def _valid(self, s: PressureSample) -> bool:
        t, p_p, p_n = s.t, s.p_p, s.p_n
        isf, fin = isinstance, math.isfinite
        if not (
            isf(t, float) and isf(p_p, float) and isf(p_n, float)
            and fin(t) and fin(p_p) and fin(p_n)
        ):
            self.counters["dropped_nonfinite"] += 1
            return False
        top = self._top
        if not (0.0 < p_p < top and 0.0 < p_n < top):
            self.counters["dropped_out_of_range"] += 1
            return False
        if self._last_t is not None and (
            t <= self._last_t or (self._last_seq is not None and s.seq <= self._last_seq)
        ):
            taken = self._taken[s.seq % _SEQ_RING]
            if taken is not None and taken.seq == s.seq and taken != s:
                self._conflict()
            else:
                self.counters["dropped_out_of_order"] += 1
            return False
        return True

    def _conflict(self) -> None:
        """Two samples with one ``seq`` and other values: one of them is forged."""
        c = self.counters
        c["conflicting_samples"] += 1
        n = c["conflicting_samples"]
        if n > self.config.guards.max_conflicting_samples and self.config.guards.enforce:
            if not self._aborting:
                self.reason_code = "integrity"
            self.abort(
                f"integrity: {n} pressure samples arrived twice with other values (a second "
                "source publishes on the pressure key: the readings are in doubt)",
                restore=False,
            )

    def on_pressure(self, s: PressureSample, held: bool = False) -> ValveCommand | None:
        """Process one pressure sample; return the valve command answering it (or None).

        ``held``: the valves were holding the chambers over this sample (no unexpired
        command reached them: the runner fell behind, PROTOCOL.md's deadline), so the
        estimator integrates zero flow for it whatever command is computed.

        No single sample decides anything: one that jumps away from the trend (a gap in
        the plant clock, a ``seq`` jump the clock does not explain, or a force or mean
        pressure off its one-step prediction by more than ``outlier_*``) is held back. If
        the next sample is on the old trend, the held one was a lone outlier: dropped and
        counted, never acted on. If the next one is off the trend too and follows on from
        the held one, the change is real: both are processed in order (the guards judge
        them) and only the newer command goes out; if it does not follow on, it is held
        in turn. The decision costs one sample period. The check's first sample has no
        trend: two later ones that contradict it and follow on from each other make it
        the outlier (:meth:`_rebase_on`). A sample that reuses a taken ``seq`` with other
        values is a second source (``max_conflicting_samples``)."""
        if self.finished:
            return None
        if self._rebase is not None or self.counters["samples"] == 1:
            done, cmd = self._rebase_on(s, held)
            if done:
                return cmd
        if not self._valid(s):
            self._bad_run += 1
            if self._bad_run > self.config.guards.max_bad_samples:
                self.abort(f"{self._bad_run} consecutive bad pressure samples", restore=False)
            return None
        self._bad_run = 0
        if self._last_t is None or not self.config.guards.enforce:
            return self._step(s, held)
        pend = self._pending
        if not self._suspect(s):
            if pend is not None:
                self._pending = None
                self.counters["dropped_outliers"] += 1
            return self._step(s, held)
        if pend is None:
            self._pending = (s, held)
            self.counters["suspect_samples"] += 1
            return None
        p = pend[0]
        if s.t == p.t or s.seq == p.seq:
            if s == p:
                self.counters["dropped_out_of_order"] += 1  # the held one again: a duplicate
            else:
                self._pending = None  # neither can be trusted
                self._conflict()
            return None
        if not self._follows(p, s):
            # not a new trend either: the held one was a lone outlier, this one is held next
            self._pending = (s, held)
            self.counters["dropped_outliers"] += 1
            self.counters["suspect_samples"] += 1
            return None
        self._pending = None  # two in a row: the change is real
        return self._step_both(pend, (s, held))

    def _step_both(
        self, a: tuple[PressureSample, bool], b: tuple[PressureSample, bool]
    ) -> ValveCommand | None:
        """Two samples believed together, in plant-time order (one may have overtaken the
        other on the wire); only the newer command goes out."""
        older, newer = (a, b) if a[0].t < b[0].t else (b, a)
        first = self._step(*older)
        if self.finished:
            return None
        second = self._step(*newer)
        if first is not None and second is not None:
            self.command_superseded(first)
        return second

    def _contradicts_first(self, s: PressureSample) -> bool:
        """``s`` is out of order against the check's only sample so far, and no repeat of
        it: that first sample had no trend to be judged by, so it may be the outlier."""
        lt, ls = self._last_t, self._last_seq
        return (
            lt is not None
            and ls is not None
            and self.counters["samples"] == 1
            and self.config.guards.enforce
            and (s.t <= lt or s.seq <= ls)
            and s.t != lt
            and s.seq != ls
        )

    def _rebase_on(self, s: PressureSample, held: bool) -> tuple[bool, ValveCommand | None]:
        """Two samples that contradict the check's first and follow on from each other say
        the first was a lone outlier (a forged clock or ``seq``, which would have put every
        real sample out of order): it is forgotten and the two start the check. Returns
        (handled, the command)."""
        cand = self._rebase
        if not self._contradicts_first(s):
            if cand is not None:  # the first stood: the one held against it was the outlier
                self._rebase = None
                self.counters["dropped_out_of_order"] += 1
            return False, None
        if cand is None or not self._follows(cand[0], s):
            if cand is not None:
                self.counters["dropped_out_of_order"] += 1
            self._rebase = (s, held)
            return True, None
        self._rebase = None
        self._forget_first()
        self.counters["dropped_outliers"] += 1
        return True, self._step_both(cand, (s, held))

    def _forget_first(self) -> None:
        """Undo the check's only sample (its baseline's first row)."""
        self.rebases += 1
        if self._last_seq is not None:
            self._taken[self._last_seq % _SEQ_RING] = None
        self._last_t = self._last_seq = self._t0 = None
        for rows in (self._base_f, self._base_pt, self._base_pp, self._base_pn, self._base_pos):
            rows.clear()
        for col in self.trace.values():
            del col[:]
        self.counters["samples"] = 0
        self._slope_f = self._slope_pt = 0.0

    def _seq_jump(self, dseq: int, dt: float) -> bool:
        """``seq`` advanced further than the plant time ``dt`` explains (lost samples advance
        both): a forged ``seq`` would make every later sample read as out of order."""
        return dseq > 2 + 1.5 * dt * self._fs

    def _follows(self, p: PressureSample, s: PressureSample) -> bool:
        """``s`` and the held ``p`` (both off the old trend, in either order: one may have
        overtaken the other on the wire) follow each other: a new trend, not two unrelated
        outliers."""
        g = self.config.guards
        a, b = (p, s) if p.t < s.t else (s, p)
        dt = b.t - a.t
        if not 0.0 < dt <= g.max_gap_s or not 0 < b.seq - a.seq or self._seq_jump(
            b.seq - a.seq, dt
        ):
            return False
        df = self._area * ((s.p_p - s.p_n) - (p.p_p - p.p_n))
        dpt = 0.5 * ((s.p_p + s.p_n) - (p.p_p + p.p_n))
        return abs(df) <= g.outlier_force_n and abs(dpt) <= g.outlier_pressure_pa

    def _suspect(self, s: PressureSample) -> bool:
        g = self.config.guards
        last_t = self._last_t
        assert last_t is not None
        dt = s.t - last_t
        if dt > g.max_gap_s:
            return True
        if self._last_seq is not None and self._seq_jump(s.seq - self._last_seq, dt):
            return True
        force = self._area * (s.p_p - s.p_n)
        p_t = 0.5 * (s.p_p + s.p_n)
        # one-step prediction from the last two accepted samples
        f_pred = self._force + self._slope_f * dt
        pt_pred = self._p_t + self._slope_pt * dt
        return abs(force - f_pred) > g.outlier_force_n or abs(p_t - pt_pred) > g.outlier_pressure_pa

    def _step(self, s: PressureSample, held: bool = False) -> ValveCommand | None:
        if held:
            self.counters["held_samples"] += 1
        g = self.config.guards
        dt = 0.0
        if self._last_t is not None:
            dt = s.t - self._last_t
            if self._last_seq is not None and s.seq > self._last_seq + 1:
                self.counters["lost_samples"] += s.seq - self._last_seq - 1
            if dt > g.max_gap_s:
                self._last_t, self._last_seq = s.t, s.seq
                self.abort(f"stale: {dt * 1e3:.0f} ms gap in the pressure samples", restore=False)
                return None
        else:
            self._t0 = s.t
            self._positions_meet_the_clock(s.t)
        self._last_t, self._last_seq = s.t, s.seq
        self._taken[s.seq % _SEQ_RING] = s
        self.counters["samples"] += 1
        if self._t0 is not None and s.t - self._t0 > g.timeout_s and not self._aborting:
            self.abort(f"timeout: not finished after {g.timeout_s:.1f} s")
            if self.finished:
                return None
        if (
            self._last_pos_t is not None
            and s.t - self._last_pos_t > g.position_timeout_s
            and g.enforce
        ) or (self._last_pos_t is None and self.elapsed_s > g.position_timeout_s):
            self.abort("stale: no position sample for too long", restore=False)
            return None
        if self._revoked_at is not None and s.t - self._revoked_at > g.window_confirm_s:
            self.abort(
                f"window revoked by the plant (not granted again within "
                f"{g.window_confirm_s:.1f} s)",
                restore=False,
            )
            return None

        force = self._area * (s.p_p - s.p_n)  # eq. 4
        p_t = 0.5 * (s.p_p + s.p_n)  # eq. 13
        if dt > 0.0:
            self._slope_f = (force - self._force) / dt
            self._slope_pt = (p_t - self._p_t) / dt
        self._force, self._p_t = force, p_t
        if dt == 0.0:
            self.diff_f.reset(force, s.t)
            self.diff_pt.reset(p_t, s.t)
            dforce, dpt = 0.0, 0.0
        else:
            dforce = self.diff_f.update(force, s.t)
            dpt = self.diff_pt.update(p_t, s.t)

        if self.phase is _BASELINE:
            return self._baseline(s, force, p_t, dforce, dpt, held)

        z1 = force - self.f0
        az1 = abs(z1)
        if az1 > self.max_abs_df:
            self.max_abs_df = az1
        margin = self.margin
        if g.enforce:
            fraction = g.restore_force_fraction if self._aborting else g.force_abort_fraction
            why = force_trip(z1, dforce, margin, g, fraction, self.reaction_s)
            if why is not None:
                self.abort(why)
                if self.finished:
                    return None
                z1 = force - self.f0

        # After a motion abort the loop holds F0 + df, df pushing against the motion.
        arrest = self._arrest
        z1c = z1 if arrest is None or self.finished else z1 - arrest.step(dt)
        # Trajectory time advances at rate `speed` (the excitation governor slows it).
        speed = 1.0
        if g.governor:
            speed = governor_speed(z1c, margin, g)
            if speed < 1.0:
                self.counters["governor_samples"] += 1
        # Until the estimator has seen enough flow to place the piston, ŷ is only y0: the
        # A-T split (eq. 24) and the loop gains may be off by V̂/V, so pressurise gently.
        blind = not self._estimating()
        if blind:
            speed = min(speed, self.config.blind_speed)
            self.counters["blind_samples"] += 1
        self._tau += speed * dt
        p_d, dp_d = self._trajectory()
        dp_d *= speed
        z2 = p_t - p_d

        # Estimate ŷ from what the previous commands produced (frozen once final).
        est = self.estimator
        if self.phase is _RESTORE:
            y_hat, crit, crit_n = self.y_hat, 0.0, 0.0
        elif est is not None:
            y_hat = est.update(dt, s.p_p, s.p_n, held)
            qa_prev, qt_prev = self._q_prev
            crit = qa_prev * qa_prev - qt_prev * qt_prev
            crit_n = crit / self.norm.flow_kg_s**2
        else:
            assert self.observer is not None
            step = self.observer.update(dt, dforce, dpt, z1, z2, dp_d)  # eq. 50 / 58
            y_hat, crit, crit_n = step.y_hat, step.criterion, step.criterion_n
        fc = self.consistency
        if fc is not None and self.phase is _EXCITE and not self._aborting:
            # the pressures against the commanded flows (eq. 1): a sensor the loop follows
            fc.update(s.t, self._tau, dt, speed * dt, s.p_p, s.p_n, y_hat)
            trip = fc.verdict()
            if trip is not None:
                why, code = trip
                self.reason_code = code
                # a sensor in doubt (or a leak it may be), or pressures the model does not
                # explain: never drive on with them (no restore either)
                if code == "model_invalid":
                    self._abort_invalid(why)
                else:
                    self.abort(why, restore=False)
                if self.finished:
                    return None
        if self.phase in (_PRESSURISE, _EXCITE):
            a = min(1.0, dt / 0.05)  # 50 ms average of |q̂_A² − q̂_T²|
            self._crit_avg += a * (abs(crit) - self._crit_avg)
            self._watch_observability(s.t, math.sqrt(self._crit_avg) * self.model.b2)
            if self.finished:
                return None
        # Control law (eqs. 48, 49) and the inverse A-T transform at ŷ (eq. 24).
        q_a, q_t = control_law(
            z1c, z2, dp_d, self._hold_gains if blind else self.config.gains, self.model
        )
        if g.enforce:
            # Safety limiter: while ŷ may be wrong, pressurising leaks into the force
            # (eq. 26); throttle q̂_T as the force margin shrinks.
            q_t, limited = limit_pressurisation(q_t, z1, margin, g, self.model.b2)
            if limited:
                self.counters["limited_samples"] += 1
        if held:  # the chambers held their mass over this sample: no flow
            if self.observer is not None:
                self.observer.push_flows(0.0, 0.0)
            self._q_prev = (0.0, 0.0)
        else:
            if self.observer is not None:
                self.observer.push_flows(q_a, q_t)
            self._q_prev = (q_a, q_t)
        cmd = self._command(s, q_a, q_t, held=held)
        self._record(s, force, p_t, p_d, y_hat, crit_n, dforce, dpt, cmd)
        self._advance_phase(s.t, y_hat, p_t, z1)
        if self.finished:
            return None
        return cmd

    def live(self) -> tuple[float, float, float, float, float, str] | None:
        """(t, ŷ, normalised criterion, F, p_T, phase) of the latest recorded sample."""
        tr = self.trace
        ts = tr["t"]
        if not ts:
            return None
        return (
            ts[-1],
            tr["y_hat"][-1],
            tr["criterion_n"][-1],
            tr["force_n"][-1],
            tr["p_t"][-1],
            self.phase.value,
        )

    # ----------------------------------------------------------------- phases
    def _baseline(
        self,
        s: PressureSample,
        force: float,
        p_t: float,
        dforce: float,
        dpt: float,
        held: bool = False,
    ) -> ValveCommand | None:
        self._base_f.append(force)
        self._base_pt.append(p_t)
        self._base_pp.append(s.p_p)
        self._base_pn.append(s.p_n)
        if self.position is not None:
            self._base_pos.append(self.position)
        if self.config.baseline_hold == "closed" and not held:
            # hold F and p_T at their means so far with the control law (eqs. 48, 49)
            nb = len(self._base_f)
            z1 = force - sum(self._base_f) / nb
            z2 = p_t - sum(self._base_pt) / nb
            q_a, q_t = control_law(z1, z2, 0.0, self._hold_gains, self.model)
            cmd = self._command(s, q_a, q_t)
        else:
            cmd = self._command(s, 0.0, 0.0, hold=True, held=held)
        self._record(s, force, p_t, p_t, self.y_hat, 0.0, dforce, dpt, cmd)
        if self.elapsed_s >= self.config.baseline_s:
            if not self._base_pos:
                c = self.counters
                seen = sum(c[k] for k in c if k.startswith("dropped_position_")) + (
                    self._pos_evidence.held is not None
                )
                self.abort(
                    "no position sample during the baseline"
                    if not seen
                    else f"no position sample believed during the baseline ({seen} seen, "
                    "none confirmed by the next)"
                )
                return None
            n = len(self._base_f)
            self.f0 = sum(self._base_f) / n
            self.p_t0 = sum(self._base_pt) / n
            self.pos0 = sum(self._base_pos) / len(self._base_pos)
            g = self.config.guards
            f_s = self.params.cylinder.static_friction_min_n
            if self._loads is not None:
                lo, hi = self._loads
                self.load_n = lo if abs(self.f0 + lo) >= abs(self.f0 + hi) else hi
            self.margin = force_margin(f_s, self.f0, self.load_n)
            if g.enforce and self.margin < g.min_margin_n:
                load = (
                    f"{self.load_n:+.0f} N declared"
                    if self.load_n is not None
                    else "none declared (friction carries all of F0)"
                )
                self.refused = True
                self.abort(
                    f"refused: force margin {self.margin:.0f} N is below the "
                    f"{g.min_margin_n:.0f} N a useful excitation needs (static friction "
                    f"{f_s:.0f} N, F0 = {self.f0:+.0f} N, load {load})",
                    restore=False,
                )
                return None
            est = self.estimator
            sig = _baseline_sigma(self._base_pp, self._base_pn)
            if isinstance(est, EKFEstimator) and self.config.ekf.measure_pressure_sigma:
                if sig is not None:
                    est.set_pressure_sigma(sig)
            if self.consistency is not None and sig is not None:
                self.consistency.noise_pa = sig
            if est is not None:
                est.start(s.p_p, s.p_n)
            ex = self.config.excitation
            self._tau = 0.0
            if ex.ramp_rate_pa_s is None:
                self._ramp_dur = 0.0
                self._set_phase(_EXCITE)
                self._started_excite_t = s.t
            else:
                self._ramp_dur = ramp_duration(self.p_t0, ex.a0_pa, ex.ramp_rate_pa_s)
                self._set_phase(_PRESSURISE)
            self._excited = True
        return cmd

    def _trajectory(self) -> tuple[float, float]:
        """(p_T^d, dp_T^d/dτ) at trajectory time τ."""
        ex = self.config.excitation
        tau = self._tau
        if self.phase is _PRESSURISE:
            return half_cosine(self.p_t0, ex.a0_pa, self._ramp_dur, tau)
        if self.phase is _EXCITE:
            if self._switch_te is None:  # one level, or still the leak stage
                return sine(ex.a0_pa, ex.amplitude_pa, ex.omega_rad_s, tau - self._ramp_dur)
            return two_level_sine(
                ex.a0_pa,
                ex.amplitude_pa,
                ex.estimate_amplitude_pa or ex.amplitude_pa,
                ex.omega_rad_s,
                tau - self._ramp_dur,
                self._switch_te,
            )
        if self.phase is _RESTORE:
            return half_cosine(
                self._restore_from, self._restore_to, self._restore_dur, tau - self._restore_tau0
            )
        return self.p_t0, 0.0

    def _estimating(self) -> bool:
        """The estimator has an estimate of its own (not only y0); always for the paper's
        observer and the EKF, and unless ``blind_speed`` is 1."""
        est = self.estimator
        if self.config.blind_speed >= 1.0 or not isinstance(est, PycnometerEstimator):
            return True
        return est.estimating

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

    def _advance_phase(self, t: float, y_hat: float, p_t: float, z1: float) -> None:
        cfg, ex = self.config, self.config.excitation
        if self.phase is _PRESSURISE and self._tau >= self._ramp_dur:
            self._set_phase(_EXCITE)
            self._started_excite_t = t
        if self.phase is _EXCITE:
            period = ex.period_s
            excite_t = t - self._started_excite_t
            hist, hmax, hmin = self._hist, self._hmax, self._hmin
            hist.append((t, y_hat))
            # monotone deques: the window's max and min in O(1) per sample
            while hmax and hmax[-1][1] <= y_hat:
                hmax.pop()
            hmax.append((t, y_hat))
            while hmin and hmin[-1][1] >= y_hat:
                hmin.pop()
            hmin.append((t, y_hat))
            t_old = t - period
            while hist[0][0] < t_old:
                hist.popleft()
            while hmax[0][0] < t_old:
                hmax.popleft()
            while hmin[0][0] < t_old:
                hmin.popleft()
            idx = int((self._tau - self._ramp_dur) / period)
            est = self.estimator
            if idx > self._period_index:
                self._period_index = idx
                if isinstance(est, PycnometerEstimator):
                    est.end_period()
                    if self._batch_from == idx:
                        est.discard_periods()  # batches start after convergence
            if self.converged_at is None and excite_t >= cfg.min_excite_s:
                if hmax[0][1] - hmin[0][1] <= cfg.convergence_band_m:
                    self.converged_at = t
                    if isinstance(est, PycnometerEstimator):
                        # whole periods only: from the next boundary, settle_periods of them
                        self._batch_from = idx + 1
                        t_next = (idx + 1) * period - (self._tau - self._ramp_dur)
                        self._settle_end = t + t_next + cfg.settle_periods * period - 1e-9
                    else:
                        self._settle_end = t + cfg.settle_periods * period
            if self._settle_end is not None and t <= self._settle_end:
                self._settle_vals.append(y_hat)
            done_settle = self._settle_end is not None and t > self._settle_end
            if isinstance(est, PycnometerEstimator) and self._batch_from >= 0:
                # the batch is whole periods of the trajectory: count them (the governor
                # may stretch a period in plant time)
                done_settle = self._period_index >= self._batch_from + cfg.settle_periods
            timed_out = excite_t >= cfg.max_excite_s
            if (
                done_settle
                and not timed_out
                and ex.two_level
                and self._switch_te is None
                and cfg.stop_on_convergence
                and isinstance(est, PycnometerEstimator)
            ):
                # the leak stage is done: the validity gate on it (a check the model does
                # not explain ends here, as a one-level check would), its leak, then the
                # estimate stage at the larger amplitude, blended in over this period; its
                # batch starts at the next
                if not self._end_leak_stage(est):
                    return
                self._switch_te = self._period_index * period
                self._batch_from = self._period_index + 1
                done_settle = False
            if self._exit_at_tau is None and (
                (cfg.stop_on_convergence and done_settle) or timed_out
            ):
                self._finish_estimate()
                if self._aborting or self.finished:  # the validity gate ended it
                    return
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
                if cfg.restore:
                    self._start_restore(ex.a0_pa, cfg.restore_rate_pa_s)
                    self.restore_info = {"kind": "controlled", "completed": False}
                else:
                    self._set_phase(_DONE)
                    self._finalise()
        elif self.phase is _RESTORE:
            done = self._tau - self._restore_tau0 >= self._restore_dur + _RESTORE_SETTLE_S
            if done and self._revoked_at is not None and not self._aborting:
                done = False  # no ok before the window is known granted: hold p_T0 and F0
            arrest = self._arrest
            if arrest is not None:
                done = done and arrest.still
            over = (
                self._aborting
                and self._abort_t is not None
                and t - self._abort_t > cfg.abort_restore_max_s
            )
            if done or over:
                if arrest is not None:
                    self.restore_info["arrest"] = arrest.info()
                self.restore_info.update(
                    completed=bool(done),
                    duration_s=t - self._restore_t0,
                    p_t_error_pa=p_t - self.p_t0,
                    force_error_n=z1,
                )
                if self._aborting:
                    self._set_phase(_ABORTED)
                    if arrest is not None:
                        self.reason += (
                            f"; arrested: the force pushed back by up to {arrest.peak_n:.0f} N"
                            + ("" if arrest.still else ", the piston still moving")
                        )
                    if not done:
                        self.reason += (
                            f"; restore cut at its {cfg.abort_restore_max_s:.1f} s bound "
                            f"(p_T {(p_t - self.p_t0) / 1e5:+.2f} bar from the start)"
                        )
                else:
                    self._set_phase(_DONE)
                    self._finalise()

    def _finish_estimate(self) -> None:
        est = self.estimator
        if isinstance(est, PycnometerEstimator):
            if est.settings.detrend:
                self._finish_pycnometer(est)
                if self.y_final is not None or self.finished or self._aborting:
                    return
            iv = est.interval()
            if iv is not None:
                self.y_final, self.u95 = iv
                return
        vals = self._settle_vals or [y for _, y in self._hist]
        self.y_final = sum(vals) / len(vals)
        spread = (max(vals) - min(vals)) / 2.0 if len(vals) > 1 else 0.0
        self.u95 = math.hypot(spread, self.config.systematic_uncertainty_m)

    def _end_leak_stage(self, est: PycnometerEstimator) -> bool:
        """A two-level check's leak stage is done: its budget, validity gate and leak check,
        as a one-level check's end (False: the model does not explain it, the check ends)."""
        b = est.budget()
        if b is not None:
            self.budget = b.to_dict()
        self._stage_leak = est.leak()
        return self._gate(est, self._stage_leak if self.config.leak_check else None)

    def _gate(self, est: PycnometerEstimator, leak: LeakEstimate | None) -> bool:
        """The validity gate and the leak check of what ``est`` has seen (False: the model
        does not explain it, and the check ends ``model_invalid``)."""
        v = est.validity(self.config.validity)
        if v is not None:
            self.validity = v.to_dict()
        if leak is not None:
            self.leak = _leak_fields(leak, self.config.leak_limit_l_min)
        if v is not None and not v.valid and self.config.guards.enforce:
            self._abort_invalid(f"model invalid: {v.reason}")
            return False
        return True

    def _abort_invalid(self, why: str) -> None:
        """End ``model_invalid``, released at once (:data:`_NO_RESTORE_INVALID`)."""
        self.reason_code = "model_invalid"
        self.abort(f"{why}; {_NO_RESTORE_INVALID}", restore=False)

    def _finish_pycnometer(self, est: PycnometerEstimator) -> None:
        """The final estimate with its budget, the validity gate and the leak check."""
        b = est.budget()
        if b is None:
            return
        self.budget = b.to_dict()
        lk = None
        if self.config.leak_check:
            lk = self._stage_leak if self._switch_te is not None else est.leak()
        if not self._gate(est, lk):
            return
        self.y_final, self.u95 = b.y_hat_m, b.u95_m

    def _start_restore(self, p_from: float, rate: float, p_to: float | None = None) -> None:
        """Ramp p_T^d from ``p_from`` back to p_T0, or to ``p_to`` (the force held at F0)."""
        self._restore_tau0 = self._tau
        self._restore_t0 = self._last_t if self._last_t is not None else 0.0
        self._restore_from = p_from
        self._restore_to = self.p_t0 if p_to is None else p_to
        self._restore_dur = ramp_duration(p_from, self._restore_to, rate)
        self._set_phase(_RESTORE)

    def _finalise(self) -> None:
        self.outcome = Outcome.OK  # refined by evaluation against the sensor

    # ---------------------------------------------------------------- outputs
    def _command(
        self, s: PressureSample, q_a: float, q_t: float, hold: bool = False, held: bool = False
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
        est, fc = self.estimator, self.consistency
        if est is not None or fc is not None:
            if held:
                f_p = f_n = 0.0
            else:  # the flows the table says these (possibly saturated) commands give
                f_p, f_n = self.valve_p.flow(u_p, s.p_p), self.valve_n.flow(u_n, s.p_n)
            if est is not None:
                est.push_flows(f_p, f_n)
                sens = self._sensitive
                if sens is not None:  # ∂q/∂p of the tables at these commands (budget)
                    if held:
                        sens.push_sensitivity(0.0, 0.0)
                    else:
                        d = _DP_SENS
                        sens.push_sensitivity(
                            (self.valve_p.flow(u_p, s.p_p + d) - f_p) / d,
                            (self.valve_n.flow(u_n, s.p_n + d) - f_n) / d,
                        )
            if fc is not None:
                fc.push_flows(f_p, f_n, held)
        self.counters["commands"] += 1
        self._cmd_seqs.append(s.seq)
        return ValveCommand(t=s.t, seq=s.seq, u_p=u_p, u_n=u_n, valid_for_s=self._valid_for)

    @property
    def y_hat(self) -> float:
        """The active estimate ŷ (absolute, m)."""
        if self.phase is _RESTORE or self.phase is _ABORTED:
            if self.y_final is not None:
                return self.y_final
            if self._y_frozen is not None:
                return self._y_frozen
        if self.estimator is not None:
            return self.estimator.y_hat
        assert self.observer is not None
        return self.observer.y_hat

    @property
    def y_hat_centred(self) -> float:
        if self.phase is _RESTORE:
            return self.y_hat - self.model.y_c
        if self.estimator is not None:
            return self.estimator.y_hat_centred
        assert self.observer is not None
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
        elif not self.finished:
            reason = self.reason or "check did not finish"
            outcome = Outcome.ABORTED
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
        drove = bool(self.trace["t"]) and self.counters["commands"] > 0
        restore = dict(self.restore_info) if self.restore_info else (
            {"kind": "immediate", "completed": False} if drove else {"kind": "not_needed"}
        )
        # Refused: it ended before exciting anything (only held the chambers, or never got
        # its window); it says nothing about the actuator.
        refused = self.refused or (outcome is Outcome.ABORTED and not self._excited)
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
            refused=refused,
            f0_n=self.f0 if self.pos0 is not None else None,
            load_n=self.load_n,
            margin_n=self.margin if self.pos0 is not None else None,
            restore=restore,
            reason_code=self.reason_code if outcome is Outcome.ABORTED else None,
            budget=dict(self.budget),
            validity=dict(self.validity),
            leak=dict(self.leak),
        )


_L_MIN_PER_KG_S = 60.0e3 / 1.185
"""kg/s → l/min (ANR, ISO 8778: ρ0 = 1.185 kg/m³)."""


def _leak_fields(lk: LeakEstimate, limit_l_min: float) -> dict[str, object]:
    """The leak check's result fields (:class:`~service.core.results.LeakCheckResult`), l/min
    ANR: a chamber leaks when its estimate exceeds the limit and its own 95 % half-width."""
    k = _L_MIN_PER_KG_S
    faults = [
        side
        for side, q, u in (
            ("p", lk.leak_p_kg_s, lk.u95_p_kg_s),
            ("n", lk.leak_n_kg_s, lk.u95_n_kg_s),
        )
        if q * k > limit_l_min and q > u
    ]
    return {
        "leak_p_l_min": lk.leak_p_kg_s * k,
        "leak_n_l_min": lk.leak_n_kg_s * k,
        "leak_p_u95_l_min": lk.u95_p_kg_s * k,
        "leak_n_u95_l_min": lk.u95_n_kg_s * k,
        "leak_pressure_p_pa": lk.pressure_pa[0],
        "leak_pressure_n_pa": lk.pressure_pa[1],
        "leak_limit_l_min": limit_l_min,
        "leaking": bool(faults),
        "leaking_chambers": ",".join(faults),
        "leakage": {
            "baseline": lk.baseline,
            "noise95_l_min": [x * k for x in lk.noise95_kg_s],
            "thermal95_l_min": [x * k for x in lk.thermal95_kg_s],
            "valves_sigma_l_min": [x * k for x in lk.valves_kg_s],
            "span_s": lk.span_s,
        },
    }


def _baseline_sigma(pp: list[float], pn: list[float]) -> float | None:
    """One pressure sensor's noise σ from the baseline's held readings (each chamber's
    samples less their least-squares line, pooled); None with too few samples."""
    n = len(pp)
    if n < 10:
        return None
    ts = list(range(n))
    tm = (n - 1) / 2.0
    stt = sum((t - tm) ** 2 for t in ts)
    ss = 0.0
    for xs in (pp, pn):
        xm = sum(xs) / n
        b = sum((t - tm) * (x - xm) for t, x in zip(ts, xs, strict=True)) / stt
        ss += sum((x - xm - b * (t - tm)) ** 2 for t, x in zip(ts, xs, strict=True))
    return math.sqrt(ss / (2 * n - 4))
