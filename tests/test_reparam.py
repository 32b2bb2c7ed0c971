"""Reparameterisation: bijection, inverse, finite gradients at and beyond the bounds, partitions,
and recovery of a truth that sits on a closed bound with the optimistix solver."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from openpbr_fit import NUMERIC_PARAMETERS, PARAMETERS, Partition, to_constrained, to_unconstrained
from openpbr_fit._reparam import IOR_LOW, RELEASED_TOP, U_LIMIT, near_bound, range_kind

KINDS = {}
for _n in NUMERIC_PARAMETERS:
    KINDS.setdefault(range_kind(PARAMETERS[_n]), _n)


def test_every_numeric_parameter_has_a_kind():
    assert set(KINDS) == {"unit", "symmetric", "nonnegative", "positive"}


@pytest.mark.parametrize("name", NUMERIC_PARAMETERS)
def test_forward_lands_inside_the_range_and_inverts(name):
    spec = PARAMETERS[name]
    u = jnp.linspace(-6.0, 6.0, 25, dtype=jnp.float32)
    x = np.asarray(to_constrained(name, u))
    assert all(spec.contains(float(v)) or (not spec.range_open[0] and float(v) >= spec.range[0]) for v in x)
    u2 = np.asarray(to_unconstrained(name, x))
    np.testing.assert_allclose(u2, np.asarray(u), rtol=2e-3, atol=2e-3)


@settings(max_examples=60, deadline=None)
@given(st.sampled_from(sorted(KINDS)), st.floats(-60.0, 60.0, allow_nan=False), st.booleans())
def test_gradients_finite_everywhere(kind, u, x64):
    name = KINDS[kind]
    dtype = jnp.float64 if x64 else jnp.float32
    with jax.enable_x64(x64):
        g = jax.grad(lambda t: to_constrained(name, t))(jnp.asarray(u, dtype))
        assert np.isfinite(float(g))
        assert float(g) >= 0.0


@pytest.mark.parametrize("name", NUMERIC_PARAMETERS)
@pytest.mark.parametrize("x64", [False, True])
def test_inverse_finite_at_exact_bounds(name, x64):
    spec = PARAMETERS[name]
    lo, hi = spec.range
    points = [lo, hi if math.isfinite(hi) else 1e4, (lo + min(hi, 2.0)) / 2]
    dtype = jnp.float64 if x64 else jnp.float32
    with jax.enable_x64(x64):
        for x in points:
            u = to_unconstrained(name, jnp.asarray(x, dtype))
            g = jax.grad(lambda t: to_unconstrained(name, t))(jnp.asarray(x, dtype))
            assert np.isfinite(float(u)) and np.isfinite(float(g))
            back = float(to_constrained(name, u))
            assert abs(back - x) <= 1e-4 * max(1.0, abs(x)) + 1e-5


def test_partition_freezes_disabled_and_fixed():
    values = {"coat_weight": 0.0, "base_metalness": 1.0, "base_color": (0.9, 0.7, 0.3), "specular_roughness": 0.2}
    part = Partition.create(values, fixed=["specular_ior"])
    assert "coat_roughness" not in part.free and "specular_ior" not in part.free
    assert "transmission_weight" not in part.free  # disabled by metalness 1
    assert "base_color" in part.free and "coat_weight" in part.free
    assert part.size == len(part.labels()) == sum(PARAMETERS[n].channels for n in part.free)
    full = dict(part.frozen)
    full.update(values)
    for n in part.free:
        full.setdefault(n, PARAMETERS[n].default)
    u = part.pack(full)
    out = part.unpack(u)
    assert set(out) == set(PARAMETERS) - {n for n, s in PARAMETERS.items() if s.type == "vector3"}
    np.testing.assert_allclose(np.asarray(out["base_color"]), [0.9, 0.7, 0.3], rtol=1e-5)
    assert out["coat_roughness"] == PARAMETERS["coat_roughness"].default
    with pytest.raises(ValueError, match="coat_color"):
        Partition.create({"coat_weight": 0.0}, free=["coat_color"])
    with pytest.raises(ValueError, match="geometry_thin_walled"):
        Partition.create({}, free=["geometry_thin_walled"])


def _fit(truth, start, names):
    """Least squares for a toy forward model that depends nonlinearly on the parameters."""
    part = Partition.create(start, free=names)
    t = jnp.linspace(0.0, 1.0, 64)

    def model(values):
        m = values["base_metalness"]
        r = values["specular_roughness"]
        c = values["coat_weight"]
        return jnp.stack([m * t + (1 - m) * t**2, jnp.exp(-t / (0.05 + r)), c * jnp.sin(3 * t) + t])

    target = model({**part.frozen, **truth})

    def residual(u, _):
        return (model(part.unpack(u)) - target).ravel()

    solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12)
    sol = optx.least_squares(residual, solver, part.pack(start), max_steps=200, throw=False)
    return part.unpack(sol.value)


def test_truth_on_a_closed_bound_is_recovered():
    with jax.enable_x64(True):
        truth = {"base_metalness": 1.0, "specular_roughness": 0.0, "coat_weight": 0.0}
        start = {"base_metalness": 0.5, "specular_roughness": 0.3, "coat_weight": 0.5}
        out = _fit(truth, start, list(truth))
    for k, v in truth.items():
        assert abs(float(out[k]) - v) <= 1e-3, (k, float(out[k]))
        assert near_bound(k, float(out[k])) == v


def test_box_keeps_the_map_alive_and_the_solver_inside_it():
    from openpbr_fit._reparam import U_LIMIT
    from openpbr_fit._solvers import solve

    part = Partition.create({"coat_weight": 0.5, "base_color": (0.5, 0.5, 0.5), "emission_luminance": 1.0,
                             "thin_film_weight": 0.5},
                            free=["base_color", "coat_weight", "emission_luminance", "thin_film_ior"])
    lo, hi = part.box(jnp.float32)
    labels = part.labels()
    assert lo.shape == hi.shape == (len(labels),)
    i = labels.index("coat_weight")
    assert float(lo[i]) == -U_LIMIT and float(hi[i]) == U_LIMIT
    j = labels.index("emission_luminance")  # [0, inf): only the lower side is boxed
    assert float(lo[j]) == -U_LIMIT and not np.isfinite(float(hi[j]))
    k = labels.index("thin_film_ior")  # an IOR: within its norm range [1, 3], off the stationary IOR 1
    np.testing.assert_allclose([float(to_constrained("thin_film_ior", b[k])) for b in (lo, hi)], [IOR_LOW, 3.0],
                               rtol=1e-6)
    # released (where the held-out samples demand it): twice the norm range's top
    hi_released = part.box(jnp.float32, released=("thin_film_ior",))[1]
    assert float(to_constrained("thin_film_ior", hi_released[k])) == pytest.approx(RELEASED_TOP * 3.0, rel=1e-6)
    assert float(hi_released[i]) == U_LIMIT  # nothing else moves
    # a [0, inf) weight stays within its norm range: specular_weight above 1 adds energy
    w = Partition.create({"specular_weight": 1.0}, free=["specular_weight"])
    lo_w, hi_w = w.box(jnp.float32)
    assert float(to_constrained("specular_weight", hi_w[0])) == pytest.approx(1.0, rel=1e-6)
    assert float(to_constrained("specular_weight", w.pack({"specular_weight": 1.5})[0])) == pytest.approx(1.0, rel=1e-6)
    # inside the box the float32 derivative of the map is still far from underflow
    g = jax.grad(lambda u: to_constrained("coat_weight", u))(jnp.float32(U_LIMIT))
    assert 1e-7 < float(g) < 1e-4
    # a value on its bound packs onto the box edge, not beyond it
    u = part.pack({**part.frozen, "coat_weight": 1.0, "base_color": (0.0, 1.0, 0.5), "emission_luminance": 0.0,
                   "thin_film_ior": 1.5}, dtype=jnp.float32)
    assert bool(jnp.all((u >= lo) & (u <= hi)))

    # the LM solver with the box: a truth beyond the box ends on the box edge, never outside it
    target = jnp.asarray([1.0, 0.25])

    def residual(y, _):
        return jnp.stack([jax.nn.sigmoid(y[0]), jax.nn.sigmoid(y[1])]) - target

    box = (jnp.full(2, -U_LIMIT), jnp.full(2, U_LIMIT))
    sol = solve(residual, jnp.zeros(2), solver="lm", max_steps=100, rtol=1e-8, atol=1e-10, box=box)
    assert float(sol.value[0]) == U_LIMIT
    assert abs(float(jax.nn.sigmoid(sol.value[1])) - 0.25) < 1e-5
    # a step budget ends the solve early (a traced value: the same compiled solve serves any budget)
    short = solve(residual, jnp.zeros(2), solver="lm", max_steps=100, rtol=1e-8, atol=1e-10, box=box,
                  step_budget=jnp.asarray(2))
    assert int(short.stats["num_steps"]) == 2 and float(short.value[0]) < U_LIMIT
