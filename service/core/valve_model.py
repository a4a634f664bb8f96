"""Servovalve flow map and its inverse (paper §2.3).

The observer's control law outputs the mass flows ``q_mP``, ``q_mN`` it wants; the
valves take voltages. Following the paper, the steady-state flow of each valve is a
measured three-dimensional table ``q_m(u, p)`` (command u, chamber pressure p; supply
and exhaust pressures constant), and the command is found by inverting that table
at the measured chamber pressure.

:class:`ValveModel` does both directions:

* :meth:`ValveModel.flow` -- ``q_m(u, p)``, bilinear interpolation of the table;
* :meth:`ValveModel.command` -- the inverse ``u(q_wanted, p)``: at the pressure p the
  table interpolated in p is a piecewise-linear, non-decreasing function of u, which
  is inverted exactly, with saturation, clamping to the command range and a
  defined answer inside a flat (closed-centre dead/overlap) band.

Vectorised versions (:meth:`ValveModel.flow_array`, :meth:`ValveModel.command_array`)
give the same numbers for arrays (offline analysis, plots, tests).

Sign convention (``service.core.params.ValveTable``): flow is *into* the chamber,
kg/s, negative out of it, and non-decreasing in u at every pressure.
"""

from __future__ import annotations

import math
from bisect import bisect_right

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import ParameterError, SampleError
from .params import ValveParams

__all__ = ["ValveModel"]

FloatArray = NDArray[np.float64]


class ValveModel:
    r"""Steady-state flow map ``q_m(u, p)`` of one servovalve and its inverse.

    Forward model: with the command grid ``u_i`` and the pressure grid ``p_j`` of the
    table, for ``u_i ≤ u ≤ u_{i+1}``, ``p_j ≤ p ≤ p_{j+1}``,

    .. math::
        q(u, p) = (1−a)(1−w)\,Q_{i,j} + a(1−w)\,Q_{i+1,j} + (1−a)w\,Q_{i,j+1}
                  + a w\,Q_{i+1,j+1},  \qquad (1)

    ``a = (u − u_i)/(u_{i+1} − u_i)``, ``w = (p − p_j)/(p_{j+1} − p_j)``. The pressure
    is clamped to the table range ``[p_0, p_end]`` (no extrapolation), the command to
    ``[u_min_v, u_max_v]``; where the table does not cover that command range the flow
    is held at its edge value (flat extension).

    Inverse: at fixed p, ``q(·, p)`` is piecewise linear in u with the nodes
    ``q_i(p) = Q_{i,j} + w(Q_{i,j+1} − Q_{i,j})``, non-decreasing. For a wanted flow
    ``q*`` the set of commands that give it is an interval
    ``[u_a, u_b] = {u : |q(u, p) − q*| ≤ tol}`` (``tol`` = ``flat_tolerance_kg_s``,
    default 0, i.e. ``q(u, p) = q*``), and :meth:`command` returns the point of that
    interval nearest ``u_neutral_v``:

    * strictly increasing part: the unique solution;
    * flat level (a closed-centre dead band around u_neutral, or a saturated run):
      ``u_neutral_v`` when it lies in the band, else the band edge nearest to it;
    * a wanted flow just beyond a flat level gives the command just beyond the band's
      edge on that side -- the answer jumps across the band, it never creeps through;
    * ``q* > max q(u, p) + tol`` gives ``u_max_v`` and ``q* < min q(u, p) − tol``
      gives ``u_min_v`` (saturation: the most the valve can do).

    The result is non-decreasing in ``q*`` and ``flow(command(q*, p), p) = q*`` to
    round-off (within ``tol``) over the achievable range
    ``[q(u_min_v, p), q(u_max_v, p)]`` = :meth:`flow_range` ``(p)``
    = ``(−max_flow_out(p), max_flow_in(p))``.

    Parameters
    ----------
    valve : ValveParams
        Command range, neutral command and measured table (axes strictly increasing,
        flow non-decreasing in u; checked by :class:`~service.core.params.ValveTable`).
        The tiny decreases the table validator tolerates (round-off) are removed by a
        running maximum along u, which makes such runs exactly flat.
    flat_tolerance_kg_s : float, optional
        Flow tolerance ``tol ≥ 0`` (kg/s) within which commands count as equivalent;
        use a small positive value for a measured table whose dead band is not exactly
        flat (noise). The inverse then errs by at most ``tol`` in flow, towards neutral.

    Notes
    -----
    Everything is precomputed at construction: the command grid restricted to
    ``[u_min_v, u_max_v]``, the flow columns per pressure and their differences
    between neighbouring pressures, as Python lists. A call is then Python float
    arithmetic on those lists, with two searches (the pressure column, the segment of
    the interpolated column) that start where the previous call ended, and the column of
    the last pressure kept (a check asks for a command and then for its flow at the same
    pressure). These caches change the speed, never the numbers. On this project's
    89 × 41 tables, in the check (``python -m bench.core_speed``): :meth:`command`
    ≈ 0.6 µs, :meth:`flow` ≈ 0.3 µs. The array methods cost ≈ 0.8 µs per element on
    batches of thousands but ≈ 0.2 ms per call, so they are not for the 1 kHz loop.
    """

    __slots__ = (
        "_valve",
        "_tol",
        "_u",
        "_inv_du",
        "_p",
        "_inv_dp",
        "_cols",
        "_dcols",
        "_q",
        "_dq",
        "_u_arr",
        "_p_arr",
        "_un",
        "_np",
        "_nu",
        "_last",
        "_loc",
        "_hint",
        "_jhint",
    )

    def __init__(self, valve: ValveParams, *, flat_tolerance_kg_s: float = 0.0) -> None:
        if not isinstance(valve, ValveParams):
            raise ParameterError(f"valve must be ValveParams, got {type(valve).__name__}")
        tol = float(flat_tolerance_kg_s)
        if not (math.isfinite(tol) and tol >= 0.0):
            raise ParameterError(
                f"flat_tolerance_kg_s must be finite and >= 0, got {flat_tolerance_kg_s!r}"
            )
        table = valve.table
        u_tab = np.asarray(table.u_v, dtype=np.float64)
        p_tab = np.asarray(table.p_pa, dtype=np.float64)
        q_tab = np.asarray(table.qm_kg_s, dtype=np.float64)
        lo, hi = float(valve.u_min_v), float(valve.u_max_v)
        # Command grid on [u_min, u_max]: the table nodes inside plus both ends. Each
        # pressure column is piecewise linear in u, so resampling it at these nodes
        # (np.interp holds the edge values outside the table) keeps the bilinear map.
        inner = u_tab[(u_tab > lo) & (u_tab < hi)]
        u_grid = np.concatenate(([lo], inner, [hi]))
        q = np.empty((u_grid.size, p_tab.size))
        for j in range(p_tab.size):
            q[:, j] = np.interp(u_grid, u_tab, q_tab[:, j])
        q = np.maximum.accumulate(q, axis=0)
        q.setflags(write=False)
        # Differences to the next pressure column; the last column gets zeros, so that
        # p ≥ p_end uses (j = last, w = 0) and reads the last column exactly (with
        # w = 1 the sum c_j + (c_{j+1} − c_j) would round and break exact flat runs).
        dq = np.concatenate((np.diff(q, axis=1), np.zeros((q.shape[0], 1))), axis=1)
        dq.setflags(write=False)
        u_grid.setflags(write=False)
        self._valve = valve
        self._tol = tol
        self._u: list[float] = u_grid.tolist()
        self._inv_du: list[float] = (1.0 / np.diff(u_grid)).tolist()
        self._p: list[float] = p_tab.tolist()
        self._inv_dp: list[float] = (1.0 / np.diff(p_tab)).tolist()
        self._cols: list[list[float]] = [q[:, j].tolist() for j in range(p_tab.size)]
        self._dcols: list[list[float]] = [dq[:, j].tolist() for j in range(p_tab.size)]
        self._q = q
        self._dq = dq
        self._u_arr = u_grid
        self._p_arr = p_tab
        self._un = float(valve.u_neutral_v)
        self._np = p_tab.size
        self._nu = u_grid.size
        self._last = u_grid.size - 1
        # Per-call caches (speed only, never results): the column of the last pressure
        # (nan: none yet) and the segment of the last exact inverse.
        self._loc: tuple[float, float, list[float], list[float]] = (
            math.nan,
            0.0,
            self._cols[0],
            self._dcols[0],
        )
        self._hint = 0
        self._jhint = 0

    # ------------------------------------------------------------------ properties
    @property
    def valve(self) -> ValveParams:
        """The valve parameters the model was built from."""
        return self._valve

    @property
    def u_min(self) -> float:
        """Lowest command, V."""
        return self._u[0]

    @property
    def u_max(self) -> float:
        """Highest command, V."""
        return self._u[-1]

    @property
    def u_neutral(self) -> float:
        """Closed-centre command, V."""
        return self._un

    @property
    def pressure_range(self) -> tuple[float, float]:
        """Pressure range of the table ``(p_0, p_end)``, Pa; p is clamped to it."""
        return self._p[0], self._p[-1]

    @property
    def flat_tolerance_kg_s(self) -> float:
        """The flow tolerance of the inverse, kg/s."""
        return self._tol

    @property
    def command_grid(self) -> FloatArray:
        """The command nodes on ``[u_min, u_max]`` used by the model, V (read-only)."""
        return self._u_arr

    # ------------------------------------------------------------------ scalar path
    def _column(self, p: float) -> tuple[float, float, list[float], list[float]]:
        """``(p, w, Q_j, ΔQ_j)``: the table interpolated at pressure p is the column
        ``Q_j + w·ΔQ_j``, ``p_j ≤ p < p_{j+1}``, ``w = (p − p_j)/(p_{j+1} − p_j)`` (eq. 1),
        p clamped to the table range; kept as the last column (``_loc``).

        The check asks for a command and then for the flow of that command at the same
        pressure: the second call finds the column without a search. Between samples the
        pressure moves little, so j is first looked for where it was last time.
        (:meth:`command` has this inline.)
        """
        if not (p > 0.0 and p - p == 0.0):  # p - p is nan for ±inf
            raise SampleError(f"chamber pressure must be a finite absolute pressure > 0, got {p!r}")
        pp = self._p
        if p <= pp[0]:
            loc = (p, 0.0, self._cols[0], self._dcols[0])
        elif p >= pp[-1]:
            loc = (p, 0.0, self._cols[-1], self._dcols[-1])
        else:
            j = self._jhint
            if not pp[j] <= p < pp[j + 1]:  # the unique j of bisect_right(pp, p) - 1
                j = bisect_right(pp, p) - 1
                self._jhint = j
            loc = (p, (p - pp[j]) * self._inv_dp[j], self._cols[j], self._dcols[j])
        self._loc = loc
        return loc

    def _locate(self, p: float) -> tuple[int, float]:
        """Pressure column j and weight w in [0, 1); p clamped to the table range."""
        if not (p > 0.0 and math.isfinite(p)):
            raise SampleError(f"chamber pressure must be a finite absolute pressure > 0, got {p!r}")
        pp = self._p
        if p <= pp[0]:
            return 0, 0.0
        if p >= pp[-1]:
            return self._np - 1, 0.0
        j = bisect_right(pp, p) - 1
        return j, (p - pp[j]) * self._inv_dp[j]

    def flow(self, u: float, p: float) -> float:
        """Mass flow into the chamber ``q_m(u, p)``, kg/s.

        Parameters
        ----------
        u : float
            Command, V; clamped to ``[u_min_v, u_max_v]``.
        p : float
            Absolute chamber pressure, Pa; clamped to the table's pressure range.

        Raises
        ------
        SampleError
            If ``u`` or ``p`` is not finite, or ``p ≤ 0``.
        """
        if u - u != 0.0:  # nan or ±inf
            raise SampleError(f"valve command must be finite, got {u!r}")
        loc = self._loc
        if p != loc[0]:
            loc = self._column(p)
        _, w, c0, d = loc
        uu = self._u
        if u <= uu[0]:
            return c0[0] + w * d[0]
        if u >= uu[-1]:
            return c0[-1] + w * d[-1]
        i = bisect_right(uu, u) - 1
        a = (u - uu[i]) * self._inv_du[i]
        q0 = c0[i] + w * d[i]
        i += 1
        q1 = c0[i] + w * d[i]
        return q0 + a * (q1 - q0)

    def flow_range(self, p: float) -> tuple[float, float]:
        """Achievable flows at pressure p: ``(q(u_min, p), q(u_max, p))``, kg/s, signed."""
        j, w = self._locate(p)
        c0 = self._cols[j]
        d = self._dcols[j]
        return c0[0] + w * d[0], c0[-1] + w * d[-1]

    def max_flow_in(self, p: float) -> float:
        """Largest flow into the chamber at pressure p, ``q(u_max, p)``, kg/s (signed).

        Positive while p is below the supply pressure; 0 (or the leakage) at supply.
        """
        j, w = self._locate(p)
        c0 = self._cols[j]
        return c0[-1] + w * self._dcols[j][-1]

    def max_flow_out(self, p: float) -> float:
        """Largest flow *out of* the chamber at pressure p, ``−q(u_min, p)``, kg/s.

        A magnitude: positive while p is above the exhaust pressure.
        """
        j, w = self._locate(p)
        return -(self._cols[j][0] + w * self._dcols[j][0])

    def neutral_flow(self, p: float) -> float:
        """Flow at the neutral command, ``q(u_neutral_v, p)``, kg/s (the centre leakage)."""
        return self.flow(self._un, p)

    def command(self, q_wanted: float, p: float) -> float:
        """Command that gives the mass flow ``q_wanted`` at chamber pressure ``p``, V.

        See the class docstring for the rules (exact inverse, nearest-neutral point of
        a flat band, saturation to ``u_min_v``/``u_max_v``).

        Parameters
        ----------
        q_wanted : float
            Wanted mass flow into the chamber, kg/s (negative: out of it).
        p : float
            Absolute chamber pressure, Pa; clamped to the table's pressure range.

        Returns
        -------
        float
            Command in ``[u_min_v, u_max_v]``, V.

        Raises
        ------
        SampleError
            If ``q_wanted`` or ``p`` is not finite, or ``p ≤ 0``.

        Notes
        -----
        On a strictly increasing part (``tol = 0``) the answer is the linear inverse on the
        segment ``i`` with ``q_i(p) < q* ≤ q_{i+1}(p)``: on a non-decreasing column that
        segment is unique, so it is first looked for where the previous call found it and
        next to it (the commands of a check move little between samples), and only then
        bisected.
        """
        if q_wanted - q_wanted != 0.0:  # nan or ±inf
            raise SampleError(f"wanted mass flow must be finite, got {q_wanted!r}")
        loc = self._loc
        if p != loc[0]:  # self._column(p), inline (one call less per sample)
            if not (p > 0.0 and p - p == 0.0):
                raise SampleError(
                    f"chamber pressure must be a finite absolute pressure > 0, got {p!r}"
                )
            pp = self._p
            if p <= pp[0]:
                loc = (p, 0.0, self._cols[0], self._dcols[0])
            elif p >= pp[-1]:
                loc = (p, 0.0, self._cols[-1], self._dcols[-1])
            else:
                j = self._jhint
                if not pp[j] <= p < pp[j + 1]:
                    j = bisect_right(pp, p) - 1
                    self._jhint = j
                loc = (p, (p - pp[j]) * self._inv_dp[j], self._cols[j], self._dcols[j])
            self._loc = loc
        _, w, c0, d = loc
        last = self._last
        tol = self._tol
        q_lo = c0[0] + w * d[0]
        q_hi = c0[last] + w * d[last]
        if q_wanted > q_hi + tol:
            return self._u[last]
        if q_wanted < q_lo - tol:
            return self._u[0]
        if tol == 0.0 and q_lo < q_wanted < q_hi:
            # The segment lo with q_lo < q* ≤ q_hi, hi = lo + 1: the previous one, one of
            # its neighbours, or bisect.
            lo = self._hint
            hi = lo + 1
            qa = c0[lo] + w * d[lo]
            qb = c0[hi] + w * d[hi]
            if qa < q_wanted <= qb:
                pass
            elif q_wanted <= qa and lo > 0 and c0[lo - 1] + w * d[lo - 1] < q_wanted:
                hi = lo
                lo -= 1
                qb = qa
                qa = c0[lo] + w * d[lo]
                self._hint = lo
            elif q_wanted > qb and hi < last and q_wanted <= c0[hi + 1] + w * d[hi + 1]:
                lo = hi
                hi += 1
                qa = qb
                qb = c0[hi] + w * d[hi]
                self._hint = lo
            else:
                lo, hi = 0, last
                while hi - lo > 1:
                    mid = (lo + hi) >> 1
                    if c0[mid] + w * d[mid] < q_wanted:
                        lo = mid
                    else:
                        hi = mid
                qa = c0[lo] + w * d[lo]
                qb = c0[hi] + w * d[hi]
                self._hint = lo
            if q_wanted < qb:
                uu = self._u
                ua = uu[lo]
                return ua + (q_wanted - qa) / (qb - qa) * (uu[hi] - ua)
        ua, ub = self._interval(c0, d, w, q_wanted - tol, q_wanted + tol)
        un = self._un
        if un <= ua or ub <= ua:  # (ub < ua only by round-off on a steep segment)
            return ua
        if un >= ub:
            return ub
        return un

    def command_interval(self, q_wanted: float, p: float) -> tuple[float, float]:
        """All commands giving ``q_wanted`` (within the tolerance): ``(u_a, u_b)``, V.

        ``u_a == u_b`` on a strictly increasing part; ``u_a < u_b`` on a flat band
        (dead band, saturated run). For an unreachable flow the saturated command is
        returned as a degenerate interval.

        Raises
        ------
        SampleError
            If ``q_wanted`` or ``p`` is not finite, or ``p ≤ 0``.
        """
        if not math.isfinite(q_wanted):
            raise SampleError(f"wanted mass flow must be finite, got {q_wanted!r}")
        j, w = self._locate(p)
        c0 = self._cols[j]
        d = self._dcols[j]
        last = self._nu - 1
        tol = self._tol
        if q_wanted > c0[last] + w * d[last] + tol:
            return self._u[last], self._u[last]
        if q_wanted < c0[0] + w * d[0] - tol:
            return self._u[0], self._u[0]
        return self._interval(c0, d, w, q_wanted - tol, q_wanted + tol)

    def _interval(
        self, c0: list[float], d: list[float], w: float, qa_t: float, qb_t: float
    ) -> tuple[float, float]:
        """``(min{u : q(u) ≥ qa_t}, max{u : q(u) ≤ qb_t})`` on the column ``c0 + w·d``.

        Requires ``q(u_min) − 0 ≤ qb_t`` and ``qa_t ≤ q(u_max)`` (checked by callers).
        """
        uu = self._u
        last = self._nu - 1
        # Lower inverse of qa_t.
        if c0[0] + w * d[0] >= qa_t:
            ua = uu[0]
        else:
            lo, hi = 0, last  # invariant: q_lo < qa_t ≤ q_hi
            while hi - lo > 1:
                mid = (lo + hi) >> 1
                if c0[mid] + w * d[mid] < qa_t:
                    lo = mid
                else:
                    hi = mid
            q0 = c0[lo] + w * d[lo]
            q1 = c0[hi] + w * d[hi]
            ua = uu[lo] + (qa_t - q0) / (q1 - q0) * (uu[hi] - uu[lo])
        # Upper inverse of qb_t.
        if c0[last] + w * d[last] <= qb_t:
            ub = uu[last]
        else:
            lo, hi = 0, last  # invariant: q_lo ≤ qb_t < q_hi
            while hi - lo > 1:
                mid = (lo + hi) >> 1
                if c0[mid] + w * d[mid] <= qb_t:
                    lo = mid
                else:
                    hi = mid
            q0 = c0[lo] + w * d[lo]
            q1 = c0[hi] + w * d[hi]
            ub = uu[lo] + (qb_t - q0) / (q1 - q0) * (uu[hi] - uu[lo])
        return ua, ub

    # ------------------------------------------------------------------ arrays
    def _locate_array(self, p: FloatArray) -> tuple[NDArray[np.intp], FloatArray]:
        """Vectorised :meth:`_locate` (same arithmetic, so the same numbers)."""
        if not np.all(np.isfinite(p)) or np.any(p <= 0.0):
            raise SampleError("chamber pressures must be finite absolute pressures > 0")
        pa = self._p_arr
        j = np.clip(np.searchsorted(pa, p, side="right") - 1, 0, self._np - 1)
        inv = np.append(np.asarray(self._inv_dp), 0.0)
        w = np.where(p <= pa[0], 0.0, (p - pa[j]) * inv[j])
        return j, w

    def _node(self, i: NDArray[np.intp], j: NDArray[np.intp], w: FloatArray) -> FloatArray:
        """Interpolated node flows ``Q[i, j] + w·ΔQ[i, j]`` (as the scalar path), kg/s."""
        out: FloatArray = self._q[i, j] + w * self._dq[i, j]
        return out

    def _bisect(
        self,
        j: NDArray[np.intp],
        w: FloatArray,
        target: FloatArray,
        strict: bool,
    ) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
        """Vectorised bracket search over the interpolated column (the scalar loops).

        ``strict``: keep ``q_lo < target ≤ q_hi``; else ``q_lo ≤ target < q_hi``.
        """
        lo = np.zeros(target.shape, dtype=np.intp)
        hi = np.full(target.shape, self._nu - 1, dtype=np.intp)
        for _ in range((self._nu - 1).bit_length()):
            active = hi - lo > 1
            if not np.any(active):
                break
            mid = (lo + hi) >> 1
            qm = self._node(mid, j, w)
            go = (qm < target) if strict else (qm <= target)
            lo = np.where(active & go, mid, lo)
            hi = np.where(active & ~go, mid, hi)
        return lo, hi

    def _prepare_array(
        self, x: ArrayLike, p: ArrayLike, what: str
    ) -> tuple[tuple[int, ...], FloatArray, NDArray[np.intp], FloatArray]:
        """Broadcast ``x`` with ``p``, check ``x`` finite, locate the pressures."""
        xb, pb = np.broadcast_arrays(
            np.asarray(x, dtype=np.float64), np.asarray(p, dtype=np.float64)
        )
        xf = xb.ravel()
        if not np.all(np.isfinite(xf)):
            raise SampleError(f"{what} must be finite")
        j, w = self._locate_array(pb.ravel())
        return xb.shape, xf, j, w

    def flow_array(self, u: ArrayLike, p: ArrayLike) -> FloatArray:
        """Vectorised :meth:`flow`; ``u`` and ``p`` broadcast together, kg/s.

        Raises
        ------
        SampleError
            If any value is not finite or a pressure is ≤ 0.
        """
        shape, uf, j, w = self._prepare_array(u, p, "valve commands")
        ug = self._u_arr
        i = np.clip(np.searchsorted(ug, uf, side="right") - 1, 0, self._nu - 2)
        a = (uf - ug[i]) * np.asarray(self._inv_du)[i]
        q0 = self._node(i, j, w)
        q1 = self._node(i + 1, j, w)
        q = q0 + a * (q1 - q0)
        q = np.where(uf <= ug[0], self._node(np.zeros_like(i), j, w), q)
        q = np.where(uf >= ug[-1], self._node(np.full_like(i, self._nu - 1), j, w), q)
        out: FloatArray = q.reshape(shape)
        return out

    def command_array(self, q_wanted: ArrayLike, p: ArrayLike) -> FloatArray:
        """Vectorised :meth:`command`; ``q_wanted`` and ``p`` broadcast together, V.

        The same arithmetic as the scalar path (vectorised bisection), so the same
        numbers; for batches (analysis, plots), not the 1 kHz loop.

        Raises
        ------
        SampleError
            If any value is not finite or a pressure is ≤ 0.
        """
        shape, qf, j, w = self._prepare_array(q_wanted, p, "wanted mass flows")
        ug = self._u_arr
        last = self._nu - 1
        tol = self._tol
        zero = np.zeros(qf.shape, dtype=np.intp)
        q_lo = self._node(zero, j, w)
        q_hi = self._node(zero + last, j, w)
        qa_t = qf - tol
        qb_t = qf + tol
        with np.errstate(divide="ignore", invalid="ignore"):
            lo, hi = self._bisect(j, w, qa_t, strict=True)
            q0 = self._node(lo, j, w)
            q1 = self._node(hi, j, w)
            ua = ug[lo] + (qa_t - q0) / (q1 - q0) * (ug[hi] - ug[lo])
            unique = (tol == 0.0) & (q_lo < qf) & (qf < q_hi) & (qf < q1)
            ua = np.where(q_lo >= qa_t, ug[0], ua)
            lo, hi = self._bisect(j, w, qb_t, strict=False)
            q0 = self._node(lo, j, w)
            q1 = self._node(hi, j, w)
            ubv = ug[lo] + (qb_t - q0) / (q1 - q0) * (ug[hi] - ug[lo])
            ubv = np.where(q_hi <= qb_t, ug[last], ubv)
        un = self._un
        u = np.where((un <= ua) | (ubv <= ua), ua, np.where(un >= ubv, ubv, un))
        u = np.where(unique, ua, u)
        u = np.where(qf < q_lo - tol, ug[0], u)
        u = np.where(qf > q_hi + tol, ug[last], u)
        out: FloatArray = u.reshape(shape)
        return out

    def __repr__(self) -> str:
        return (
            f"ValveModel(u=[{self.u_min}, {self.u_max}] V, neutral {self._un} V, "
            f"p=[{self._p[0]}, {self._p[-1]}] Pa, {self._nu}x{self._np} nodes, "
            f"tol={self._tol} kg/s)"
        )
