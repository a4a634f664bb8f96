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
    """

    tau_s: float = 0.015
    integral_s: float = 0.1
    integral_max_pa_s: float = 500.0
    mean_rate_pa_s: float = 3.0e5
    force_rate_n_s: float = 400.0
    min_duration_s: float = 0.02
    vent_band_pa: float = 1.5e3
    vent_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("tau_s", "integral_s", "mean_rate_pa_s", "force_rate_n_s", "vent_band_pa"):
            if not getattr(self, name) > 0:
                raise ValueError(f"controller {name} must be > 0")
        if self.min_duration_s < 0 or self.integral_max_pa_s < 0 or self.vent_timeout_s < 0:
            raise ValueError("controller durations and bounds must be >= 0")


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

    # ------------------------------------------------------------ transitions
    def service(self) -> None:
        """The service drives the valves: the controller idles."""
        self.mode = Mode.SERVICE

    def hold(self, p_p: float, p_n: float) -> None:
        """Hold these (measured) pressures with the loops."""
        self.mode = Mode.HOLD
        self._ref = (p_p, p_n)
        self._integ = [0.0, 0.0]

    def hand_back(self, t: float, p_p: float, p_n: float) -> None:
        """Start the hand-back at plant time ``t`` from the (measured) pressures."""
        st = self.settings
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
        if mode is Mode.VENT:
            return self.vent_u_v, self.vent_u_v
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
        out = []
        for j, (ref, dref, p) in enumerate(((ref_p, dref_p, p_p), (ref_n, dref_n, p_n))):
            e = ref - p
            ii = self._integ[j] + e * dt
            lim = st.integral_max_pa_s
            ii = -lim if ii < -lim else (lim if ii > lim else ii)
            self._integ[j] = ii
            q = self._kq[j] * (dref + (e + ii / st.integral_s) / st.tau_s)
            s = spool_for_flow(self._vm[j], q, p, *self._res)
            out.append(s)
        return self._spool_to_u(0, out[0]), self._spool_to_u(1, out[1])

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
        out = []
        for j in (0, 1):
            s = spool_for_flow(self._vm[j], 0.0, self.rest_p[j], *self._res)
            out.append(self._spool_to_u(j, s))
        return out[0], out[1]
