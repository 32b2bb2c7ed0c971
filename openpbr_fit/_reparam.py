"""Reparameterisation: unconstrained vectors <-> parameter values within their ranges.

Each float/color3 parameter maps through a smooth bijection chosen by its range kind:

=============  ==============================  ===============================
range          forward  x = g(u)               inverse u = g⁻¹(x)
=============  ==============================  ===============================
``[0, 1]``     ``sigmoid(u)``                  ``logit(x)``
``[-1, 1]``    ``tanh(u)``                     ``artanh(x)``
``[0, inf)``   ``s * softplus(u)``             ``softplus⁻¹(x / s)``
``(0, inf)``   ``exp(u)``                      ``log(x)``
=============  ==============================  ===============================

(for ``(0, inf)`` the argument is clipped to [log 1e-6, 80], so x never reaches the excluded 0.)
``s`` is the upper end of the parameter's Norm range (1000 nits for the emission
luminance, 1 otherwise), so that ``u`` is of order one for typical values.

**Reaching a closed bound.**  A bijection from the real line cannot land *on* a closed
bound, but near one each Gauss–Newton step on ``u`` shrinks the distance to the bound by
a constant factor: for ``sigmoid`` and ``softplus`` the residual behaves like ``e^u``, so
the step is ``Δu ≈ -1`` and the distance falls by ``e`` per iteration.  A truth *at* a
bound (metalness 1, roughness 0, a coat weight of 0) is therefore approached to 1e-3 in
about seven iterations from an interior start (tests check this with the optimistix
solver).  The fitter then *snaps*: a parameter that ends within ``SNAP_TOLERANCE`` of a
closed bound is set exactly to the bound, frozen, and the rest re-solved; the snapped
value is kept when the cost does not grow, so the reported value is the bound itself.
The inverse clamps its argument to ``[lo + MARGIN, hi - MARGIN]`` (relative to the
range), so that starting values taken from a material on a bound map to a finite ``u``.
The forward map and its derivatives are finite for every finite ``u`` (the derivative
only tends to 0 far out), so values and gradients stay finite at and beyond the bounds.

A :class:`Partition` splits a complete set of values into the *free* parameters, which
the solver sees as one flat vector, and the *frozen* ones (made irrelevant by the values, see
:func:`openpbr_fit.irrelevant`, or fixed by the user).
"""

from __future__ import annotations

import math
from typing import Any, Dict, Iterable, Mapping, Optional, Sequence, Tuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._aot import device_array
from ._disable import irrelevant as _irrelevant
from ._parameters import NUMERIC_PARAMETERS, PARAMETERS, ParameterSpec

MARGIN = 1e-6
"""How far inside a closed bound the inverse map puts a value that sits on the bound."""

SNAP_TOLERANCE = 2e-3
_LOG_MARGIN = math.log(MARGIN)
"""A fitted value this close to a closed bound is tried exactly on the bound."""


def range_kind(spec: ParameterSpec) -> str:
    """One of ``"unit"``, ``"symmetric"``, ``"nonnegative"``, ``"positive"``."""
    lo, hi = spec.range
    lo_open, _ = spec.range_open
    if (lo, hi) == (0.0, 1.0):
        return "unit"
    if (lo, hi) == (-1.0, 1.0):
        return "symmetric"
    if lo == 0.0 and math.isinf(hi):
        return "positive" if lo_open else "nonnegative"
    raise ValueError(f"{spec.identifier}: no reparameterisation for range {spec.range_text()}")


def _scale(spec: ParameterSpec) -> float:
    if range_kind(spec) == "nonnegative" and spec.norm is not None and spec.norm[1] > 1.0:
        return float(spec.norm[1])
    return 1.0


def _softplus_inv(y):
    # log(expm1(y)), written to stay accurate for large y and finite for y > 0
    return y + jnp.log(-jnp.expm1(-y))


def to_constrained(name: str, u):
    """x = g(u) for parameter ``name`` (elementwise; any shape)."""
    spec = PARAMETERS[name]
    kind = range_kind(spec)
    u = jnp.asarray(u)
    if kind == "unit":
        return jax.nn.sigmoid(u)
    if kind == "symmetric":
        return jnp.tanh(u)
    if kind == "nonnegative":
        return _scale(spec) * jax.nn.softplus(u)
    # open lower bound: u is clipped to [log(MARGIN), 80] so that x never underflows to the excluded 0
    # (nor overflows float32); the derivative is 0 only beyond those extremes
    return jnp.exp(jnp.clip(u, _LOG_MARGIN, 80.0))


def to_unconstrained(name: str, x):
    """u = g⁻¹(x) for parameter ``name``; values on (or beyond) a bound are clamped inside first."""
    spec = PARAMETERS[name]
    kind = range_kind(spec)
    x = jnp.asarray(x)
    if kind == "unit":
        x = jnp.clip(x, MARGIN, 1.0 - MARGIN)
        return jnp.log(x) - jnp.log1p(-x)
    if kind == "symmetric":
        x = jnp.clip(x, -1.0 + MARGIN, 1.0 - MARGIN)
        return jnp.arctanh(x)
    if kind == "nonnegative":
        s = _scale(spec)
        return _softplus_inv(jnp.maximum(x, MARGIN) / s)
    return jnp.log(jnp.maximum(x, MARGIN))


U_LIMIT = 12.0
"""The solver keeps each entry of ``u`` within a box (see :meth:`Partition.box`): ``|u| <= U_LIMIT``
for ``[0, 1]`` and ``[-1, 1]`` ranges and ``u >= -U_LIMIT`` for ``[0, inf)``, i.e. within ~6e-6
of a closed bound; ``(0, inf)`` (IORs, the Abbe number) keeps x within its norm range (an IOR 1-3;
see :func:`u_limits`), and so does a ``[0, inf)`` weight (specular_weight <= 1).  Further out the map's derivative would underflow in float32 and a parameter
driven onto its bound by one long step could never come back; the last 6e-6 are closed by
snapping."""


IOR_LOW = 1.02
"""The bottom of the solver's box of an IOR whose norm range starts at 1.  At an IOR of 1 the interface's
reflectance ((n-1)/(n+1))^2 and its derivative vanish, so a solve that reaches it never leaves (the rough
diffuse reference capture with log-compressed residuals ended there at 2.3 % error instead of 1e-4); below
1.02 the reflectance is under 1e-4, which the colours and weights reach as well."""

RELEASED_TOP = 2.0
"""A released parameter's box reaches this times the top of its norm range (an IOR 6; see :func:`u_limits`)."""


def u_limits(name: str, released: bool = False) -> Tuple[float, float]:
    """The box of the unconstrained coordinate of parameter ``name`` (see ``U_LIMIT``); ``released``: an IOR's
    or the Abbe number's box reaches ``RELEASED_TOP`` times the top of its norm range instead of the top."""
    kind = range_kind(PARAMETERS[name])
    if kind in ("unit", "symmetric"):
        return -U_LIMIT, U_LIMIT
    if kind == "nonnegative":
        # a weight beyond its norm top 1 adds energy: a metal's specular_weight of 1.5 traded another renderer's
        # brushed-aluminium highlight for its dim pixels (image error 35 % where 5 % at 1)
        spec = PARAMETERS[name]
        top = math.log(math.expm1(spec.norm[1] / _scale(spec))) if name.endswith("_weight") and spec.norm else math.inf
        return -U_LIMIT, top
    # IORs, the Abbe number: within the specification's norm range (an IOR 1-3): a solve cannot run off to a
    # dielectric of IOR 1e3 that mimics a conductor, nor park a film's or a coat's IOR at 6 to fit another
    # effect (measured tables, experiments/measured.py); the fit releases a base's IOR to twice that only where
    # the held-out samples demand it (``._fit._release``), and a value that ends on a limit is warned of.
    # IORs (norm range from 1) stay >= IOR_LOW: in reflection an IOR below 1 mirrors one above it, and at 1 the
    # reflectance (n-1)^2/(n+1)^2 is stationary, so a solve that reaches it never leaves (see IOR_LOW)
    spec = PARAMETERS[name]
    if not spec.norm:
        return _LOG_MARGIN, 80.0
    return (math.log(IOR_LOW) if spec.norm[0] == 1.0 else _LOG_MARGIN), \
        math.log((RELEASED_TOP if released else 1.0) * spec.norm[1])


def closed_bounds(name: str) -> Tuple[Optional[float], Optional[float]]:
    """The finite closed bounds of a parameter (None where a side is open or infinite)."""
    spec = PARAMETERS[name]
    lo, hi = spec.range
    lo_open, hi_open = spec.range_open
    return (None if lo_open or math.isinf(lo) else lo, None if hi_open or math.isinf(hi) else hi)


def near_bound(name: str, x: float, tol: float = SNAP_TOLERANCE) -> Optional[float]:
    """The closed bound within ``tol`` of the scalar ``x``, if any."""
    for b in closed_bounds(name):
        if b is not None and abs(float(x) - b) <= tol:
            return b
    return None


class Partition(eqx.Module):
    """Free and frozen parameters of a material, and the flat vector the solver sees.

    ``free`` lists the identifiers the solver varies, in table order; a colour takes three
    consecutive entries of the vector.  ``frozen`` holds every other float/color3/boolean
    value as given.  Build one with :meth:`create`.
    """

    free: Tuple[str, ...] = eqx.field(static=True)
    frozen: Dict[str, Any]

    @classmethod
    def create(
        cls,
        values: Mapping[str, Any],
        free: Optional[Iterable[str]] = None,
        fixed: Iterable[str] = (),
    ) -> "Partition":
        """Partition a complete (or partial: defaults fill in) set of values.

        ``free``: the identifiers to vary; by default every float/color3 parameter that the
        values do not make irrelevant (:func:`openpbr_fit.irrelevant`).  ``fixed``: identifiers to hold at
        their given values in any case.  Naming a disabled or non-numeric parameter in ``free`` is an error.
        """
        full = {name: PARAMETERS[name].default for name in PARAMETERS if PARAMETERS[name].is_material_constant}
        for k, v in values.items():
            if k not in full:
                raise ValueError(f"unknown parameter {k!r}; see `openpbr-fit params`")
            full[k] = v
        off = _irrelevant({k: v for k, v in full.items() if PARAMETERS[k].type != "color3"})
        fixed = set(fixed)
        for k in fixed:
            if k not in PARAMETERS:
                raise ValueError(f"unknown parameter {k!r} in fixed parameters")
        if free is None:
            chosen = [n for n in NUMERIC_PARAMETERS if n not in off and n not in fixed]
        else:
            chosen = list(free)
            for n in chosen:
                if n not in PARAMETERS or not PARAMETERS[n].is_numeric:
                    raise ValueError(f"{n!r} cannot be free: only float and color3 parameters can be fitted")
                if n in off:
                    raise ValueError(f"{n!r} cannot be free: the disable rules make it irrelevant for these values")
            order = {n: i for i, n in enumerate(PARAMETERS)}
            chosen = sorted(set(chosen) - fixed, key=order.__getitem__)
        frozen = {k: v for k, v in full.items() if k not in chosen}
        return cls(tuple(chosen), frozen)

    @property
    def size(self) -> int:
        return sum(PARAMETERS[n].channels for n in self.free)

    def labels(self) -> Tuple[str, ...]:
        """A name per vector entry: ``base_color[0]`` etc."""
        out = []
        for n in self.free:
            c = PARAMETERS[n].channels
            out.extend([n] if c == 1 else [f"{n}[{i}]" for i in range(c)])
        return tuple(out)

    def box(self, dtype=None, released: Sequence[str] = ()):
        """(lower, upper) limits of the unconstrained vector, for solvers that project onto them; ``released``:
        parameters whose box is the released one (see :func:`u_limits`)."""
        lo, hi = [], []
        for n in self.free:
            a, b = u_limits(n, n in released)
            lo += [a] * PARAMETERS[n].channels
            hi += [b] * PARAMETERS[n].channels
        dtype = jnp.result_type(float) if dtype is None else dtype
        return device_array(lo, dtype), device_array(hi, dtype)

    def pack(self, values: Mapping[str, Any], dtype=None):
        """The unconstrained vector u of the free parameters' values (a 1-D jax array)."""
        parts = []
        for n in self.free:
            x = jnp.asarray(values[n], dtype=dtype).reshape(-1)
            a, b = u_limits(n)
            parts.append(jnp.clip(to_unconstrained(n, x), a, b))
        if not parts:
            return jnp.zeros((0,), dtype=dtype or jnp.float32)
        return jnp.concatenate(parts)

    def unpack(self, u) -> Dict[str, Any]:
        """All values: the free ones from ``u`` (jax arrays, colours of shape (3,)), the rest frozen."""
        out = dict(self.frozen)
        unpack_into(out, self.free, u)
        return out


def unpack_into(out: Dict[str, Any], names: Sequence[str], u) -> int:
    """Put the values of ``names`` (in order, a colour taking three entries) from the unconstrained vector ``u``
    into ``out`` (scalars, colours of shape (3,)); returns the number of entries read."""
    i = 0
    for n in names:
        c = PARAMETERS[n].channels
        x = to_constrained(n, u[i:i + c])
        out[n] = x[0] if c == 1 else x
        i += c
    return i


def as_python(values: Mapping[str, Any]) -> Dict[str, Any]:
    """Values with jax/numpy scalars and arrays turned into floats and 3-tuples."""
    out = {}
    for k, v in values.items():
        spec = PARAMETERS[k]
        if spec.type == "boolean":
            out[k] = bool(v)
        elif spec.type == "color3":
            a = np.asarray(v, dtype=float).reshape(-1)
            out[k] = tuple(float(c) for c in a)
        else:
            out[k] = float(np.asarray(v, dtype=float).reshape(()))
    return out
