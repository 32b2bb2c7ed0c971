"""The run-time experiments (issue #6) in their --quick mode: outputs exist, are complete and make sense.

Runs ``experiments/error_vs_runtime.py`` and ``experiments/scaling.py`` (imported by path) once each,
module-scoped, and checks their CSV/markdown/PNG outputs; README.md and docs/ must be left byte for byte as they were.
"""

from __future__ import annotations

import csv
import importlib.util
import math
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def _documents():
    """The bytes of the README and of every docs page: what a quick run must leave as it was."""
    return {p.name: p.read_bytes() for p in [README, *sorted((ROOT / "docs").glob("*.md"))] if p.exists()}


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"_experiment_{name}", ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while the class is created
    spec.loader.exec_module(mod)
    return mod


def _rows(path: Path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _num(row, key) -> float:
    return float(row[key])


@pytest.fixture(scope="module")
def evr(tmp_path_factory):
    out = tmp_path_factory.mktemp("evr")
    mod = _load("error_vs_runtime")
    before = _documents()
    assert mod.main(["--quick", "--out", str(out)]) == 0
    return mod, out, before, _documents()


@pytest.fixture(scope="module")
def scaling(tmp_path_factory):
    out = tmp_path_factory.mktemp("scaling")
    mod = _load("scaling")
    before = _documents()
    assert mod.main(["--quick", "--out", str(out)]) == 0
    return mod, out, before, _documents()


# ------------------------------------------------------------------------------ error against run time

def test_evr_outputs_and_readme_untouched(evr):
    mod, out, before, after = evr
    assert after == before
    for name in ("error_vs_runtime_quick.csv", "error_vs_runtime_quick.md", "error_vs_runtime_quick_trajectories.csv",
                 "error_vs_runtime_quick_float32.png", "error_vs_runtime_quick_float32_params.png"):
        p = out / name
        assert p.is_file() and p.stat().st_size > 0, name
    assert (out / "error_vs_runtime_quick_float32.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "error_vs_runtime_quick.md").read_text()
    assert "Adam learning rate" in md
    assert md.count("| plastic_like_32 | float32 |") == len(mod.QUICK_SOLVERS)  # the table of all runs


def test_evr_one_row_per_solver_all_finite(evr):
    mod, out, _, _ = evr
    rows = _rows(out / "error_vs_runtime_quick.csv")
    solvers = [r["solver"] for r in rows]
    assert sorted(solvers) == sorted(mod.QUICK_SOLVERS)
    assert {(r["capture"], r["dtype"]) for r in rows} == {("plastic_like_32", "float32")}
    for r in rows:
        for key in ("compile_s", "run_s", "start_rel_rmse", "start_param_error", "final_rel_rmse",
                    "final_param_error", "cap_s"):
            assert math.isfinite(_num(r, key)), (r["solver"], key, r[key])
        assert _num(r, "compile_s") >= 0.0 and _num(r, "run_s") > 0.0
        assert int(r["steps"]) >= 1
        assert int(r["samples"]) > 1000 and int(r["free_parameters"]) == 9  # dielectric: 3 colours x2 + 3 scalars
        # every solver improves on the common start
        assert _num(r, "final_rel_rmse") < _num(r, "start_rel_rmse")
        # a level reached is reached at a time within the run
        for lv in mod.LEVELS:
            if r[f"t_{lv:g}"]:
                assert 0.0 < _num(r, f"t_{lv:g}") <= _num(r, "run_s") + 1e-6
    starts = {r["start_rel_rmse"] for r in rows}
    assert len(starts) == 1, "all solvers must start from the same point"


def test_evr_lm_reaches_noise_free_truth(evr):
    mod, out, _, _ = evr
    lm = next(r for r in _rows(out / "error_vs_runtime_quick.csv") if r["solver"] == "lm")
    assert lm["status"] == "ok"
    assert _num(lm, "final_rel_rmse") <= 1e-3
    assert _num(lm, "final_param_error") <= 1e-2
    assert lm["t_0.001"] and _num(lm, "ratio_0.001") == pytest.approx(1.0)
    # a level is never reached before a looser one
    assert _num(lm, "t_0.01") <= _num(lm, "t_0.001")


def test_evr_trajectories_monotone_in_time(evr):
    mod, out, _, _ = evr
    traj = _rows(out / "error_vs_runtime_quick_trajectories.csv")
    by = {}
    for r in traj:
        by.setdefault(r["solver"], []).append((int(r["step"]), float(r["time_s"]), float(r["rel_rmse"])))
    assert set(by) == set(mod.QUICK_SOLVERS)
    for sv, pts in by.items():
        pts.sort()
        times = [t for _, t, _ in pts]
        assert all(b >= a for a, b in zip(times, times[1:])), sv
        assert all(math.isfinite(e) for _, _, e in pts), sv
    # LM's recorded iterates: the error falls from the first to the last by orders of magnitude
    lm = sorted(by["lm"])
    assert lm[-1][2] < 1e-2 * lm[0][2]


# ------------------------------------------------------------------------------------------ scaling

def test_scaling_outputs_and_readme_untouched(scaling):
    mod, out, before, after = scaling
    assert after == before
    for name in ("scaling_quick.csv", "scaling_quick.md", "scaling_quick.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    md = (out / "scaling_quick.md").read_text()
    assert "summed over chunks" in md and "30000 samples: 5 chunks" in md  # 30000 samples: chunks of 6000


def test_scaling_rows_complete_and_finite(scaling):
    mod, out, _, _ = scaling
    rows = _rows(out / "scaling_quick.csv")
    assert all(not r["error"] for r in rows), [r["error"] for r in rows]
    samples = [r for r in rows if r["sweep"] == "samples"]
    params = [r for r in rows if r["sweep"] == "parameters"]
    assert [int(r["samples"]) for r in samples] == list(mod.QUICK_SAMPLES)
    assert sorted(r["structure"] for r in params) == sorted(mod.QUICK_STRUCTURES)
    fitted = [r for r in rows if int(r["samples"]) <= mod.QUICK_FIT_LIMIT]
    assert len(fitted) == len(rows) - 1  # the largest size times one LM iteration only
    for r in fitted:
        for key in ("fit_cold_s", "fit_warm_s", "compile_s", "per_iteration_s", "rel_rmse", "max_param_error",
                    "rss_data_mb", "rss_fit_mb", "free_parameters", "iterations"):
            assert math.isfinite(_num(r, key)), (r["structure"], r["samples"], key)
        assert _num(r, "rss_fit_mb") >= _num(r, "rss_data_mb") > 50.0  # a JAX process holds > 50 MB
        assert _num(r, "fit_cold_s") > 0.0 and _num(r, "fit_warm_s") > 0.0
        assert _num(r, "fit_reported_compile_s") > 0.0  # the first call built (traced, compiled) its solve
        assert _num(r, "rel_rmse") >= 0.5 * mod.NOISE  # the table's noise cannot be fitted away
        if r["structure"] == "dielectric":
            # the true structure fits down to the table's noise, and recovers the parameters
            assert _num(r, "rel_rmse") <= 1.5 * mod.NOISE
            assert _num(r, "max_param_error") <= 0.01
    for r in samples:
        for key in ("step_s", "forward_s", "rss_step_mb", "free_parameters"):
            assert math.isfinite(_num(r, key)) and _num(r, key) > 0.0


def test_scaling_sweeps_consistent(scaling):
    # (no timed comparisons here: the script measures speed, the README shows it)
    mod, out, _, _ = scaling
    rows = _rows(out / "scaling_quick.csv")
    samples = sorted((r for r in rows if r["sweep"] == "samples"), key=lambda r: int(r["samples"]))
    # the sample sweep varies the sample count only: one structure, the same free parameters
    assert len({r["structure"] for r in samples}) == 1
    assert len({int(r["free_parameters"]) for r in samples}) == 1
    assert len({int(r["samples"]) for r in samples}) == len(samples) >= 2
    params = {r["structure"]: r for r in rows if r["sweep"] == "parameters"}
    assert int(params["dielectric+coat"]["free_parameters"]) > int(params["dielectric"]["free_parameters"])
    for r in params.values():
        assert _num(r, "compile_s") >= 0.0 and math.isfinite(_num(r, "compile_s"))
