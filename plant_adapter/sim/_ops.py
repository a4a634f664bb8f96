"""Two interchangeable arithmetic back ends for the plant's equations.

The plant's equations are written once, as generic functions of a value type
``X`` that is either a Python ``float`` (one run: no NumPy call overhead, which
dominates for arrays of one element) or a ``NDArray[np.float64]`` of shape
``(n,)`` (``n`` independent runs, vectorised). Plain arithmetic (``+ - * / **``,
comparisons, ``abs``, ``&``, ``|``) is the same for both; the few operations that
differ (selection, square root, exponential, clipping, sign, logical not) go
through an :class:`Ops` instance, :data:`SCALAR` or :data:`VECTOR`.

Conditions are ``bool`` for the scalar back end and boolean arrays for the vector
one; they are typed :data:`Cond` (``Any``) because they never mix with values.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

__all__ = ["X", "Cond", "FloatArray", "Ops", "ScalarOps", "VectorOps", "SCALAR", "VECTOR"]

FloatArray = NDArray[np.float64]
X = TypeVar("X", float, FloatArray)
Cond = Any  # bool (scalar back end) or NDArray[np.bool_] (vector back end)


class Ops(ABC, Generic[X]):
    """The operations whose spelling differs between floats and arrays (an interface:
    :class:`ScalarOps` and the vector back end implement every method)."""

    @abstractmethod
    def where(self, c: Cond, a: X | float, b: X | float) -> X:
        """``a`` where ``c`` holds, else ``b`` (both are evaluated)."""
        ...

    @abstractmethod
    def sqrt(self, a: X) -> X:
        """Square root of a non-negative value."""
        ...

    @abstractmethod
    def exp(self, a: X) -> X:
        """Exponential."""
        ...

    @abstractmethod
    def clip(self, a: X, lo: float, hi: float) -> X:
        """``min(max(a, lo), hi)``."""
        ...

    @abstractmethod
    def maximum(self, a: X, b: X) -> X:
        """Element-wise maximum."""
        ...

    @abstractmethod
    def minimum(self, a: X, b: X) -> X:
        """Element-wise minimum."""
        ...

    @abstractmethod
    def sign(self, a: X) -> X:
        """Sign, with ``sign(0) = 0`` (seed eq. 7)."""
        ...

    @abstractmethod
    def logical_not(self, c: Cond) -> Cond:
        """Negation of a condition (``~`` is wrong for Python bools)."""
        ...

    @abstractmethod
    def all_zero(self, a: X) -> bool:
        """True if every element is exactly 0 (lets a caller skip work whose result is 0)."""
        ...


class ScalarOps(Ops[float]):
    """Back end for one run: Python floats and the ``math`` module."""

    def where(self, c: Cond, a: float, b: float) -> float:
        return a if c else b

    def sqrt(self, a: float) -> float:
        return math.sqrt(a)

    def exp(self, a: float) -> float:
        return math.exp(a)

    def clip(self, a: float, lo: float, hi: float) -> float:
        return lo if a < lo else (hi if a > hi else a)

    def maximum(self, a: float, b: float) -> float:
        return a if a >= b else b

    def minimum(self, a: float, b: float) -> float:
        return a if a <= b else b

    def sign(self, a: float) -> float:
        return 1.0 if a > 0.0 else (-1.0 if a < 0.0 else 0.0)

    def logical_not(self, c: Cond) -> Cond:
        return not c

    def all_zero(self, a: float) -> bool:
        return a == 0.0


class VectorOps(Ops[FloatArray]):
    """Back end for ``n`` runs: float64 arrays of shape ``(n,)``."""

    def where(self, c: Cond, a: FloatArray | float, b: FloatArray | float) -> FloatArray:
        return np.where(c, a, b)

    def sqrt(self, a: FloatArray) -> FloatArray:
        return np.sqrt(a)

    def exp(self, a: FloatArray) -> FloatArray:
        return np.exp(a)

    def clip(self, a: FloatArray, lo: float, hi: float) -> FloatArray:
        return np.minimum(np.maximum(a, lo), hi)

    def maximum(self, a: FloatArray, b: FloatArray) -> FloatArray:
        return np.maximum(a, b)

    def minimum(self, a: FloatArray, b: FloatArray) -> FloatArray:
        return np.minimum(a, b)

    def sign(self, a: FloatArray) -> FloatArray:
        return np.sign(a)

    def logical_not(self, c: Cond) -> Cond:
        return np.logical_not(c)

    def all_zero(self, a: FloatArray) -> bool:
        return not a.any()


SCALAR = ScalarOps()
VECTOR = VectorOps()
