"""Named check settings: the paper's Table 2 exactly, and the project's tuning.

``PAPER`` is Table 2 with eq. 57 from activation, as the paper ran it.

``TUNED`` keeps the paper's structure and changes what this bench needs
(reasons in ``docs/estimator.md``):

* C1 10 → 80 s⁻¹: while ŷ is wrong, pressurising leaks into the force at a
  rate ≈ B1·S·V0·ȳ/(V_P V_N)·q̂_T (eq. 26), and the force loop holds it at that
  rate / C1. S/V0 = 36 m⁻¹ here, so C1 = 10 lets |F| reach several hundred
  newtons, far beyond the 120 N stiction bound. Higher C1 holds the force
  lower but, with ŷ wrong, the loop gain is off by V0/V_P(y) (2× at 20 mm) and
  the force ripple grows; 80 s⁻¹ is the compromise measured on this bench.
* a ramp of 6 bar/s peak to A0 instead of the step of eq. 57 from ambient,
  which saturates the valves (q̂_T ≈ C2·2 bar / B2) and pushes the piston;
  the ramp already excites q̂_T, so the observer converges during it.
* the linear 30 Hz differentiator instead of the sliding-mode one: on 300 Pa
  sensor noise it gives a W with a fraction of the noise, and its ≈ 8 ms lag is
  matched by pairing W with the q̂ of 8 samples back (eq. 30).
* λ 2 → 8, and for eq. 50 the Lyapunov weight γ = 0.2: the cross terms of
  eq. 50 act on the force error, which carries sensor noise and ripple.
* an excitation governor that slows the trajectory when |F − F0| exceeds 20 %
  of the stiction bound and stops it at 45 %.
"""

from __future__ import annotations

import math
from dataclasses import replace

from .check import CheckConfig, GuardSettings
from .estimator import PycnometerSettings
from .observer import ExcitationSettings, ObserverForm, ObserverGains

__all__ = ["paper_config", "tuned_config", "project_config", "ekf_config", "preset"]


def paper_config(form: ObserverForm = "eq50") -> CheckConfig:
    """Table 2 exactly: C1 = 10, C2 = 50, λ = 2, A0 = 3 bar, A = 0.5 bar, ω = 6π."""
    return CheckConfig(
        gains=ObserverGains(c1=10.0, c2=50.0, lam=2.0, form=form),
        excitation=ExcitationSettings(a0_pa=3.0e5, amplitude_pa=0.5e5, ramp_rate_pa_s=None),
        guards=GuardSettings(governor=False),
    )


def tuned_config(form: ObserverForm = "eq58") -> CheckConfig:
    """The project's tuning of the paper's observer for the reference bench."""
    return CheckConfig(
        gains=ObserverGains(
            c1=80.0, c2=50.0, lam=8.0, form=form, q_delay_samples=8, lyapunov_weight=0.2
        ),
        excitation=ExcitationSettings(a0_pa=3.0e5, amplitude_pa=0.5e5, ramp_rate_pa_s=6.0e5),
        guards=GuardSettings(
            governor=True, governor_start_fraction=0.2, governor_stop_fraction=0.45
        ),
        differentiator="linear",
        linear_cutoff_hz=30.0,
        convergence_band_m=2.0e-4,
        settle_periods=2,
    )


def project_config() -> CheckConfig:
    """The project's estimator: the two-chamber pycnometer (``estimator.py``) driving the
    paper's control law (eqs. 48, 49) through the A-T transformation.

    The ramp to A0 already pins y down (recursive least squares on the integrated masses);
    from the first whole sine period on, ŷ comes from lock-in demodulation at 6 Hz, where
    the wall heat exchange that differs between a small and a large chamber matters
    least. The final value and its 95 % interval are the batch means of 4 periods.

    A0 = 2 bar rather than the paper's 3: the ramp heats the gas less, and the leftover
    temperature difference between a small and a large chamber (the small one cools
    faster) is what biases every estimator here towards the centre; it halves the bias
    at the stroke ends (0.18 → 0.10 mm at ±22 mm) and shortens the check.

    Two levels: the periods at 0.35 bar give the leak check (the tables' error on the mean
    flows grows with the amplitude), then 0.7 bar for ŷ (the small chamber's valve further
    from neutral, where the tables' error on the flow amplitude is smaller and smoother)."""
    base = tuned_config("eq58")
    omega = 2.0 * math.pi * 6.0
    return base.with_(
        estimator="pycnometer",
        pycnometer=PycnometerSettings(lockin_omega_rad_s=omega, detrend=True, min_mass_kg=4e-6),
        excitation=ExcitationSettings(
            a0_pa=2.0e5,
            amplitude_pa=0.35e5,
            omega_rad_s=omega,
            ramp_rate_pa_s=6.0e5,
            estimate_amplitude_pa=0.7e5,
        ),
        min_excite_s=0.0,
        settle_periods=4,
        convergence_band_m=1.0e-4,
        baseline_hold="closed",
        blind_speed=0.25,
    )


def ekf_config() -> CheckConfig:
    """The EKF baseline (``ekf.py``) in the project's check (same excitation and control)."""
    base = project_config()
    return base.with_(estimator="ekf", ekf=replace(base.ekf, measure_pressure_sigma=True))


def preset(name: str, form: ObserverForm) -> CheckConfig:
    if name == "project":
        return project_config()
    if name == "ekf":
        return ekf_config()
    if name == "paper":
        return paper_config(form)
    if name == "tuned":
        return tuned_config(form)
    raise ValueError(f"unknown preset {name!r}: use 'paper', 'tuned', 'project' or 'ekf'")
