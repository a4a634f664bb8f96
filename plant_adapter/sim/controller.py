"""The plant's own valve controller: rest, hold, and the safe hand-back.

What a PLC does with the two servovalves when the diagnostics service does not
drive them (PROTOCOL.md v1.1, "Safe hand-back (adapter side)"):

* **rest, vented** — both valves at the venting command ``idle_u_v``: both
  chambers at exhaust pressure, no pneumatic force;
* **rest, pressurised** — the chambers held at ``p_P* = p_T* + F0/(2S)`` and
  ``p_N* = p_T* − F0/(2S)`` by two pressure loops (a vertical axis whose weight
  ``W`` the force ``F0 = W`` carries, or a force that friction alone holds);
* **hold** — after a command's deadline with no newer command, the same loops
  hold the pressures of that moment: a real closed centre leaks (≈ 1.5 bar/s
  into a vented chamber at mid-stroke), the loops do not;
* **hand-back** — after a release, 0.5 s of silence, or the end of the window,
  the references travel from the chambers' pressures of that moment to the
  resting state along a straight line in (F, p_T), with a half-cosine time law
  ``σ(τ) = (1 − cos(πτ/D))/2``::

      F^d = F_h + (F* − F_h)·σ,   p_T^d = p_T,h + (p_T* − p_T,h)·σ,
      p_P^d = p_T^d + F^d/(2S),    p_N^d = p_T^d − F^d/(2S)

  so the force goes monotonically from its value at the hand-back to its
  resting value and never leaves the interval between them; a vented rest ends
  with the constant venting command once both chambers are within
  ``vent_band_pa`` of the exhaust. After a normal release the service has
  already restored the chambers, ``D`` is the minimum and nothing moves.

* **dead sensor** — every sample the controller reads is checked first (this
  also covers the hand-back's starting pressures): a reading that is not finite,
  outside the plausible band ``[p_e − m, p_s + m]`` (``plausible_margin_pa``) or
  at an end of the sensor's range, or that has **frozen**, marks its sensor dead
  (latched). A live reading moves at almost every sample through the sensor's
  noise (σ = 300 Pa over an LSB of 15 Pa: it repeats with probability
  ``≈ LSB/(2σ√π)`` ≈ 1.4 %), so a reading that repeats ``n`` samples in a row,
  with ``n`` such that a live one does that with probability below
  ``frozen_false_alarm`` (7 samples here), is frozen; so is a reading that
  repeats ``frozen_samples_min`` samples while the loop's own commanded flows
  should have moved it by ``frozen_move_pa`` (a noise-free sensor). On a dead
  sensor the loops stop — they would chase the dead reading (frozen: into an
  end stop) or turn it into a non-finite command — and the controller falls
  back to an **open-loop** action that needs no pressure reading:

  - where the resting force is not needed to hold the axis (a vented rest, or
    ``|load| < static_friction_min_n``): **vent both chambers through exhaust
    openings proportional to their volumes**, ``C_P/V_P = C_N/V_N`` (the
    chamber with the larger ``V/C`` at full exhaust opening, the other
    opened less, both supply edges closed). The energy equation of a venting
    chamber at rest, ``dp/dt = −γ·r·T·|q(p, T)|/V`` with ``q ∝ C``, is then the
    same for both, so the pressures fall together: the pressure difference
    keeps its sign and shrinks, and the force goes from its value then towards
    zero without leaving the interval between them (a closed centre is no
    hold: it leaks ≈ 1.5 bar/s; equal openings empty the smaller chamber
    first). After ``fallback_vent_margin`` times the isothermal (slower than
    the true, adiabatic) venting time from the supply pressure to within
    ``vent_band_pa`` of the exhaust through these openings, both chambers are
    vented; a vented rest then takes its plain venting command (a pressurised
    one stays vented: it cannot be held without its sensors);
  - a weight that only the pneumatic force carries: each valve at its
    catalogue zero-flow spool at the pressure the loops were holding
    (``references`` then; a closed centre for a valve without leakage): the
    valve's own flow–pressure characteristic then holds the chamber near it,
    open loop. Only as well as the valves match their catalogue (a 50 mV null
    offset lets a 500 N weight sink): the best there is without a reading; a
    PLC raises an alarm, and such an axis needs a brake.

  The fallback lasts until the service takes the valves again; a dead sensor
  comes back to life after ``revive_samples`` good, moving readings in a row.
  No command the controller returns is ever non-finite.

Pressure loop of one chamber, feedback-linearised on the chamber's energy
equation at rest (``dp/dt = γ·r·T_s·q/V``, the piston held)::

    e   = p^d − p_meas,     I ← clip(I + e·Δt, ±I_max)
    q^d = V̂/(γ·r·T_s) · (dp^d/dt + (e + I/T_i)/τ)

and the command that gives ``q^d`` at ``p_meas`` through the *catalogue* valve
(ISO 6358 edges, no gain error, spool settled; :func:`spool_for_flow`). V̂ is
the chamber volume at the position the controller believes; τ = 15 ms keeps
the loop stable (spool at 100 Hz, 1 ms sampling) for volume errors up to 4×.
Everything runs on the pressure sensors' readings at the sample rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from ._ops import SCALAR
from .config import PlantConfig
from .valve import ValvePhysics, edge_flow_into

__all__ = ["Mode", "ControllerSettings", "PlantController", "spool_for_flow", "rest_pressures"]


class Mode(Enum):
    """What drives the valves."""

    SERVICE = "service"
    """The service's commands (the controller is idle)."""
    VENT = "vent"
    """Constant venting command (the vented resting state)."""
    HOLD = "hold"
    """Pressure loops on fixed references (deadline hold or pressurised rest)."""
    HANDBACK = "handback"
    """Pressure loops along the hand-back trajectory, then the resting state."""


@dataclass(frozen=True)
class ControllerSettings:
    """Tuning of the plant's controller.

    Parameters
    ----------
    tau_s : float, s
        Closed-loop time constant of a pressure loop.
    integral_s : float, s
        Integral time T_i.
    integral_max_pa_s : float, Pa·s
        Anti-windup bound of the integral state.
    mean_rate_pa_s : float, Pa/s
        Peak rate of the mean pressure p_T along the hand-back.
    force_rate_n_s : float, N/s
        Peak rate of the force along the hand-back.
    min_duration_s : float, s
        Shortest hand-back.
    vent_band_pa : float, Pa
        A vented hand-back ends (constant venting) once both chambers read within
        this of the exhaust pressure ...
    vent_timeout_s : float, s
        ... or this long after its trajectory ended.
    plausible_margin_pa : float, Pa
        A reading below ``p_e − margin`` or above ``p_s + margin`` is dead (out of range).
    frozen_false_alarm : float
        Probability, per sample, that a live reading is taken for frozen through its
        noise alone: sets how many repeats in a row make a noisy reading frozen.
    frozen_samples_min : int
        Fewest repeats in a row that make a reading frozen.
    frozen_move_pa : float, Pa
        A reading that repeats while the loop's commanded flows should have moved it
        by this much is frozen (whatever the noise).
    revive_samples : int
        Good, moving readings in a row that bring a dead sensor back to life.
    fallback_vent_spool : float
        Spool position (normalised, −1 = full exhaust) of the valve whose chamber has
        the larger ``V/C`` in the proportional vent on a dead sensor.
    fallback_vent_margin : float
        Factor on the isothermal venting time estimate after which the proportional
        vent counts the chambers as vented.
    """

    tau_s: float = 0.015
    integral_s: float = 0.1
    integral_max_pa_s: float = 500.0
    mean_rate_pa_s: float = 3.0e5
    force_rate_n_s: float = 400.0
    min_duration_s: float = 0.02
    vent_band_pa: float = 1.5e3
    vent_timeout_s: float = 1.0
    plausible_margin_pa: float = 0.3e5
    frozen_false_alarm: float = 1e-12
    frozen_samples_min: int = 4
    frozen_move_pa: float = 2.0e3
    revive_samples: int = 100
    fallback_vent_spool: float = -1.0
    fallback_vent_margin: float = 2.0

    def __post_init__(self) -> None:
        for name in (
            "tau_s",
            "integral_s",
            "mean_rate_pa_s",
            "force_rate_n_s",
            "vent_band_pa",
            "plausible_margin_pa",
            "frozen_move_pa",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"controller {name} must be > 0")
        if self.min_duration_s < 0 or self.integral_max_pa_s < 0 or self.vent_timeout_s < 0:
            raise ValueError("controller durations and bounds must be >= 0")
        if not 0.0 < self.frozen_false_alarm < 1.0:
            raise ValueError("controller frozen_false_alarm must lie in (0, 1)")
        if self.frozen_samples_min < 2 or self.revive_samples < 1:
            raise ValueError("controller frozen_samples_min must be >= 2, revive_samples >= 1")
        if not -1.0 <= self.fallback_vent_spool < 0.0 or not self.fallback_vent_margin >= 1.0:
            raise ValueError(
                "controller fallback_vent_spool must lie in [-1, 0), fallback_vent_margin >= 1"
            )


def rest_pressures(config: PlantConfig, force_n: float, mean_pa: float) -> tuple[float, float]:
    """Chamber pressures ``(p_P*, p_N*) = (p_T* ± F0/(2S))`` of a pressurised resting state."""
    half = force_n / (2.0 * config.cylinder.piston_area_m2)
    p_p, p_n = mean_pa + half, mean_pa - half
    lo, hi = config.exhaust_pressure_pa, config.supply_pressure_pa
    if not (lo < p_n < hi and lo < p_p < hi):
        raise ValueError(
            f"resting state p_P = {p_p:.0f} Pa, p_N = {p_n:.0f} Pa lies outside "
            f"the exhaust–supply range ({lo:.0f}–{hi:.0f} Pa)"
        )
    return p_p, p_n


def spool_for_flow(
    vm: ValvePhysics,
    q_kg_s: float,
    p_pa: float,
    supply_pa: float,
    supply_t_k: float,
    exhaust_pa: float,
    exhaust_t_k: float,
) -> float:
    """Settled spool position that makes the valve's flow into the chamber ``q`` at ``p``.

    With the per-unit-conductance edge flows ``a`` (supply edge, ≥ 0) and ``−b``
    (exhaust edge, ≥ 0) at ``p`` (:func:`~plant_adapter.sim.valve.edge_flow_into`,
    ``C = 1``), ``A = k_s·a``, ``B = k_e·b`` and the underlap δ, the flow is
    piecewise linear and non-decreasing in s::

        q(s) = A·clip(s + δ, 0, 1 + δ) − B·clip(δ − s, 0, 1 + δ)

    inverted branch by branch (s > δ: supply only; s < −δ: exhaust only; between:
    both edges leak) and clipped to [−1, 1].
    """
    d = vm.underlap
    a, _, _ = edge_flow_into(
        SCALAR,
        supply_pa,
        supply_t_k,
        p_pa,
        supply_t_k,
        1.0,
        vm.b,
        vm.b_lam,
        vm.x_lam,
        vm.k_lam,
        vm.rho0_sqrt_t0,
    )
    b, _, _ = edge_flow_into(
        SCALAR,
        exhaust_pa,
        exhaust_t_k,
        p_pa,
        supply_t_k,
        1.0,
        vm.b,
        vm.b_lam,
        vm.x_lam,
        vm.k_lam,
        vm.rho0_sqrt_t0,
    )
    cap_in = vm.k_supply * max(a, 0.0)
    cap_out = vm.k_exhaust * max(-b, 0.0)
    if q_kg_s >= cap_in * 2.0 * d:
        s = q_kg_s / cap_in - d if cap_in > 0.0 else 1.0
    elif q_kg_s <= -cap_out * 2.0 * d:
        s = d + q_kg_s / cap_out if cap_out > 0.0 else -1.0
    else:
        tot = cap_in + cap_out
        s = (q_kg_s - d * (cap_in - cap_out)) / tot if tot > 0.0 else 0.0
    return -1.0 if s < -1.0 else (1.0 if s > 1.0 else s)


def frozen_repeats(
    noise_sigma_pa: float, lsb_pa: float, settings: ControllerSettings
) -> int | None:
    """Repeats in a row that make a noisy reading frozen, or None if the noise does not
    move a live reading reliably (then only ``frozen_move_pa`` tells a frozen one).

    A live reading of a steady pressure repeats its previous value with probability
    ``≈ LSB/(2σ√π)`` (two independent N(0, σ²) draws in the same LSB, σ ≳ LSB/2); ``n``
    repeats in a row are less likely than ``frozen_false_alarm``.
    """
    if not noise_sigma_pa > 0.0 or not lsb_pa > 0.0:
        return None
    p_rep = lsb_pa / (2.0 * noise_sigma_pa * math.sqrt(math.pi))
    if p_rep >= 0.5:
        return None
    n = math.ceil(math.log(settings.frozen_false_alarm) / math.log(p_rep))
    return max(settings.frozen_samples_min, n)


def vent_time_s(
    vm: ValvePhysics,
    conductance: float,
    volume_m3: float,
    supply_pa: float,
    exhaust_pa: float,
    temperature_k: float,
    band_pa: float,
    r: float,
) -> float:
    """Isothermal time for a chamber of ``volume_m3`` to vent from ``supply_pa`` to within
    ``band_pa`` of ``exhaust_pa`` through an exhaust edge of sonic ``conductance``, s.

    ``t = ∫ V/(r·T·|q(p)|) dp`` (trapezoid in ``ln(p − p_e)``). The true venting is
    faster: adiabatically ``dp/dt`` carries γ, which outweighs the cooling's ``√T``.
    """
    if not conductance > 0.0:
        return math.inf
    lo, hi = math.log(band_pa), math.log(max(supply_pa - exhaust_pa, 2.0 * band_pa))
    n = 400
    total = 0.0
    prev = 0.0
    for i in range(n + 1):
        dp = math.exp(lo + (hi - lo) * i / n)
        q, _, _ = edge_flow_into(
            SCALAR,
            exhaust_pa,
            temperature_k,
            exhaust_pa + dp,
            temperature_k,
            conductance,
            vm.b,
            vm.b_lam,
            vm.x_lam,
            vm.k_lam,
            vm.rho0_sqrt_t0,
        )
        f = volume_m3 * dp / (r * temperature_k * abs(q))  # dt/d(ln Δp)
        if i:
            total += 0.5 * (f + prev) * (hi - lo) / n
        prev = f
    return total


class PlantController:
    """The plant's controller of one actuator (module docstring).

    Parameters
    ----------
    config : PlantConfig
        The plant (its catalogue valves, geometry, supply, exhaust).
    y_belief_m : float, m
        The position the controller believes the piston is at (for V̂).
    rest : {"vent", "hold"}
        Resting state: vented, or pressurised at ``rest_p``.
    rest_p : tuple of float, Pa abs
        ``(p_P*, p_N*)`` of a pressurised rest (ignored when vented).
    vent_u_v : float, V
        Venting command of the vented rest.
    settings : ControllerSettings
    """

    def __init__(
        self,
        config: PlantConfig,
        y_belief_m: float,
        rest: str,
        rest_p: tuple[float, float],
        vent_u_v: float,
        settings: ControllerSettings | None = None,
    ) -> None:
        self.settings = settings or ControllerSettings()
        self.config = config
        cyl, gas = config.cylinder, config.gas
        self.area = cyl.piston_area_m2
        y = max(-cyl.half_stroke_m, min(cyl.half_stroke_m, y_belief_m))
        vp, vn = cyl.volumes(y)
        kq = 1.0 / (gas.gamma * gas.r * gas.supply_temperature_k)
        self._kq = (vp * kq, vn * kq)  # V̂/(γ r T_s), kg/Pa
        self._vm = (
            ValvePhysics.from_config(config.valve_p.nominal()),
            ValvePhysics.from_config(config.valve_n.nominal()),
        )
        self._res = (
            config.supply_pressure_pa,
            gas.supply_temperature_k,
            config.exhaust_pressure_pa,
            gas.wall_temperature_k,
        )
        self.rest = rest
        self.rest_p = rest_p if rest == "hold" else (config.exhaust_pressure_pa,) * 2
        self.vent_u_v = vent_u_v
        self.mode = Mode.VENT if rest == "vent" else Mode.HOLD
        self._ref = self.rest_p
        self._integ = [0.0, 0.0]
        self._t_start = 0.0
        self._dur = 0.0
        self._from = (0.0, 0.0)  # (F_h, p_T,h)
        self._to = (0.0, 0.0)  # (F*, p_T*)
        self.handback_started: float | None = None
        self.handback_ended: float | None = None
        # Dead-sensor monitor (module docstring), per chamber.
        st = self.settings
        sc = config.sensors
        lsb = sc.pressure_lsb_pa
        pe, ps = config.exhaust_pressure_pa, config.supply_pressure_pa
        self._band = (
            max(pe - st.plausible_margin_pa, sc.pressure_min_pa + 0.5 * lsb),
            min(ps + st.plausible_margin_pa, sc.pressure_max_pa - 0.5 * lsb),
        )
        self.frozen_repeats = frozen_repeats(sc.pressure_noise_sigma_pa, lsb, st)
        """Repeats in a row that make a noisy reading frozen (None: noise too small)."""
        self._last = [math.nan, math.nan]
        self._rep = [0, 0]
        self._moved = [0.0, 0.0]  # Pa the loop's flows should have moved the reading since
        self._q = (0.0, 0.0)  # the loop's commanded flows at the previous sample, kg/s
        self._alive = [0, 0]
        self._why: list[str | None] = [None, None]
        # Open-loop fallback.
        self._vol = (vp, vn)
        self.vent_is_safe = rest == "vent" or abs(config.external_force_n) < (
            config.static_friction_min_n
        )
        """A dead sensor vents (True: friction holds the axis without its resting force)
        or holds open loop (False: a weight only the pneumatic force carries)."""
        self.fallback_vent_command, self.fallback_vent_s = self._proportional_vent()
        """Commands ``(u_p, u_n)`` (V) of the proportional vent, and the time after which it
        counts the chambers as vented, s."""
        self._open_loop = False
        self._fb_t0: float | None = None
        self._fb_cmd = self.fallback_vent_command
        self.open_loop_reason = ""
        """Why the controller last went open loop (empty: never)."""

    # ------------------------------------------------------------ transitions
    def service(self) -> None:
        """The service drives the valves: the controller idles (and ends an open-loop
        fallback; a dead sensor stays dead until it revives)."""
        self.mode = Mode.SERVICE
        self._open_loop = False
        self._fb_t0 = None
        self._q = (0.0, 0.0)
        self._last = [math.nan, math.nan]  # the readings in between are not seen
        self._rep = [0, 0]
        self._moved = [0.0, 0.0]

    def hold(self, p_p: float, p_n: float) -> None:
        """Hold these (measured) pressures with the loops (open loop on a dead sensor)."""
        p_p, p_n = self._taken(p_p, p_n)
        self.mode = Mode.HOLD
        self._ref = (p_p, p_n)
        self._integ = [0.0, 0.0]
        self._open_loop = False
        self._q = (0.0, 0.0)

    def hand_back(self, t: float, p_p: float, p_n: float) -> None:
        """Start the hand-back at plant time ``t`` from the (measured) pressures; open loop
        at once on a dead sensor (a proportional vent already running goes on)."""
        st = self.settings
        venting = self._open_loop and self.mode is Mode.HOLD and self.vent_is_safe
        p_p, p_n = self._taken(p_p, p_n)
        f_h, pt_h = self.area * (p_p - p_n), 0.5 * (p_p + p_n)
        r_p, r_n = self.rest_p
        f_r, pt_r = self.area * (r_p - r_n), 0.5 * (r_p + r_n)
        self._from, self._to = (f_h, pt_h), (f_r, pt_r)
        self._dur = max(
            math.pi * abs(pt_r - pt_h) / (2.0 * st.mean_rate_pa_s),
            math.pi * abs(f_r - f_h) / (2.0 * st.force_rate_n_s),
            st.min_duration_s,
        )
        self._t_start = t
        self._integ = [0.0, 0.0]
        self.mode = Mode.HANDBACK
        self.handback_started, self.handback_ended = t, None
        self._q = (0.0, 0.0)
        if not venting:
            self._open_loop = False
            if self.sensor_faults != (None, None):
                self._go_open_loop(t)

    def _taken(self, p_p: float, p_n: float) -> tuple[float, float]:
        """The pressures a hold or a hand-back starts from: a non-finite one marks its
        sensor dead and is replaced by the resting pressure (the loops will not use it)."""
        out = [p_p, p_n]
        for j, p in enumerate(out):
            if not math.isfinite(p):
                self._mark_dead(j, "not finite")
                out[j] = self.rest_p[j]
        return out[0], out[1]

    # ------------------------------------------------------------ dead sensor
    @property
    def sensor_faults(self) -> tuple[str | None, str | None]:
        """Why the P and the N sensor are dead (None: alive)."""
        return self._why[0], self._why[1]

    @property
    def open_loop(self) -> bool:
        """True while the controller drives the valves open loop (a dead sensor)."""
        return self._open_loop

    def _mark_dead(self, j: int, why: str) -> None:
        if self._why[j] is None:
            self._why[j] = why
        self._alive[j] = 0

    def _check_readings(self, p_p: float, p_n: float, dt: float) -> None:
        """The dead-sensor monitor at one sample (module docstring)."""
        st = self.settings
        lo, hi = self._band
        n_noise = self.frozen_repeats
        for j, p in enumerate((p_p, p_n)):
            if not lo <= p <= hi:  # NaN too
                self._last[j], self._rep[j], self._moved[j] = math.nan, 0, 0.0
                self._mark_dead(
                    j, "not finite" if not math.isfinite(p) else f"{p:.0f} Pa out of range"
                )
                continue
            if p == self._last[j]:
                self._rep[j] += 1
                self._moved[j] += self._q[j] / self._kq[j] * dt
            else:
                self._last[j], self._rep[j], self._moved[j] = p, 0, 0.0
            r = self._rep[j]
            if (n_noise is not None and r >= n_noise) or (
                r >= st.frozen_samples_min and abs(self._moved[j]) >= st.frozen_move_pa
            ):
                self._mark_dead(j, f"frozen at {p:.0f} Pa ({r + 1} equal readings)")
            elif self._why[j] is not None:
                self._alive[j] += 1
                if self._alive[j] >= st.revive_samples:
                    self._why[j] = None

    def _go_open_loop(self, t: float, reason: str = "") -> None:
        """Leave the loops for the open-loop fallback (module docstring)."""
        self._open_loop = True
        self._fb_t0 = t
        self._q = (0.0, 0.0)
        self.open_loop_reason = reason or "; ".join(
            f"{c} sensor {w}" for c, w in zip("PN", self._why, strict=True) if w is not None
        )
        if self.vent_is_safe:
            self._fb_cmd = self.fallback_vent_command
            return
        ref = self.references(t)
        pe, ps = self._res[2], self._res[0]
        held = tuple(
            min(max(r, pe), ps) if math.isfinite(r) else self.rest_p[j]
            for j, r in enumerate(ref[:2])
        )
        self._fb_cmd = self._zero_flow_command((held[0], held[1]))
        if self.mode is Mode.HANDBACK:
            self._finish(t)
        self._ref = (held[0], held[1])

    def _open_loop_update(self, t: float) -> tuple[float, float]:
        if self._fb_t0 is None:
            self._fb_t0 = t
        if self.mode is Mode.HANDBACK and t - self._fb_t0 >= self.fallback_vent_s:
            self._finish(t)  # both chambers vented
            if self.rest == "vent":
                return self.vent_u_v, self.vent_u_v
        return self._fb_cmd

    def _proportional_vent(self) -> tuple[tuple[float, float], float]:
        """The proportional vent's commands (both supply edges closed, exhaust openings
        ``C_j ∝ V̂_j``) and its venting time, s."""
        s0 = self.settings.fallback_vent_spool
        if not all(vm.k_exhaust > 0.0 for vm in self._vm):
            return (self.vent_u_v, self.vent_u_v), math.inf
        rate = min(
            vm.k_exhaust * (vm.underlap - s0) / v for vm, v in zip(self._vm, self._vol, strict=True)
        )
        spools, t_vent = [], 0.0
        gas = self.config.gas
        for vm, v in zip(self._vm, self._vol, strict=True):
            d = vm.underlap
            s = min(d - rate * v / vm.k_exhaust, -d)  # the supply edge stays closed
            spools.append(s)
            t_j = vent_time_s(
                vm,
                vm.k_exhaust * (d - s),
                v,
                self._res[0],
                self._res[2],
                gas.wall_temperature_k,
                self.settings.vent_band_pa,
                gas.r,
            )
            t_vent = max(t_vent, t_j)
        u = (self._spool_to_u(0, spools[0]), self._spool_to_u(1, spools[1]))
        return u, self.settings.fallback_vent_margin * t_vent

    def _zero_flow_command(self, p: tuple[float, float]) -> tuple[float, float]:
        """Each valve's catalogue zero-flow command at its chamber pressure ``p``."""
        out = []
        for j in (0, 1):
            s = spool_for_flow(self._vm[j], 0.0, p[j], *self._res)
            out.append(self._spool_to_u(j, s))
        return out[0], out[1]

    def _finish(self, t: float) -> None:
        self.handback_ended = t
        if self.rest == "vent":
            self.mode = Mode.VENT
        else:
            self.mode = Mode.HOLD
            self._ref = self.rest_p

    # ---------------------------------------------------------------- update
    def references(self, t: float) -> tuple[float, float, float, float]:
        """``(p_P^d, p_N^d, dp_P^d/dt, dp_N^d/dt)`` at plant time t (hand-back or hold)."""
        if self.mode is not Mode.HANDBACK:
            return self._ref[0], self._ref[1], 0.0, 0.0
        x = min(max((t - self._t_start) / self._dur, 0.0), 1.0)
        sig = 0.5 * (1.0 - math.cos(math.pi * x))
        dsig = 0.5 * math.pi / self._dur * math.sin(math.pi * x) if x < 1.0 else 0.0
        (f0, pt0), (f1, pt1) = self._from, self._to
        f, pt = f0 + (f1 - f0) * sig, pt0 + (pt1 - pt0) * sig
        df, dpt = (f1 - f0) * dsig, (pt1 - pt0) * dsig
        h = 0.5 / self.area
        return pt + f * h, pt - f * h, dpt + df * h, dpt - df * h

    def update(self, t: float, dt: float, p_p: float, p_n: float) -> tuple[float, float] | None:
        """One sample of the controller: the valve commands ``(u_p, u_n)`` (V), or None
        when it does not drive the valves (service) or holds a constant command (vent).

        Parameters
        ----------
        t : float
            Plant time of the sample, s.
        dt : float
            Sample period, s.
        p_p, p_n : float
            Pressure readings, Pa abs.
        """
        mode = self.mode
        if mode is Mode.SERVICE:
            return None
        self._check_readings(p_p, p_n, dt)
        if mode is Mode.VENT:
            return self.vent_u_v, self.vent_u_v
        if not self._open_loop and self._why != [None, None]:
            self._go_open_loop(t)
        if self._open_loop:
            return self._open_loop_update(t)
        st = self.settings
        ref_p, ref_n, dref_p, dref_n = self.references(t)
        if mode is Mode.HANDBACK and t - self._t_start >= self._dur:
            pe = self._res[2]
            done = self.rest == "hold" or (
                max(p_p, p_n) - pe < st.vent_band_pa
                or t - self._t_start >= self._dur + st.vent_timeout_s
            )
            if done:
                self._finish(t)
                if self.mode is Mode.VENT:
                    return self.vent_u_v, self.vent_u_v
        out, qs = [], []
        for j, (ref, dref, p) in enumerate(((ref_p, dref_p, p_p), (ref_n, dref_n, p_n))):
            e = ref - p
            ii = self._integ[j] + e * dt
            lim = st.integral_max_pa_s
            ii = -lim if ii < -lim else (lim if ii > lim else ii)
            self._integ[j] = ii
            q = self._kq[j] * (dref + (e + ii / st.integral_s) / st.tau_s)
            s = spool_for_flow(self._vm[j], q, p, *self._res)
            out.append(s)
            qs.append(q)
        u_p, u_n = self._spool_to_u(0, out[0]), self._spool_to_u(1, out[1])
        if not (math.isfinite(u_p) and math.isfinite(u_n)):  # never to the valves
            self._go_open_loop(t, "a non-finite command")
            return self._open_loop_update(t)
        self._q = (qs[0], qs[1])
        return u_p, u_n

    def hold_params(self) -> tuple[float, ...]:
        """The constants of :meth:`update` in hold mode, for its compiled copy
        (:func:`plant_adapter.sim.fleet_commands.apply_holds`): ``V̂/(γ r T_s)`` of both
        chambers, τ, the integral time and bound, supply and exhaust pressure and
        temperature, each catalogue valve's :func:`spool_for_flow` constants
        (underlap, ``k_supply``, ``k_exhaust``, b, b_lam, x_lam, k_lam, ρ0·√T0), then
        each valve's ``(u_neutral, u_max, u_min)``, and the piston area."""
        st = self.settings
        row = [*self._kq, st.tau_s, st.integral_s, st.integral_max_pa_s, *self._res]
        for vm in self._vm:
            row += [vm.underlap, vm.k_supply, vm.k_exhaust, vm.b, vm.b_lam, vm.x_lam]
            row += [vm.k_lam, vm.rho0_sqrt_t0]
        for v in (self.config.valve_p, self.config.valve_n):
            row += [v.u_neutral_v, v.u_max_v, v.u_min_v]
        return (*row, self.area)

    @property
    def hold_state(self) -> tuple[float, float, float, float]:
        """``(p_P^d, p_N^d, ∫e_P, ∫e_N)``: the references held and the loops' integrals."""
        return self._ref[0], self._ref[1], self._integ[0], self._integ[1]

    def set_integrals(self, i_p: float, i_n: float) -> None:
        """The loops' integrals after samples computed elsewhere (the compiled hold)."""
        self._integ = [i_p, i_n]

    def _spool_to_u(self, j: int, s: float) -> float:
        v = (self.config.valve_p, self.config.valve_n)[j]
        if s >= 0.0:
            return v.u_neutral_v + s * (v.u_max_v - v.u_neutral_v)
        return v.u_neutral_v + s * (v.u_neutral_v - v.u_min_v)

    def rest_command(self) -> tuple[float, float]:
        """The settled command of the resting state: vent, or zero flow at the rest pressures."""
        if self.rest == "vent":
            return self.vent_u_v, self.vent_u_v
        return self._zero_flow_command(self.rest_p)
