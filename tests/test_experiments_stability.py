"""The quick runs of experiments/stability.py and experiments/recovery.py (issue #6).

Both scripts are imported by path and run with ``--quick --out TMP``: the stability suite's quick cases
must be free of NaN/Inf everywhere (BSDF, Jacobians, solve), the recovery quick run must find the clean
materials' structure with a small image error, and neither may touch README.md or docs/.
"""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def _documents():
    """The bytes of the README and of every docs page: what a quick run must leave as it was."""
    return {p.name: p.read_bytes() for p in [README, *sorted((ROOT / "docs").glob("*.md"))] if p.exists()}


def _load(name: str):
    path = ROOT / "experiments" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"_experiment_{name}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def _rows(path: Path):
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def readme_before():
    return _documents()


@pytest.fixture(scope="module")
def stability(tmp_path_factory, readme_before):
    module = _load("stability")
    out = tmp_path_factory.mktemp("stability")
    assert module.main(["--quick", "--out", str(out)]) == 0
    return module, out


@pytest.fixture(scope="module")
def recovery(tmp_path_factory, readme_before):
    module = _load("recovery")
    out = tmp_path_factory.mktemp("recovery")
    assert module.main(["--quick", "--out", str(out)]) == 0
    return module, out


def test_stability_quick_outputs(stability):
    module, out = stability
    md, csv_path = out / "stability_quick.md", out / "stability_quick.csv"
    assert md.is_file() and csv_path.is_file()
    assert (out / "stability_quick.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (out / "stability.md").exists()  # quick runs never write the full results
    rows = _rows(csv_path)
    assert [r["case"] for r in rows] == list(module.QUICK)  # one float32 row per quick case
    assert {r["dtype"] for r in rows} == {"float32"}
    text = md.read_text(encoding="utf-8")
    for case in module.QUICK:
        assert f"| {case} | float32 |" in text


def test_stability_quick_is_finite_and_converges(stability):
    _, out = stability
    for r in _rows(out / "stability_quick.csv"):
        for key in ("bsdf_nonfinite", "jac_start_nonfinite", "jac_solution_nonfinite", "solve_nonfinite"):
            assert int(r[key]) == 0, (r["case"], key, r[key])
        assert int(r["bsdf_values"]) > 0 and int(r["jac_entries"]) > 0
        assert r["converged"] == "True", r["case"]
        cond = float(r["condition"])
        assert 1.0 <= cond < 1e8, (r["case"], cond)  # these cases are well conditioned
        assert float(r["relative_rmse"]) < 1e-3, r["case"]  # noise-free data are fitted to rounding level


def test_stability_quick_recovers_the_determined_cases(stability):
    _, out = stability
    rows = {r["case"]: r for r in _rows(out / "stability_quick.csv")}
    # roughness exactly 0 and grazing-only lights: every free parameter recovered
    for case in ("roughness_0", "grazing_only"):
        assert float(rows[case]["max_error"]) < 1e-3, (case, rows[case]["worst"], rows[case]["max_error"])
    # the generated paragraph lists exactly the cases whose error exceeds the limit as hard (IOR 1.0001: the
    # specular is invisible, so its roughness is not determined by the data)
    text = (out / "stability_quick.md").read_text(encoding="utf-8")
    for case, r in rows.items():
        listed = f"* **{case}**" in text
        assert listed == (float(r["max_error"]) > 0.01), (case, r["max_error"])


def test_stability_hard_reasons():
    module = _load("stability")
    base = dict(bsdf_nonfinite=0, jac_start_nonfinite=0, jac_solution_nonfinite=0, solve_nonfinite=0,
                converged=True, iterations=10, condition=10.0, max_error=1e-4, worst="specular_ior",
                undetermined="", relative_rmse=1e-7)
    assert module.hard_reasons(base) == []
    assert module.hard_reasons({**base, "jac_solution_nonfinite": 3})[0].startswith("3 non-finite")
    assert "not converged" in module.hard_reasons({**base, "converged": False})[0]
    assert "infinite" in module.hard_reasons({**base, "condition": float("inf")})[0]
    assert "1.0e+09" in module.hard_reasons({**base, "condition": 1e9})[0]
    assert "specular_ior" in module.hard_reasons({**base, "max_error": 0.5})[0]


def test_recovery_quick(recovery):
    module, out = recovery
    md, csv_path = out / "recovery_quick.md", out / "recovery_quick.csv"
    assert md.is_file() and csv_path.is_file()
    assert (out / "recovery_quick.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = _rows(csv_path)
    assert [r["material"] for r in rows] == sorted(module.QUICK_MATERIALS)
    for r in rows:
        assert float(r["noise"]) == 0.0
        assert r["structure_ok"] == "True", (r["material"], r["chosen"], r["true_structure"])
        assert r["chosen"] == r["true_structure"] == "dielectric"
        assert float(r["relative_rmse"]) < 1e-3, (r["material"], r["relative_rmse"])
        assert float(r["wall_s"]) > 0.0
        assert "specular_roughness" in r["parameters"]
    assert "materials recovered" in md.read_text(encoding="utf-8")


def test_recovery_comparison_rules():
    module = _load("recovery")
    truth = module.opf.Material({"base_color": (0.2, 0.3, 0.4), "specular_ior": 1.6, "coat_weight": 1.0}).parameters
    names = module.compared(truth, truth)
    assert {"base_color", "specular_ior", "coat_weight", "coat_ior", "coat_roughness"} <= set(names)
    assert module.structure_label(truth) == "dielectric+coat"
    metal = module.opf.Material({"base_metalness": 1.0}).parameters
    assert "specular_ior" not in module.compared(metal, metal)  # disabled for a metal
    assert module.error_of("specular_ior", module.np.array([1.53]), module.np.array([1.5])) == pytest.approx(0.02)
    assert module.tolerance("base_color", noisy=True) == 0.03 and module.tolerance("coat_ior", noisy=False) == 0.02


def test_readme_unchanged(stability, recovery, readme_before):
    assert _documents() == readme_before
