"""Plant-side faults for the fault-injection suite (``tests/faults/``).

:class:`FaultyPlant` wraps a one-run :class:`~plant_adapter.sim.plant.SimulatedPlant`
as a :class:`~plant_adapter.sim.adapter_core.PlantLike` and injects faults into it
at given plant times; :func:`inject` puts one under a
:class:`~plant_adapter.sim.adapter_core.SimActuator` (the in-process
:class:`~plant_adapter.sim.inprocess.SimLink` and the networked adapter both drive
one). The faults:

* :class:`Push` — an external force on the piston for a while (someone pushes it);
* :class:`Creep` — the piston carried along at a constant speed by an external
  mechanism, whatever the pneumatics do (slower than one encoder count per
  sample, if asked); the chambers follow the motion adiabatically;
* :class:`SensorFault` — a pressure sensor that freezes, saturates, drifts or
  reads NaN;
* :class:`StickingValve` — a spool with stiction: the applied command moves only
  when the requested one is more than ``band_v`` away from it, then jumps there.

Faults that are plain parameters of the plant need no hook: a weak valve is a
negative ``valve_p__gain_error`` (:meth:`PlantConfig.with_changes`), starved
excitation a supply pressure below the stated one; the description served stays
the nominal one (:func:`nominal_description`).

A fault has an onset ``start_s`` (plant time) and lasts ``duration_s`` (infinite
by default). The wrapper integrates the plant piecewise between onsets, so a fault
starts exactly at its time whatever the caller's step.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from ._ops import FloatArray
from .adapter_core import SimActuator
from .characterise import describe
from .config import PlantConfig, reference_bench
from .plant import SimulatedPlant

__all__ = [
    "Push",
    "Creep",
    "SensorFault",
    "StickingValve",
    "PlantFault",
    "FaultyPlant",
    "SensorFaults",
    "inject",
    "nominal_description",
]

Chamber = Literal["p", "n", "both"]
SensorMode = Literal["freeze", "saturate", "drift", "offset", "nan"]


@dataclass(frozen=True, kw_only=True)
class _Timed:
    start_s: float
    """Onset, plant time (s)."""
    duration_s: float = math.inf
    """How long the fault lasts (s)."""

    def active(self, t: float) -> bool:
        """Whether the fault acts at plant time ``t``."""
        return self.start_s <= t < self.start_s + self.duration_s

    @property
    def end_s(self) -> float:
        """Plant time at which the fault ends (s)."""
        return self.start_s + self.duration_s


@dataclass(frozen=True, kw_only=True)
class Push(_Timed):
    """An external force ``force_n`` (N, towards +y) on the piston from ``start_s`` for
    ``duration_s``, on top of the plant's own external force."""

    force_n: float


@dataclass(frozen=True, kw_only=True)
class Creep(_Timed):
    """The piston carried at ``speed_m_s`` (m/s, towards +y) from ``start_s`` for
    ``duration_s``, by something stronger than the pneumatics (a compliant load
    settling, a brake slipping). Its chambers' masses are kept and their pressures
    follow the volume change adiabatically."""

    speed_m_s: float


@dataclass(frozen=True, kw_only=True)
class SensorFault(_Timed):
    """A pressure sensor fault from ``start_s`` for ``duration_s``.

    ``mode``: ``freeze`` repeats the reading of the onset; ``saturate`` clips the
    reading at ``value`` Pa (a sensor whose range ends there); ``drift`` adds
    ``value`` Pa/s × (t − start); ``offset`` adds ``value`` Pa; ``nan`` reads NaN (a
    broken wire or ADC).
    """

    chamber: Chamber = "p"
    mode: SensorMode = "freeze"
    value: float = 0.0

    def __post_init__(self) -> None:
        if self.chamber not in ("p", "n", "both"):
            raise ValueError("chamber must be 'p', 'n' or 'both'")
        if self.mode not in ("freeze", "saturate", "drift", "offset", "nan"):
            raise ValueError("mode must be freeze, saturate, drift, offset or nan")


@dataclass(frozen=True, kw_only=True)
class StickingValve(_Timed):
    """Spool stiction on valve ``valve`` from ``start_s``: the applied command stays
    where it is until the requested one is more than ``band_v`` away, then jumps to it."""

    valve: Literal["p", "n"] = "p"
    band_v: float = 0.2

    def __post_init__(self) -> None:
        if self.valve not in ("p", "n"):
            raise ValueError("valve must be 'p' or 'n'")
        if not self.band_v > 0:
            raise ValueError("band_v must be > 0")


PlantFault = Push | Creep | SensorFault | StickingValve


class SensorFaults:
    """The readings of two pressure sensors under :class:`SensorFault` faults.

    Used by :class:`FaultyPlant` (one faulty sensor that the adapter publishes and the
    plant's controller reads alike) and by a test's wire (a faulty reading that only
    the service gets, while the plant's controller has sound sensing of its own).

    Parameters
    ----------
    faults : sequence of SensorFault
        The faults.
    """

    def __init__(self, faults: Sequence[SensorFault]) -> None:
        self.faults = tuple(faults)
        self._frozen: dict[int, tuple[float, float]] = {}
        self.onsets: dict[int, float] = {}
        """Plant time of each fault's first faulty reading (by index)."""

    def read(self, t: float, p_p: float, p_n: float) -> tuple[float, float]:
        """The faulty readings at plant time ``t`` of sound readings ``(p_p, p_n)``, Pa."""
        out = [p_p, p_n]
        for i, f in enumerate(self.faults):
            if not f.active(t):
                continue
            self.onsets.setdefault(i, t)
            sides = (0, 1) if f.chamber == "both" else ((0,) if f.chamber == "p" else (1,))
            if f.mode == "freeze" and i not in self._frozen:
                self._frozen[i] = (out[0], out[1])
            for k in sides:
                if f.mode == "freeze":
                    out[k] = self._frozen[i][k]
                elif f.mode == "saturate":
                    out[k] = min(out[k], f.value)
                elif f.mode == "drift":
                    out[k] = out[k] + f.value * (t - f.start_s)
                elif f.mode == "offset":
                    out[k] = out[k] + f.value
                else:
                    out[k] = math.nan
        return out[0], out[1]


class FaultyPlant:
    """A one-run :class:`SimulatedPlant` with injected faults (module docstring).

    Parameters
    ----------
    plant : SimulatedPlant
        The plant (one run, float back end).
    faults : sequence of PlantFault
        What to inject, each at its own time.
    """

    def __init__(self, plant: SimulatedPlant, faults: Sequence[PlantFault]) -> None:
        if plant.n != 1 or plant._vector:
            raise ValueError("FaultyPlant wraps a one-run plant on the float back end")
        self.inner = plant
        self.faults = tuple(faults)
        self._base_force = float(plant.external_force[0])
        self.sensors = SensorFaults([f for f in self.faults if isinstance(f, SensorFault)])
        self._requested = (float(plant.u_p[0]), float(plant.u_n[0]))
        self._applied = self._requested
        self.creep_m = 0.0
        """Displacement the creep faults have carried the piston so far, m."""
        self.onsets: dict[int, float] = {}
        """Plant time at which each fault (by index) first acted."""

    # ---------------------------------------------------------- PlantLike
    @property
    def config(self) -> PlantConfig:
        return self.inner.config

    @config.setter
    def config(self, value: PlantConfig) -> None:
        self.inner.config = value  # the adapter switches integration substeps this way

    @property
    def t(self) -> float:
        return self.inner.t

    @property
    def y(self) -> FloatArray:
        return self.inner.y

    @property
    def p_p(self) -> FloatArray:
        return self.inner.p_p

    @property
    def p_n(self) -> FloatArray:
        return self.inner.p_n

    @property
    def external_force(self) -> FloatArray:
        return self.inner.external_force

    def set_external_force(self, f: float) -> None:
        self._base_force = float(f)
        self._apply_force(self.t)

    def set_valves(self, u_p: float, u_n: float) -> None:
        self._requested = (float(u_p), float(u_n))
        self._apply_valves(self.t)

    def advance(self, dt: float) -> None:
        t_end = self.t + dt
        while True:
            t = self.t
            if t >= t_end - 1e-12:
                return
            nxt = t_end
            for f in self.faults:  # stop at every onset and end inside the step
                for edge in (f.start_s, f.end_s):
                    if t + 1e-12 < edge < nxt:
                        nxt = edge
            self._apply_force(t)
            self._apply_valves(t)
            h = nxt - t
            self.inner.advance(h)
            self._creep(t, h)
            if self.t >= t_end - 1e-12:
                self._apply_force(self.t)
                self._apply_valves(self.t)

    def measure_pressures(self) -> tuple[FloatArray, FloatArray]:
        pp, pn = self.inner.measure_pressures()
        t = self.t
        p_p, p_n = self.sensors.read(t, float(pp[0]), float(pn[0]))
        return np.array([p_p]), np.array([p_n])

    def measure_position(self) -> FloatArray:
        return self.inner.measure_position()

    # ------------------------------------------------------------- faults
    def _apply_force(self, t: float) -> None:
        extra = 0.0
        for i, f in enumerate(self.faults):
            if isinstance(f, Push) and f.active(t):
                self.onsets.setdefault(i, t)
                extra += f.force_n
        want = self._base_force + extra
        if float(self.inner.external_force[0]) != want:
            self.inner.set_external_force(want)

    def _apply_valves(self, t: float) -> None:
        u = list(self._requested)
        for i, f in enumerate(self.faults):
            if isinstance(f, StickingValve) and f.active(t):
                self.onsets.setdefault(i, t)
                k = 0 if f.valve == "p" else 1
                if abs(u[k] - self._applied[k]) <= f.band_v:
                    u[k] = self._applied[k]  # stuck: the spool has not broken free
        applied = (u[0], u[1])
        if applied != self._applied or applied != (
            float(self.inner.u_p[0]), float(self.inner.u_n[0])
        ):
            self.inner.set_valves(applied[0], applied[1])
        self._applied = applied

    def _creep(self, t: float, h: float) -> None:
        """Carry the piston by the creep faults over ``[t, t + h)``, adiabatically."""
        dy = 0.0
        for i, f in enumerate(self.faults):
            if isinstance(f, Creep) and f.active(t):
                self.onsets.setdefault(i, t)
                dy += f.speed_m_s * h
        if dy == 0.0:
            return
        s = self.inner._ss  # noqa: SLF001 - the fault moves the true state itself
        k = self.inner._k  # noqa: SLF001
        y_new = min(max(s.y + dy, -k.half_stroke), k.half_stroke)
        vp0, vn0 = k.v_p0 + k.area * s.y, k.v_n0 - k.area * s.y
        vp1, vn1 = k.v_p0 + k.area * y_new, k.v_n0 - k.area * y_new
        s.p_p *= (vp0 / vp1) ** k.gamma
        s.p_n *= (vn0 / vn1) ** k.gamma
        self.creep_m += y_new - s.y
        s.y = y_new


def inject(actuator: SimActuator, faults: Sequence[PlantFault]) -> FaultyPlant:
    """Put ``faults`` under ``actuator``: its plant is wrapped in a :class:`FaultyPlant`."""
    plant = actuator.plant
    if isinstance(plant, FaultyPlant):
        plant = plant.inner
    if not isinstance(plant, SimulatedPlant):
        raise TypeError("faults can be injected into a one-run SimulatedPlant only")
    wrapped = FaultyPlant(plant, faults)
    actuator.plant = wrapped
    return wrapped


def nominal_description(
    config: PlantConfig | None = None, **stated: Any
) -> Mapping[str, Any]:
    """The description of the nominal plant ``config`` (the reference bench by default),
    with ``stated`` changes: what the adapter states while the plant itself differs."""
    base = config if config is not None else reference_bench()
    return describe(base.with_changes(**stated) if stated else base)
