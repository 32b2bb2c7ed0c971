"""Normal equations summed over sample chunks (large captures) equal the one-pass ones, and an LM solve
with chunks reaches the same optimum."""

from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import openpbr_fit as opf
from openpbr_fit import _aot, _fit, _solvers
from openpbr_fit._reparam import Partition

PLASTIC = Path(__file__).resolve().parents[1] / "data_synthetic" / "plastic"



@pytest.fixture(scope="module")
def problem_parts():
    samples = opf.load_samples(PLASTIC).subsample(1000)
    truth = opf.Material.load(PLASTIC / "ground_truth.json").parameters
    free = ("base_color", "specular_roughness", "specular_ior")
    obs = np.asarray(samples.observed)
    arrays = dict(wo=samples.wo, wi=samples.wi, illuminance=samples.illuminance, exposure=samples.exposure,
                  observed=obs, weight=_fit._weights(obs))
    return truth, free, arrays


def _problem(truth, free, arrays, dtype):
    values = _fit._as_dtype_values(truth, dtype)
    part = Partition(free, {k: v for k, v in values.items() if k not in free})
    data = {k: jnp.asarray(np.asarray(v, dtype)) for k, v in arrays.items()}
    start = dict(values, base_color=jnp.asarray([0.3, 0.3, 0.3], dtype), specular_roughness=jnp.asarray(0.4, dtype))
    return _fit._Problem(part, opf.structure_of(truth), **data), part.pack(start, dtype=dtype)


def test_chunked_normal_equations_match(problem_parts, monkeypatch):
    monkeypatch.setattr(_fit, "CHUNK_SAMPLES", 300)  # 1000 samples: 4 chunks, the last overlapping
    truth, free, arrays = problem_parts
    with jax.enable_x64(True):
        problem, u = _problem(truth, free, arrays, np.float64)
        assert (problem.chunk_size, problem.chunks) == (300, 4)
        m = int(np.prod(problem.observed.shape))
        whole = _solvers._normal_equations(lambda y, a: (problem(y), None), u, None)
        parts = _solvers._normal_equations_chunked(lambda y, a: (problem(y, a), None), u, problem.chunks, m)
        for a, b in zip(whole[:4], parts[:4]):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-10, atol=1e-14)
        assert float(whole[1]) > 0


def test_chunked_fit_reaches_the_same_optimum(problem_parts, monkeypatch):
    """The fitter's own path (opf.fit -> _run -> the LM with chunks) on 1000 samples, whole and in 4 chunks."""
    samples = opf.load_samples(PLASTIC).subsample(1000)
    store = _aot.folder()
    _aot.disable()  # the on-disk key does not see a patched constant
    results = []
    original = _fit._run.__wrapped__
    try:
        for chunk in (_fit.CHUNK_SAMPLES, 300):
            monkeypatch.setattr(_fit, "CHUNK_SAMPLES", chunk)
            # a new function object: traced anew (equinox caches its jit by the function)
            monkeypatch.setattr(_fit, "_run", _aot.CachedJit(lambda *a, **k: original(*a, **k)))
            calls = []
            monkeypatch.setattr(_solvers, "_normal_equations_chunked",
                                lambda *a, _f=_solvers._normal_equations_chunked: calls.append(a[2]) or _f(*a))
            results.append(opf.fit(samples, structure="dielectric", multistart=False))
            assert (not calls) if chunk > 1000 else (calls and set(calls) == {4})  # traced with 4 chunks
    finally:
        if store is not None:
            _aot.enable(store)
    whole, parts = results
    assert whole.metrics["relative_rmse"] < 1e-4 and parts.metrics["relative_rmse"] < 1e-4
    for name in ("base_color", "specular_roughness", "specular_ior"):
        np.testing.assert_allclose(np.asarray(parts.parameters[name]), np.asarray(whole.parameters[name]),
                                   atol=1e-4)
