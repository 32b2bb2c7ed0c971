"""Every sample in chunks of the search's shape: the chunks cover each sample once, their summed normal
equations equal the one-pass ones, the host-driven LM over them takes the traced LM's steps, and a fit
refined over chunks reaches the truth."""

import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import openpbr_fit as opf
from openpbr_fit import _solvers, fitting
from openpbr_fit._aot import device_array
from openpbr_fit._reparam import Partition
from openpbr_fit.fitting import FitConfig, RefineConfig, SearchConfig

PLASTIC = Path(__file__).resolve().parents[1] / "data_synthetic" / "plastic"
FREE = ("base_color", "specular_roughness", "specular_ior")


@pytest.fixture(scope="module")
def problem_parts():
    samples = opf.load_samples(PLASTIC).subsample(1000)
    truth = opf.Material.load(PLASTIC / "ground_truth.json").parameters
    obs = np.asarray(samples.observed)
    arrays = dict(wo=samples.wo, wi=samples.wi, illuminance=samples.illuminance, exposure=samples.exposure,
                  observed=obs, weight=fitting.weights(obs, 0.01))
    return samples, truth, arrays


def _setup(truth, arrays, dtype, size):
    values = fitting.as_dtype_values(truth, dtype)
    part = Partition(FREE, {k: v for k, v in values.items() if k not in FREE})
    start = dict(values, base_color=jnp.asarray([0.3, 0.3, 0.3], dtype), specular_roughness=jnp.asarray(0.4, dtype))
    host = lambda a: jnp.asarray(np.asarray(a, dtype))  # noqa: E731
    whole = fitting.Problem(part, opf.structure_of(truth), **{k: host(v) for k, v in arrays.items()})
    chunks = fitting.Chunks(arrays, size, host)
    return whole, chunks, part, part.pack(start, dtype=dtype)


def test_chunks_cover_every_sample_once(problem_parts):
    _, truth, arrays = problem_parts
    with jax.enable_x64(True):
        whole, chunks, part, u = _setup(truth, arrays, np.float64, 300)
        assert chunks.starts == [0, 300, 600, 700]  # 1000 samples: the last chunk overlaps the one before
        assert all(d["observed"].shape == (300, 3) for d in chunks.data)
        # every sample's weight counts exactly once over the chunks
        assert float(sum(np.sum(np.asarray(d["weight"]) > 0) for d in chunks.data)) == 3 * 1000
        values = part.unpack(u)
        np.testing.assert_allclose(chunks.predict(whole.structure, values),
                                   np.asarray(whole.predict(values)), rtol=1e-12, atol=1e-15)
        # summed normal equations = the one-pass ones
        r, cost, jtj, jtr, _ = _solvers._normal_equations(lambda y, a: (whole(y), None), u, None)
        cost_c, jtj_c, jtr_c, rs = chunks.curvature(part, whole.structure, u)
        assert float(cost) > 0
        np.testing.assert_allclose(cost_c, float(cost), rtol=1e-10)
        np.testing.assert_allclose(jtj_c, np.asarray(jtj), rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(jtr_c, np.asarray(jtr), rtol=1e-10, atol=1e-14)
        # the sandwich's middle Jᵀ diag(r²) J: JᵀJ of the chunks with their weights times |r|
        meat_c = fitting.summed_curvature(fitting.residual_weighted(chunks.problems(part, whole.structure), rs,
                                                                    lambda a: device_array(a, np.float64)), u)[1]
        jac = np.asarray(jax.jacfwd(lambda y: jnp.ravel(whole(y)))(u))
        np.testing.assert_allclose(meat_c, (jac * np.asarray(r)[:, None] ** 2).T @ jac, rtol=1e-9, atol=1e-14)


def test_solve_summed_takes_the_traced_lm_steps(problem_parts):
    """Host-driven LM on chunk sums (``lm_run`` with a budget of one step per chunk, as the fitter does) and
    the traced optimistix LM on all samples at once: the same iterates, step for step (float64)."""
    _, truth, arrays = problem_parts
    with jax.enable_x64(True):
        whole, chunks, part, u0 = _setup(truth, arrays, np.float64, 300)
        problems = chunks.problems(part, whole.structure)
        lam0 = jnp.asarray(1e-3, jnp.float64)

        def normal(u):
            return fitting.normal_equations(problems, u, 100, 1e-9, 1e-10)

        m = 3 * 1000
        box = part.box(jnp.float64)
        # (compared before the solve reaches float64's rounding level: there the two sums' last bits decide
        # when the relative-decrease test passes)
        for steps in (3, 6):
            u_h, cost_h, ok_h, n_h, jtj_h, _, _ = _solvers.solve_summed(normal, u0, m, steps=steps, rtol=1e-9, box=box)
            u_t, cost_t, _, n_t, jtj_t, _, _, _ = fitting.lm_run(whole, u0, device_array(steps, np.int32), lam0, "lm",
                                                              100, 1e-9, 1e-10)
            assert n_h == int(n_t)
            np.testing.assert_allclose(np.asarray(u_h), np.asarray(u_t), rtol=1e-8, atol=1e-10)
            np.testing.assert_allclose(cost_h, float(cost_t), rtol=1e-8)
            np.testing.assert_allclose(np.asarray(jtj_h), np.asarray(jtj_t), rtol=1e-8, atol=1e-12)
        start_cost = normal(u0)[0]
        assert cost_h < 1e-10 * start_cost  # and the steps do descend, to the noise-free optimum
        # the normal equations at y0, when the caller has them (the fitter's REFINE_BELOW check), are the
        # first step's evaluation: the same iterates with one evaluation fewer
        calls = []
        counted = lambda u: calls.append(1) or normal(u)  # noqa: E731
        u_a, cost_a, _, n_a, _, _, _ = _solvers.solve_summed(counted, u0, m, steps=6, rtol=1e-9, box=box,
                                                             at_y0=normal(u0))
        assert n_a == n_h and len(calls) == n_h - 1
        np.testing.assert_array_equal(np.asarray(u_a), np.asarray(u_h))
        assert cost_a == cost_h
        # stop_cost (the refine's REFINE_BELOW level) ends the solve, converged, at the first accepted
        # point at or below it: the same iterates as the plain solve up to there
        costs = []
        solve = lambda **k: _solvers.solve_summed(normal, u0, m, steps=20, rtol=1e-9, box=box, **k)  # noqa: E731
        *_, n_full, _, _, _ = solve(progress=lambda n, c: costs.append(c))
        level = costs[2] * 1.0001  # reached by the third step, not before
        assert costs[1] > level
        u_s, cost_s, ok_s, n_s, _, _, _ = solve(stop_cost=level)
        assert ok_s and n_s == 3 < n_full and cost_s == costs[2] <= level
        u_3, *_ = _solvers.solve_summed(normal, u0, m, steps=3, rtol=1e-9, box=box)
        np.testing.assert_array_equal(np.asarray(u_s), np.asarray(u_3))


def test_fit_refined_over_chunks_reaches_the_truth(problem_parts):
    """opf.fit on 1000 samples with a search subset of 300: the refine runs over 4 chunks of 300."""
    samples, truth, _ = problem_parts
    # (refine.below 0: always refine; noise-free data may skip it otherwise)
    config = FitConfig(search=SearchConfig(samples=300), refine=RefineConfig(below=0.0))
    res = opf.fit(samples, structure="dielectric", multistart=False, config=config)
    assert [label for _, _, label in res.history] == ["dielectric", "dielectric (all samples)"]
    assert res.samples_used == 1000 and res.metrics["relative_rmse"] < 1e-4
    for name in FREE:
        np.testing.assert_allclose(np.asarray(res.parameters[name]), np.asarray(truth[name]), atol=2e-3, rtol=2e-3)


def test_prepared_solves_are_the_ones_the_solves_run(problem_parts, tmp_path):
    """``prepare_solve`` and ``prepare_summed`` build, without running, what ``solve_in_pieces`` and
    ``solve_summed`` then call: the solves build nothing more (with the functions' executables dropped from memory
    and an empty store, so that nothing comes from this process's memory or an earlier run)."""
    from openpbr_fit import _aot

    _, truth, arrays = problem_parts
    for fn in (fitting.lm_run, _solvers._proposal, _solvers._judgement):
        fn.forget()
    folder = _aot.folder()
    _aot.enable(tmp_path / "exe")
    try:
        whole, chunks, part, u0 = _setup(truth, arrays, np.float32, 1000)  # chunks of the solve's shape, as in a fit
        box = part.box(jnp.float32)
        options = fitting.SolveOptions("lm", 100, 1e-5, 1e-6, np.float32, 8, 15)
        diag_floor = RefineConfig().diag_floor
        t0 = time.perf_counter()
        fitting.prepare_solve(whole, u0, options)
        _solvers.prepare_summed(u0, rtol=1e-5, box=box, diag_floor=diag_floor)
        assert [k for _, _, k in _aot.spans(t0)] == ["build"] * 3
        built = _aot.builds(t0)
        assert [(a, b) for a, b, _, _ in built] == [(a, b) for a, b, _ in _aot.spans(t0)]
        assert "lm_run" in {name for _, _, name, _ in built}
        # each build's seconds are those of its own three stages (no other thread built meanwhile)
        for a, b, _, seconds in built:
            assert seconds == pytest.approx(sum(y - x for x, y, _ in _aot.phases(t0) if a <= x <= y <= b))
        # each build's span holds its three stages, one after the other
        stages = _aot.phases(t0)
        for start, end, _ in _aot.spans(t0):
            inside = sorted((a, b, k) for a, b, k in stages if start <= a <= b <= end)
            assert [k for _, _, k in inside] == ["trace", "lower", "compile"]
            assert all(b1 <= a2 for (_, b1, _), (a2, _, _) in zip(inside, inside[1:]))
        t1 = time.perf_counter()
        fitting.solve_in_pieces(whole, u0, 20, "lm", options, None, lambda _: None)
        problems = chunks.problems(part, whole.structure)
        _solvers.solve_summed(lambda u: fitting.normal_equations(problems, u), u0, 3 * 1000, steps=3, rtol=1e-5,
                              box=box, diag_floor=diag_floor)
        assert [k for _, _, k in _aot.spans(t1) if k == "build"] == []
    finally:
        if folder is None:
            _aot.disable()
        else:
            _aot.enable(folder)
