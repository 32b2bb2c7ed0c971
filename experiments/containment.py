"""How nearly OpenPBR contains the simple model: the OpenPBR fit of the Lambert + GGX model's own values.

    python experiments/containment.py [MATERIAL ...] [--no-docs]

For each measured table named (default: those of ``experiments/results/measured.csv`` where the OpenPBR fit's
held-out error exceeded the simple model's in either metric), the simple model's two fits recorded there (on
relative and on log residuals) are evaluated at the table's training and held-out directions, and
``openpbr_fit.fit`` (defaults, structure search) is fitted to those values in place of the measurements.  Its
held-out error against the simple model's values, in the two metrics of ``measured.py``, says how far the
closest OpenPBR material is from that Lambert + GGX BRDF: where it is small beside the error of either model
on the measurements, an OpenPBR fit that loses to the simple model on the measurements is the fitter's loss,
not the model's.

Writes experiments/results/containment.md and, without ``--no-docs``, the docs section ``containment``.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT))

import measured as M  # noqa: E402

RESULTS = ROOT / "experiments" / "results"


def with_values(samples, x: np.ndarray):
    """``samples`` whose observed values are the simple model's at parameters ``x`` (one light each)."""
    import equinox as eqx

    wo, wi = np.asarray(samples.wo, float), np.asarray(samples.wi, float)[:, 0]
    values = M.lambert_ggx(x, wo, wi) * np.asarray(samples.illuminance, float)[:, 0]
    observed = np.asarray(values, dtype=np.asarray(samples.observed).dtype)
    return eqx.tree_at(lambda s: s.observed, samples, observed), values


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("materials", nargs="*", help="names of measured.csv's rows (default: those OpenPBR lost)")
    ap.add_argument("--no-docs", action="store_true")
    args = ap.parse_args(argv)
    import openpbr_fit as opf

    rows = {r["material"]: r for r in csv.DictReader(open(RESULTS / "measured.csv", encoding="utf-8"))}
    names = args.materials or [n for n, r in rows.items() if r["beats_rel"] != "True" or r["beats_log"] != "True"]
    unknown = sorted(set(names) - set(rows))
    if unknown:
        print(f"not in measured.csv: {', '.join(unknown)}", file=sys.stderr)
        return 2
    t_all = time.perf_counter()
    lines = []
    for table in M.tables([]):
        if table.name not in names:
            continue
        row = rows[table.name]
        for residual in ("relative", "log"):
            x = np.asarray(json.loads(row[f"simple_{residual}_x"]), dtype=float)
            train, _ = with_values(table.samples, x)
            held, truth = with_values(table.heldout, x)
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                result = opf.fit(train)
            pred = M.openpbr_prediction(result, held)
            line = (f"| {table.name} | {residual} | {result.candidate.label} | "
                    f"{M.relative_rmse(pred, truth):.4f} | {M.log_rmse(pred, truth):.4f} | "
                    f"{float(row[f'simple_{residual}_rel']):.3f} / {float(row[f'simple_{residual}_log']):.3f} | "
                    f"{time.perf_counter() - t0:.0f} s |")
            print(line, flush=True)
            lines.append(line)
    text = "\n".join([
        f"Written by `python experiments/containment.py` ({len(names)} tables, "
        f"{time.perf_counter() - t_all:.0f} s in all). The simple model's fits of `measured.csv` evaluated at each "
        "table's directions, and `openpbr_fit.fit` (defaults) fitted to those values; its error is against the "
        "simple model's values on the held-out directions. The last column is the simple model's own held-out "
        "error on the measurements, for scale.",
        "",
        "| material | simple model fitted on | OpenPBR structure | held-out rel. RMSE | held-out log RMSE | "
        "simple model on the measurements (rel. / log) | wall |",
        "|---|---|---|---|---|---|---|",
        *lines])
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "containment.md").write_text(text + "\n", encoding="utf-8")
    if not args.no_docs:
        from _docs import replace_section

        replace_section("containment", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
