"""Numerically safe elementary operations shared by the lobes, and the derivative helpers of the BSDF.

Each keeps values *and* forward/reverse derivatives finite at the edges of its domain
(see the numerics notes in the README): the argument is replaced before the singular
operation rather than the result afterwards, so no NaN reaches a derivative.

Performance helpers (they change how derivatives are computed, not what): :func:`jvp_by_partials` (forward-mode
derivatives of an element-wise lobe from its few per-input partials instead of a P-wide tangent through every
primitive), :func:`materialise` and :func:`materialise_primal` (values XLA must not recompute per Jacobian
column).  :func:`dot` avoids small reductions, which XLA CPU runs as separate, slow fusions; :func:`cos_sin`
replaces XLA CPU's slow float32 cos / sin.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp


def safe_sqrt(x, floor: float = 0.0):
    """sqrt(max(x, floor)) with a finite derivative everywhere (0 where x <= floor)."""
    ok = x > floor
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), jnp.sqrt(jnp.asarray(floor, dtype=jnp.result_type(x))))


def safe_div(a, b, eps: float = 1e-12):
    """a / b, with b moved away from 0 (keeping its sign) by eps."""
    b_safe = jnp.where(jnp.abs(b) > eps, b, jnp.where(b < 0, -eps, eps))
    return a / b_safe


def clamp01(x):
    return jnp.clip(x, 0.0, 1.0)


def dot(a, b):
    """Inner product over the last axis.

    For 3-vectors it is written out as a0 b0 + a1 b1 + a2 b2: a ``reduce_sum`` over a size-3 axis becomes a
    separate (XNNPACK) fusion on XLA CPU that breaks the element-wise fusion around it and costs several times
    the arithmetic, in the value and far more in forward-mode Jacobians.
    """
    if jnp.shape(a)[-1:] == (3,) and jnp.shape(b)[-1:] == (3,):
        return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]
    return jnp.sum(a * b, axis=-1)


def normalize(v, eps: float = 1e-20):
    """v / |v| with a finite derivative at v = 0 (returns 0 there)."""
    n2 = dot(v, v)
    ok = n2 > eps
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, n2, 1.0)), 0.0)
    return v * inv[..., None]


# pi/2 split into three parts whose leading ones have few significant bits, so that k * part is exact in
# float32 for the multiples k of the range reduction (Cody-Waite; the split of Moshier's Cephes sinf, doubled).
_PIO2_PARTS = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
# Polynomials of sin and cos on [-pi/4, pi/4] in z = r^2, highest power first: Cephes sinf / cosf minimax
# coefficients (S. L. Moshier, Cephes Math Library; relative error about 1 float32 ulp).
_SIN_POLY = (-1.9515295891e-4, 8.3321608736e-3, -1.6666654611e-1)
_COS_POLY = (2.443315711809948e-5, -1.388731625493765e-3, 4.166664568298827e-2)


def _horner(coefficients, z):
    """Polynomial in z with the given coefficients, highest power first."""
    acc = coefficients[0]
    for c in coefficients[1:]:
        acc = acc * z + c
    return acc


@jax.custom_jvp
def cos_sin(x):
    """(cos x, sin x), element-wise.

    float32: one shared range reduction x = k pi/2 + r (|r| <= pi/4) and two short polynomials, with the
    quadrant k mod 4 selecting and signing them -- a few multiply-adds, where XLA CPU evaluates ``jnp.cos``
    and ``jnp.sin`` separately and several times slower (the thin film's phase factor is the most expensive
    part of the evaluated BSDF).  Error about 1.5 ulp (9e-8 absolute, against 3e-8 for ``jnp.sin``) for |x| up
    to 10^5 at least; for huge |x| (> ~10^7, where the float32 argument itself is uncertain by more than a
    radian) the reduced argument is clamped to [-pi/2, pi/2] so that the values stay within about [-1, 1].  Other
    dtypes: ``jnp.cos``, ``jnp.sin``.
    Derivative: d cos = -sin dx, d sin = cos dx from the same values.
    """
    if jnp.result_type(x) != jnp.float32:
        return jnp.cos(x), jnp.sin(x)
    k = jnp.round(x * (2.0 / math.pi))
    r = x
    for part in _PIO2_PARTS:
        r = r - k * part
    # |r| <= pi/4 up to the rounding of k (a little more for large |x|); the clamp binds only where the
    # reduction fails (huge |x|) and keeps the values bounded there.
    r = jnp.clip(r, -1.5707964, 1.5707964)
    z = r * r
    sin_r = r + r * z * _horner(_SIN_POLY, z)
    cos_r = 1.0 - 0.5 * z + z * z * _horner(_COS_POLY, z)
    q = k.astype(jnp.int32)
    odd = (q & 1) == 1
    sin_x = jnp.where(odd, cos_r, sin_r)
    cos_x = jnp.where(odd, sin_r, cos_r)
    sin_x = jnp.where((q & 2) == 2, -sin_x, sin_x)
    cos_x = jnp.where(((q + 1) & 2) == 2, -cos_x, cos_x)
    return cos_x, sin_x


@cos_sin.defjvp
def _cos_sin_jvp(primals, tangents):
    c, s = cos_sin(primals[0])
    t = tangents[0]
    return (c, s), (-s * t, c * t)


def lerp(a, b, t):
    return a + (b - a) * t


def _always(tree):
    """A run-time True that the compiler cannot fold (None when tree has no non-empty array)."""
    leaves = [x for x in jax.tree_util.tree_leaves(tree) if hasattr(x, "dtype") and jnp.size(x) > 0]
    if not leaves:
        return None
    return jnp.logical_not(jnp.ravel(leaves[0])[0] > jnp.inf)


def materialise(tree, probe=None):
    """Identity on a pytree of arrays that XLA computes into buffers of their own (not fused into consumers).

    XLA fuses a chain of cheap element-wise ops into every consumer, even one that reads each element many
    times -- such as the P columns of a forward-mode Jacobian, where a per-sample value or a per-material
    tangent is broadcast against a (P, ...) array: the chain is then recomputed for every column.  Fusion does
    not cross a conditional, so the values are passed through a ``lax.cond`` whose predicate is always true
    but is not known to the compiler (not (x > inf), false for no x, NaN included); the other branch is never
    taken.  Under jvp the tangents go through the same conditional (and it transposes, for reverse mode).
    ``lax.optimization_barrier`` does not do this on XLA CPU (it does not stop fusion), and a division by a
    run-time 1 is rewritten into a (fusible) multiplication.  Under vmap with a batched predicate the
    conditional becomes a select and this is a plain identity.  ``probe``: values to take the predicate from
    (default: ``tree``); pass unbatched values when ``tree`` is batched (e.g. jvp tangents under vmap).
    """
    always = _always(tree if probe is None else probe)
    if always is None:
        return tree
    return jax.lax.cond(always, lambda t: t, lambda t: jax.tree_util.tree_map(jnp.zeros_like, t), tree)


@jax.custom_jvp
def materialise_primal(tree):
    """:func:`materialise` for the value only; tangents pass through unchanged (stay fused).

    For per-sample intermediate values of an aggregate that its (P-column) tangent computation reads: the
    value is computed once instead of once per Jacobian column, while the (P times larger) tangent is not
    written to memory.
    """
    return materialise(tree)


@materialise_primal.defjvp
def _materialise_primal_jvp(primals, tangents):
    return materialise_primal(primals[0]), tangents[0]


def _partials(fun, primals, live, n_out):
    """(fun(*primals), partials): partials[k] = d out_k / d primals[i] for i in live, stacked (len(live), ...).

    One jvp batched over the live inputs (unit tangents), not over the caller's P Jacobian columns; the
    primal value comes out of the same trace.
    """
    def g(*xs):
        args = list(primals)
        for i, x in zip(live, xs):
            args[i] = x
        return fun(*args)

    xs = tuple(jnp.asarray(primals[i]) for i in live)
    basis = tuple(jnp.stack([jnp.full_like(x, 1.0 if j == k else 0.0) for j in range(len(live))])
                  for k, x in enumerate(xs))
    out, d = jax.vmap(lambda *ts: jax.jvp(g, xs, ts), out_axes=(None, 0))(*basis)
    return out, ((d,) if n_out == 1 else tuple(d))


#: Evaluate the value of jvp_by_partials functions in a branch of its own (:func:`isolated`): a buffer per lobe
#: value instead of fusing the lobe into its consumers (which recomputes its per-sample scalar parts for every
#: colour channel and duplicates its sqrt / sin / cos into several fusions).  Full opaque model, float32, 10^5
#: samples, XLA CPU: 2.3 -> 4.4 M samples/s evaluated (experiments/bench_bsdf.py, old and new back to back).
MATERIALISE_OUTPUTS = True


def isolated(fun, *args):
    """fun(*args), computed inside an always-taken conditional branch (see :func:`materialise`).

    The branch is compiled as a computation of its own: its outputs are buffers (not fused into consumers,
    nor recomputed per Jacobian column), and XLA fuses its inside in isolation -- for a lobe of a few
    hundred element-wise ops this avoids duplicating its expensive ops (sqrt, sin, cos) into the several
    fusions that its values would otherwise be split into together with the rest of the model.
    """
    always = _always(args)
    if always is None:
        return fun(*args)
    shapes = jax.eval_shape(fun, *args)
    zeros = lambda a: jax.tree_util.tree_map(lambda t: jnp.zeros(t.shape, t.dtype), shapes)  # noqa: E731
    return jax.lax.cond(always, lambda a: fun(*a), zeros, args)


def _materialised(fun):
    @functools.wraps(fun)
    def inner(*args):
        return isolated(fun, *args)
    return inner


def jvp_by_partials(arg_kinds: str, out_kinds: str = "s"):
    """Decorator: forward-mode derivative of an element-wise function assembled from per-input partials.

    The wrapped function must be element-wise (with numpy broadcasting) in every argument that can carry a
    derivative: output element [..., c] depends only on the matching element of each such argument.
    ``arg_kinds`` has one letter per positional argument: ``s`` a scalar per sample (shape (...); broadcast
    over the trailing channel axis of a ``c`` output, as ``x[..., None]``), ``c`` a channel-last RGB array
    (..., 3) (or anything that broadcasts right-aligned against the outputs), ``n`` not element-wise (e.g.
    direction vectors; a derivative with respect to it falls back to the plain jvp of the whole function).
    ``out_kinds``: one letter per output (``s`` or ``c``); several letters mean the function returns a tuple.
    Arguments must be arrays (static options: bind them before wrapping).

    Why: under ``jax.jacfwd`` (a jvp batched over P tangent directions, as in the fitter) every primitive of
    the function carries a (P, ...) tangent, so a lobe of a few hundred operations costs P times that in the
    Jacobian.  Here the rule computes d out / d arg_i once for each of the few inputs that have a tangent
    (a jvp batched over those inputs only, not over P) and forms the tangent as sum_i partial_i * t_i: a
    handful of multiply-adds per Jacobian column.  It is the same linear map as the plain jvp, up to
    rounding; reverse mode transposes it as usual.  The value and the partials are computed in a branch of
    their own (:func:`isolated`) and the incoming tangents are materialised (:func:`materialise`), so that XLA
    does not recompute them per column.  Not a win when P is smaller than the number of live inputs (a single
    jvp costs up to that many times more), which the fitter's Jacobians never are.
    """
    from jax.custom_derivatives import SymbolicZero

    n_out = len(out_kinds)

    def deco(fun):
        wrapped = jax.custom_jvp(_materialised(fun) if MATERIALISE_OUTPUTS else fun)

        def rule(primals, tangents):
            if len(primals) != len(arg_kinds):
                raise TypeError(f"{fun.__name__}: {len(primals)} arguments but arg_kinds={arg_kinds!r}")
            live = [i for i, t in enumerate(tangents) if not isinstance(t, SymbolicZero)]
            if any(arg_kinds[i] == "n" for i in live):
                dense = [jnp.zeros_like(p) if isinstance(t, SymbolicZero) else t
                         for p, t in zip(primals, tangents)]
                return jax.jvp(fun, tuple(primals), tuple(dense))
            if not live:
                out = fun(*primals)
                outs = (out,) if n_out == 1 else tuple(out)
                zero = tuple(jnp.zeros_like(o) for o in outs)
                return out, (zero[0] if n_out == 1 else zero)
            # Value and partials computed in a branch of their own (see `isolated`), as whole stacks (sliced
            # per input only afterwards: XLA would otherwise duplicate the computation into every slice).
            out, partials = isolated(lambda *a: _partials(fun, a, live, n_out), *primals)
            outs = (out,) if n_out == 1 else tuple(out)
            ts = materialise([tangents[i] for i in live], probe=outs)
            acc = [None] * n_out
            for j, (i, t0) in enumerate(zip(live, ts)):
                for k in range(n_out):
                    t = t0[..., None] if arg_kinds[i] == "s" and out_kinds[k] == "c" else t0
                    term = partials[k][j] * t
                    acc[k] = term if acc[k] is None else acc[k] + term
            t_out = tuple(jnp.broadcast_to(a, o.shape).astype(o.dtype) for o, a in zip(outs, acc))
            return (outs[0] if n_out == 1 else outs), (t_out[0] if n_out == 1 else t_out)

        wrapped.defjvp(rule, symbolic_zeros=True)
        return wrapped

    return deco


def jvp_by_partials_per_flag(arg_kinds: str, out_kinds: str, fun):
    """{flag: ``fun(*arrays, flag)`` wrapped with :func:`jvp_by_partials`} for flag in (False, True).

    For a lobe with one static Python option (e.g. the masking form): the option is bound before wrapping, as
    jvp_by_partials takes arrays only.
    """
    def bind(flag):
        def bound(*arrays):
            return fun(*arrays, flag)
        bound.__name__ = getattr(fun, "__name__", "bound")
        return jvp_by_partials(arg_kinds, out_kinds)(bound)
    return {flag: bind(flag) for flag in (False, True)}
