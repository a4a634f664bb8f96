"""The adapter core's per-tick work for many actuators at once, compiled: valve commands,
and the plant controller's hold loop.

While the service drives an actuator's valves, a tick of the networked adapter
(:mod:`plant_adapter.zenoh_adapter`) usually brings it one valve command and nothing
else. :func:`apply_commands` takes every such actuator's commands of the tick in one
compiled call: it is :meth:`SimActuator.advance_to
<plant_adapter.sim.adapter_core.SimActuator.advance_to>` for that case, with the same
segments (a command switches the valves at its arrival), the same lateness rule, the
same clamping and counting, so the fleet follows the same trajectory bit for bit
(``tests/sim/test_sim_fleet.py``). A command that arrives after the tick waits for a
later one, as in the core's pending list; an actuator whose tick has anything else (a
deadline falling due) is left untouched and goes through its core.

While the plant's controller holds an actuator's chambers (after a missed deadline, or
resting pressurised) its every sample runs two pressure loops in Python
(:class:`~plant_adapter.sim.controller.PlantController`). :func:`apply_holds` runs them
for every held actuator of a tick in one compiled call, with the same arithmetic (the
service's stall, which puts every actuator on hold at once, would otherwise cost the
plant ≈ 45 µs per actuator and sample, and make it fall behind when it can least
afford to).

Both kernels reproduce :meth:`PlantFleet.set_valves_one
<plant_adapter.sim.fleet.PlantFleet.set_valves_one>` for valves whose spool set point
is the plain linear map of the command (:func:`compiled_valves` checks it on each
valve's own functions); the others take the core's path.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ._ops import FloatArray
from .fleet import _PN, _PP, _Y, PlantFleet, _edge, _jit, _run_segments
from .valve import ValvePhysics

__all__ = ["apply_commands", "apply_holds", "compiled_valves", "warm_up"]


@_jit
def _spool_of(u: float, lo: float, hi: float, mid: float) -> float:
    """ValvePhysics.command_to_spool_scalar: the spool set point of a command (V)."""
    u = lo if lo > u else u  # min(max(u, lo), hi), as Python evaluates it
    u = hi if hi < u else u
    if u >= mid:
        return (u - mid) / (hi - mid)
    return (u - mid) / (mid - lo)


@_jit
def _set_valves_one(
    u: FloatArray,
    inp: FloatArray,
    lim: FloatArray,
    clamps: NDArray[np.int64],
    i: int,
    u_p: float,
    u_n: float,
) -> None:
    """PlantFleet.set_valves_one for a valve whose set point is the plain map."""
    cp = lim[i, 0] if lim[i, 0] > u_p else u_p
    cp = lim[i, 1] if lim[i, 1] < cp else cp
    cn = lim[i, 3] if lim[i, 3] > u_n else u_n
    cn = lim[i, 4] if lim[i, 4] < cn else cn
    if cp != u_p or cn != u_n:
        clamps[i] += 1
    u[i, 0] = cp
    u[i, 1] = cn
    inp[i, 0] = _spool_of(cp, lim[i, 0], lim[i, 1], lim[i, 2])
    inp[i, 1] = _spool_of(cn, lim[i, 3], lim[i, 4], lim[i, 5])


@_jit
def _record_one(
    prm: FloatArray,
    st: FloatArray,
    zc: FloatArray,
    t: FloatArray,
    inp: FloatArray,
    hmax: FloatArray,
    seg_n: NDArray[np.int64],
    seg: FloatArray,
    i: int,
    dt: float,
) -> None:
    """PlantFleet.record: a segment of ``dt`` for actuator ``i`` (integrating every recorded
    segment first when its buffer is full)."""
    k = seg_n[i]
    if k == seg.shape[1]:
        _run_segments(prm, st, zc, seg_n, seg)
        k = 0
    seg[i, k, 0] = dt
    seg[i, k, 1] = inp[i, 0]
    seg[i, k, 2] = inp[i, 1]
    seg[i, k, 3] = inp[i, 2]
    seg[i, k, 4] = hmax[i]
    seg_n[i] = k + 1
    t[i] += dt


@_jit
def _commands_fit(
    t0: float, t_end: float, d: float, cmd: FloatArray, k0: int, k1: int, held: bool
) -> int:
    """Dry run of SimActuator.advance_to over the commands ``k0:k1``: how many of them it
    takes by ``t_end`` (the others arrive later), or −1 if a deadline falls due by then or
    (``held``: the plant's controller holds the chambers) one arrives in time."""
    t = t0
    k = k0
    while t < t_end - 1e-12:
        nxt = t_end
        if k < k1 and cmd[k, 0] < nxt:
            nxt = cmd[k, 0] if cmd[k, 0] > t else t
        if t < d < nxt:
            return -1
        if nxt > t:
            t += nxt - t
        while k < k1 and cmd[k, 0] <= t + 1e-12:
            if not t > cmd[k, 1] + 1e-12:
                if held:  # in time: the service takes the valves back (the core does that)
                    return -1
                d = cmd[k, 1]
            k += 1
        if t >= d - 1e-12:
            return -1
    return k - k0 if d > t_end + 1e-12 else -1


@_jit
def _apply_commands(
    prm: FloatArray,
    st: FloatArray,
    zc: FloatArray,
    t: FloatArray,
    inp: FloatArray,
    hmax: FloatArray,
    seg_n: NDArray[np.int64],
    seg: FloatArray,
    u: FloatArray,
    lim: FloatArray,
    clamps: NDArray[np.int64],
    t_end: float,
    act: NDArray[np.int64],
    start: NDArray[np.int64],
    state: FloatArray,
    core_lim: FloatArray,
    cmd: FloatArray,
    out: FloatArray,
) -> None:
    """SimActuator.advance_to(t_end) for actuators in service mode whose only events up to
    ``t_end`` are the valve commands ``start[a]:start[a+1]``, ``cmd[k] = (arrival,
    deadline, u_p, u_n)`` sorted by arrival, applied as SimActuator._apply does
    (``state[a] = (horizon, deadline in force, held)``, ``core_lim[i]`` the core's
    limits); or held ones whose commands all arrive too late (counted, not applied).

    ``out[a] = (done, applied, clamped, late, deadline, last_t, taken)``; an actuator whose
    tick does not fit (:func:`_commands_fit`, or the tick reaches its horizon) is left
    untouched with ``done = 0``.
    """
    for a in range(act.shape[0]):
        i = act[a]
        k0, k1 = start[a], start[a + 1]
        d = state[a, 1]
        out[a, 0] = 0.0
        held = state[a, 2] != 0.0
        taken = _commands_fit(t[i], t_end, d, cmd, k0, k1, held)
        if not (state[a, 0] > t_end + 1e-12 and taken >= 0):
            continue
        lo_p, hi_p, mid_p, lo_n, hi_n, mid_n = (
            core_lim[i, 0], core_lim[i, 1], core_lim[i, 2],
            core_lim[i, 3], core_lim[i, 4], core_lim[i, 5],
        )  # fmt: skip
        applied = clamped = late = 0
        last_t = math.nan
        k = k0
        while True:
            tt = t[i]
            if tt >= t_end - 1e-12:
                break
            nxt = t_end
            if k < k1 and cmd[k, 0] < nxt:
                nxt = cmd[k, 0] if cmd[k, 0] > tt else tt
            if nxt > tt:
                _record_one(prm, st, zc, t, inp, hmax, seg_n, seg, i, nxt - tt)
                tt = t[i]
            while k < k1 and cmd[k, 0] <= tt + 1e-12:
                if tt > cmd[k, 1] + 1e-12:
                    late += 1
                else:
                    up, un = cmd[k, 2], cmd[k, 3]
                    hit = False
                    if not lo_p <= up <= hi_p:  # out of range or NaN
                        hit = True
                        up = mid_p if not math.isfinite(up) else (lo_p if lo_p > up else hi_p)
                    if not lo_n <= un <= hi_n:
                        hit = True
                        un = mid_n if not math.isfinite(un) else (lo_n if lo_n > un else hi_n)
                    if hit:
                        clamped += 1
                    applied += 1
                    d = cmd[k, 1]
                    last_t = tt
                    _set_valves_one(u, inp, lim, clamps, i, up, un)
                k += 1
        out[a, 0] = 1.0
        out[a, 1] = applied
        out[a, 2] = clamped
        out[a, 3] = late
        out[a, 4] = d
        out[a, 5] = last_t
        out[a, 6] = taken


@_jit
def _spool_for_flow(hp: FloatArray, o: int, q: float, p: float) -> float:
    """controller.spool_for_flow with the catalogue valve's constants ``hp[o:o+8]`` and the
    reservoirs ``hp[5:9]``."""
    sp, stk, ep, etk = hp[5], hp[6], hp[7], hp[8]
    d, k_s, k_e = hp[o], hp[o + 1], hp[o + 2]
    b, bl, xl, kl, k0 = hp[o + 3], hp[o + 4], hp[o + 5], hp[o + 6], hp[o + 7]
    a = _edge(sp, stk, p, stk, 1.0, b, bl, xl, kl, k0)[0]
    e = _edge(ep, etk, p, stk, 1.0, b, bl, xl, kl, k0)[0]
    cap_in = k_s * (0.0 if 0.0 > a else a)
    cap_out = k_e * (0.0 if 0.0 > -e else -e)
    if q >= cap_in * 2.0 * d:
        s = q / cap_in - d if cap_in > 0.0 else 1.0
    elif q <= -cap_out * 2.0 * d:
        s = d + q / cap_out if cap_out > 0.0 else -1.0
    else:
        tot = cap_in + cap_out
        s = (q - d * (cap_in - cap_out)) / tot if tot > 0.0 else 0.0
    return -1.0 if s < -1.0 else (1.0 if s > 1.0 else s)


@_jit
def _hold_loop(
    hp: FloatArray, j: int, ref: float, p: float, integ: float, dt: float
) -> tuple[float, float]:
    """One chamber of PlantController.update in hold mode: (new integral, command V)."""
    e = ref - p
    ii = integ + e * dt
    lim = hp[4]
    ii = -lim if ii < -lim else (lim if ii > lim else ii)
    q = hp[j] * (0.0 + (e + ii / hp[3]) / hp[2])
    s = _spool_for_flow(hp, 9 + 8 * j, q, p)
    un, umax, umin = hp[25 + 3 * j], hp[26 + 3 * j], hp[27 + 3 * j]
    if s >= 0.0:
        return ii, un + s * (umax - un)
    return ii, un + s * (un - umin)


@_jit
def _apply_holds(
    st: FloatArray,
    inp: FloatArray,
    u: FloatArray,
    lim: FloatArray,
    clamps: NDArray[np.int64],
    act: NDArray[np.int64],
    readings: FloatArray,
    params: FloatArray,
    inputs: FloatArray,
    out: FloatArray,
) -> None:
    """SimActuator._control for held actuators ``act`` at their sample (:func:`apply_holds`)."""
    for a in range(act.shape[0]):
        i = act[a]
        hp = params[a]
        dt, ref_p, ref_n, i_p, i_n = (
            inputs[a, 0], inputs[a, 1], inputs[a, 2], inputs[a, 3], inputs[a, 4],
        )  # fmt: skip
        mdf, mdy = inputs[a, 8], inputs[a, 9]
        if inputs[a, 5] != 0.0:  # the check's true excursions, before the loop acts
            df = abs(hp[31] * (st[i, _PP] - st[i, _PN]) - inputs[a, 6])
            dy = abs(st[i, _Y] - inputs[a, 7])
            mdf = df if df > mdf else mdf
            mdy = dy if dy > mdy else mdy
        i_p, u_p = _hold_loop(hp, 0, ref_p, readings[a, 0], i_p, dt)
        i_n, u_n = _hold_loop(hp, 1, ref_n, readings[a, 1], i_n, dt)
        _set_valves_one(u, inp, lim, clamps, i, u_p, u_n)
        out[a, 0] = i_p
        out[a, 1] = i_n
        out[a, 2] = mdf
        out[a, 3] = mdy


def _linear_set_point(vm: ValvePhysics) -> bool:
    """True if ``vm``'s spool set point is the map :func:`_spool_of` computes, without
    memory: checked against the valve's own :meth:`ValvePhysics.command_to_spool_scalar`
    over and beyond the command range, and its hysteresis (``play``), where modelled."""
    cfg = vm.config
    lo, hi, mid = cfg.u_min_v, cfg.u_max_v, cfg.u_neutral_v
    probes = [*np.linspace(lo - 1.0, hi + 1.0, 121).tolist(), mid, mid - 1e-3, mid + 1e-3]
    if any(vm.command_to_spool_scalar(u) != _spool_of(u, lo, hi, mid) for u in probes):
        return False
    play: Any = getattr(vm, "play", None)  # a valve instance's hysteresis, where modelled
    return play is None or all(play(x, y) == x for x, y in ((0.5, -0.5), (-0.5, 0.5)))


def compiled_valves(fleet: PlantFleet) -> NDArray[np.bool_]:
    """Per actuator, whether :func:`apply_commands` may set its valves (both valves have the
    plain set point; see the module docstring)."""
    return np.array(
        [all(_linear_set_point(vm) for vm in pair) for pair in fleet._vm], dtype=np.bool_
    )


def apply_commands(
    fleet: PlantFleet,
    t_end: float,
    act: NDArray[np.int64],
    start: NDArray[np.int64],
    state: FloatArray,
    limits: FloatArray,
    commands: FloatArray,
) -> FloatArray:
    """Integrate actuators ``act`` of ``fleet`` up to ``t_end``, switching their valves at the
    arrival of each of their commands (one compiled call for all of them).

    Parameters
    ----------
    fleet : PlantFleet
        The plant; its actuators ``act`` must pass :func:`compiled_valves`.
    t_end : float, s
        End of the tick.
    act : ndarray of int64, shape (A,)
        Fleet indices of the actuators.
    start : ndarray of int64, shape (A + 1,)
        Actuator ``act[a]``'s commands are ``start[a]:start[a + 1]``, in the order
        :meth:`SimActuator.submit <plant_adapter.sim.adapter_core.SimActuator.submit>`
        keeps (by arrival, clamped to the actuator's plant time; ties in order).
    state : ndarray, shape (A, 3)
        Per actuator its
        :meth:`~plant_adapter.sim.adapter_core.SimActuator.command_horizon` (an
        actuator whose tick reaches it is left alone), the deadline of the command in
        force before the tick, and 0; or, for an actuator whose chambers the plant's
        controller holds, its
        :meth:`~plant_adapter.sim.adapter_core.SimActuator.hold_horizon`, +inf and 1:
        then only commands that all arrive after their deadline fit (they are
        counted; the loops run at the sample, :func:`apply_holds`).
    limits : ndarray, shape (N, 6)
        Per fleet actuator ``(u_min, u_max, u_neutral)`` of the P then N valve (the
        description's, :attr:`~plant_adapter.sim.adapter_core.SimActuator.limits`), V.
    commands : ndarray, shape (K, 4)
        ``(arrival, deadline, u_p, u_n)`` of each command: plant time of arrival,
        ``t + valid_for_s``, V, V.

    Returns
    -------
    ndarray, shape (A, 7)
        Per actuator ``(done, applied, clamped, late, deadline, last_t, taken)``:
        ``done`` is 0 if its tick did not fit (a deadline falls due, or a command
        comes in time for a held actuator), and then it is untouched; otherwise the
        commands applied, of which clamped, those that arrived after their deadline
        (not applied), the deadline in force, the plant time of the last application
        (:meth:`~plant_adapter.sim.adapter_core.SimActuator.commit_commands`), and
        how many of its commands the tick took: the others arrive after ``t_end``
        and wait, in order, for a later tick (the core's pending list).
    """
    out = np.empty((act.shape[0], 7))
    f = fleet
    _apply_commands(
        f._prm, f._st, f._zc, f._t, f._inp, f._hmax, f._seg_n, f._seg, f._u, f._lim,
        f._clamps, float(t_end), act, start, state, limits, commands, out,
    )  # fmt: skip
    f._pending = True
    return out


def apply_holds(
    fleet: PlantFleet,
    act: NDArray[np.int64],
    readings: FloatArray,
    params: FloatArray,
    inputs: FloatArray,
) -> FloatArray:
    """The plant controller's hold loop at one sample of each held actuator ``act``, as
    :meth:`SimActuator.emit_due <plant_adapter.sim.adapter_core.SimActuator.emit_due>`
    runs it (``_control``: the check's true excursions, then
    :meth:`PlantController.update <plant_adapter.sim.controller.PlantController.update>`
    and the valves set), in one compiled call. The fleet must be integrated to the
    sample and flushed.

    Parameters
    ----------
    fleet : PlantFleet
        The plant; its actuators ``act`` must pass :func:`compiled_valves`.
    act : ndarray of int64, shape (A,)
        Fleet indices of the actuators (each in
        :meth:`~plant_adapter.sim.adapter_core.SimActuator.hold_horizon`).
    readings : ndarray, shape (A, 2)
        Their pressure readings at the sample, Pa abs.
    params : ndarray, shape (A, 32)
        Their controllers'
        :meth:`~plant_adapter.sim.controller.PlantController.hold_params`.
    inputs : ndarray, shape (A, 10)
        Their :meth:`~plant_adapter.sim.adapter_core.SimActuator.hold_inputs`.

    Returns
    -------
    ndarray, shape (A, 4)
        Per actuator the loops' new integrals and the tracked maxima of ``|F − F0|``
        and ``|y − y0|``
        (:meth:`~plant_adapter.sim.adapter_core.SimActuator.hold_commit`).
    """
    out = np.empty((act.shape[0], 4))
    f = fleet
    _apply_holds(f._st, f._inp, f._u, f._lim, f._clamps, act, readings, params, inputs, out)
    return out


def warm_up() -> None:
    """Compile (or load from Numba's cache) the kernel now, with the real argument types, so
    that its first call does not stall a real-time loop."""
    from .config import reference_bench
    from .controller import PlantController

    cfg = reference_bench()
    f = PlantFleet([cfg], y0=0.0, seeds=0)
    one = np.zeros(1, dtype=np.int64)
    apply_commands(
        f, 1e-3, one, np.array([0, 1], dtype=np.int64), np.ones((1, 3)), f._lim.copy(),
        np.array([[5e-4, 1.0, 5.0, 5.0]]),
    )  # fmt: skip
    ctl = PlantController(cfg, 0.0, "hold", (3e5, 3e5), 2.0)
    f.flush()
    apply_holds(
        f, one, np.full((1, 2), 3e5), np.array([ctl.hold_params()]),
        np.array([[1e-3, 3e5, 3e5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0]]),
    )  # fmt: skip
