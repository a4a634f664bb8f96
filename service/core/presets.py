"""Named check settings: the paper's Table 2 exactly, and the project's tuning.

``PAPER`` is Table 2 with eq. 57 from activation, as the paper ran it.

``TUNED`` keeps the paper's structure and changes what this bench needs
(reasons in ``docs/estimator.md``):

* C1 10 → 150 s⁻¹: while ŷ is wrong, pressurising leaks into the force at a
  rate ≈ 2·S·ȳ/V0 · S·ṗ_T (eq. 26), and the force loop holds it at that rate / C1.
  S/V0 = 36 m⁻¹ here, so C1 = 10 lets |F| reach several hundred newtons, far
  beyond the 120 N stiction bound; 150 s⁻¹ keeps it near 50 N at ȳ = 20 mm.
* a ramp of 6 bar/s peak to A0 instead of the step of eq. 57 from ambient,
  which would saturate the valves (q̂_T ≈ C2·2 bar / B2) and push the piston;
  the ramp already excites q̂_T, so the observer converges during it.
* λ 2 → 8 and W paired with q̂ two samples back, the delay of valve + differentiator.
* an excitation governor that slows the trajectory when |F − F0| nears the bound.
"""

from __future__ import annotations

from .check import CheckConfig, GuardSettings
from .observer import ExcitationSettings, ObserverForm, ObserverGains

__all__ = ["paper_config", "tuned_config", "preset"]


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
        gains=ObserverGains(c1=150.0, c2=50.0, lam=8.0, form=form, q_delay_samples=2),
        excitation=ExcitationSettings(a0_pa=3.0e5, amplitude_pa=0.5e5, ramp_rate_pa_s=6.0e5),
        guards=GuardSettings(governor=True),
    )


def preset(name: str, form: ObserverForm) -> CheckConfig:
    if name == "paper":
        return paper_config(form)
    if name == "tuned":
        return tuned_config(form)
    raise ValueError(f"unknown preset {name!r}: use 'paper' or 'tuned'")
