"""Check settings: the guards and everything else a check needs besides the description."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Literal

from ..ekf import EKFSettings
from ..estimator import PycnometerSettings, ValidityLimits
from ..observer import ExcitationSettings, ObserverGains

__all__ = ["GuardSettings", "CheckConfig"]


@dataclass(frozen=True)
class GuardSettings:
    """Standstill guards (all in plant time).

    The force guards act on the **margin** (PROTOCOL.md v1.1, paper eq. 23 generalised):
    friction already carries the part of the window-start force F0 that no external
    load balances, so ``|F − F0|`` may use only
    ``margin = static_friction_min_n − |F0 + load_n|``.
    """

    force_abort_fraction: float = 0.9
    """Abort when |F − F0| (predicted over ``force_horizon_s``) exceeds this fraction of
    the margin."""
    governor_start_fraction: float = 0.35
    """Slow the excitation down linearly from this fraction of the margin ..."""
    governor_stop_fraction: float = 0.7
    """... to a standstill of the trajectory at this fraction."""
    governor: bool = True
    min_margin_n: float = 40.0
    """Refuse the check when the margin is below this: too little room for a useful
    excitation (the project's check needs ≈ 40 N of force ripple at most, ``docs``)."""
    restore_force_fraction: float = 0.97
    """During the controlled restore after an abort, stop driving (release at once) when
    |F − F0| exceeds this fraction of the margin."""
    outlier_force_n: float = 25.0
    """A pressure sample whose force is this far off its one-step prediction is held back
    until the next sample confirms it (a lone outlier is dropped, never acted on)."""
    outlier_pressure_pa: float = 2.0e4
    """The same for the mean pressure p_T, Pa (a chamber moves ≲ 0.2 bar per ms under the
    valves' full flow)."""
    motion_threshold_m: float = 5e-6
    """Abort when the position sensor moves more than this from its baseline value (on two
    samples in a row: one alone is held as a suspect)."""
    max_gap_s: float = 0.05
    """Abort when the plant clock jumps by more than this between two pressure samples."""
    max_bad_samples: int = 20
    """Abort after this many consecutive malformed / non-finite / out-of-range samples."""
    max_conflicting_samples: int = 2
    """A pressure sample whose ``seq`` the check has already taken, with other values, is a
    second source on the key (a forgery; the real one may have been the one dropped):
    counted and dropped; the check aborts (released at once, its pressures in doubt) on
    the next one beyond this many."""
    position_timeout_s: float = 0.5
    """Abort when the position sensor has been silent this long."""
    observability_min_rate_pa_s: float = 1.0e5
    """Unobservable (eq. 41) while B2·√|q̂_A² − q̂_T²| is below this rate, Pa/s: the
    excitation then moves p_T slower than the sensor noise can resolve."""
    max_pressurisation_rate_pa_s: float = 2.0e6
    """Safety limiter on q̂_T: |B2·q̂_T| may not exceed this rate, scaled down linearly to
    0 as |F − F0| approaches ``force_abort_fraction`` of the margin (with ``enforce``)."""
    force_horizon_s: float = 0.005
    """The force guard looks ahead: it trips on |F − F0| + |dF/dt|·horizon."""
    observability_timeout_s: float = 0.5
    """Abort when unobservable this long while the observer should be converging."""
    timeout_s: float = 15.0
    """Abort when the check has run this long (plant time) without finishing."""
    enforce: bool = True
    """False only for experiments that must see what an unguarded law does (benchmarks)."""
    consistency: bool = True
    """The flow-consistency guard (:class:`~.guards.FlowConsistency`): abort when, over the
    last two excitation periods, the force loop feeds an active flow the measured force
    does not show beyond what the description's stated quality explains: ``sensor:`` (a
    pressure reading drifting under the loop; released at once), or ``model invalid``
    when the chambers also answer the excitation differently (a valve off its table)."""
    consistency_sigma: float = 4.0
    """The description's stated standard uncertainties (valve null flows and gains, dead
    volumes, sensor drift and span) and the sensor noise enter the consistency guard's
    allowance at this many σ."""
    window_confirm_s: float = 1.5
    """A lone revocation (``granted: false`` once, mid-check) is believed when the next
    window message says so too, or the piston moves, or no window message says the window
    is granted within this long (PROTOCOL.md: window messages at ≥ 1 Hz); until then the
    check goes on but cannot end ok. A ``granted: true`` next drops it as an outlier."""
    arrest: bool = True
    """On a motion abort that runs the controlled restore, push the force against the
    motion until the piston stops (:class:`~.guards.Arrest`), then restore and release;
    without it the restore stops at the next sample that shows the motion, and the
    plant's hand-back lets a sliding piston slide on."""
    arrest_rate_n_s: float = 2000.0
    """Ramp rate of the arrest's force offset."""
    arrest_fraction: float = 0.6
    """The arrest's offset stays within this fraction of the margin (below
    ``restore_force_fraction`` with the force guard's look-ahead)."""
    arrest_still_s: float = 0.02
    """The piston is still once it stays within ``motion_threshold_m`` this long."""
    doubt_ratio: float = 0.3
    """A check that ends on motion while the consistency guard's last |φ| is above this
    fraction of its allowance gets no controlled restore (only the ``arrest``, with p_T
    held where it is; released at once without it): the pressures do not follow the
    flows, and a restore driven by a drifting reading would push the true force further
    out (on 30 seeded 20 kPa/s drifts on calibrated datasheet
    plants, such restores slid 9 pistons by 0.4–11 mm within 1 s). A check that ends
    ``model_invalid`` is always released at once (``machine._NO_RESTORE_INVALID``)."""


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
    baseline_hold: Literal["open", "closed"] = "open"
    """How the baseline holds the chambers: ``open``, zero commanded flow through the
    inverse valve model (the paper's preliminary state); ``closed``, the control law
    (eqs. 48, 49) holding the force and the mean pressure at their values so far. A real
    valve's flow at its table's zero-flow command is not zero (null offset, lap): in a
    dead volume of a few cm³ at an end stop that fills a chamber by several bar per
    second, so the open hold lets the force run away before the check has begun."""
    blind_speed: float = 1.0
    """Until the pycnometer has an estimate of its own (its first least-squares solution),
    the trajectory runs at this fraction of its speed and the loop at the hold's gains
    (``baseline_hold_gain``): 1 leaves the check as the paper runs it."""
    baseline_hold_gain: float = 0.15
    """The closed hold's gains are C1, C2 times this: at ŷ = y0 the small chamber's loop
    gain is off by V̂/V (×15 at an end stop), which the low gains keep stable."""
    min_excite_s: float = 0.5
    max_excite_s: float = 8.0
    stop_on_convergence: bool = True
    convergence_band_m: float = 2e-4
    """Converged when ŷ stays within this band (max − min) over one excitation period."""
    settle_periods: int = 2
    """Periods averaged after convergence for the final estimate."""
    restore: bool = True
    restore_rate_pa_s: float = 8.0e5
    abort_restore: bool = True
    """On an abort while the data still flows, first bring p_T back to the window's start
    with the force held at F0 (the controlled restore), then release."""
    abort_restore_rate_pa_s: float = 6.0e5
    """Peak rate of the restore ramp after an abort."""
    abort_restore_max_s: float = 2.0
    """Time bound of the restore after an abort (plant time); then release regardless."""
    systematic_uncertainty_m: float = 1.5e-4
    """Model-error floor of the 95 % interval (valve table, thermal model), m."""
    valid_for_periods: float = 20.0
    """Valve command deadline in sample periods (within ``valid_for_max_s``)."""
    valid_for_max_s: float = 20e-3
    """The deadline is never longer than this (but at least two sample periods), s.

    It bounds the delay a command can have and still drive the valves: 20 ms at 1 kHz, and
    not 100 ms at 200 Hz. A shorter bound (8 ms, inside the full-gain force loop's delay
    margin of ≈ 10 ms) stops the slides of checks answered 12-17 ms late from the first
    sample (``tests/service/test_behind_from_start.py``), but it was not kept: under a
    random delay of up to 15 ms on every message the commands past 8 ms are dropped where
    the service cannot see it, and the force left its margin (129 N of 119) where 20 ms
    ends on the validity gate at ≤ 50 N (``docs/performance.md``)."""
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
    validity: ValidityLimits = field(default_factory=ValidityLimits)
    """The model-validity gate of the pycnometer (with ``pycnometer.detrend``): a check
    whose data the model does not explain ends aborted with the reason code
    ``model_invalid`` (never ok, never a sensor fault)."""
    leak_check: bool = True
    """Estimate each chamber's leak (pycnometer with ``detrend``)."""
    leak_limit_l_min: float = 1.0
    """Leak fault limit, l/min (ANR) at the check's mean pressure: a chamber whose leak
    estimate exceeds this and its own 95 % uncertainty is flagged."""

    def with_(self, **changes: Any) -> CheckConfig:
        return replace(self, **changes)
