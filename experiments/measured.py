"""Measured reflectance: the OpenPBR fit of BRDF tables against the simple model a user would otherwise reach for.

    python experiments/measured.py [PATH ...] [--out DIR] [--limit N] [--no-docs]

Every table in ``../shared/measured`` (a folder per material holding ``samples.npz`` and ``heldout.npz``), or the
PATHs given: such folders, folders of them, ``.npz`` / ``.csv`` tables or MERL ``.binary`` files (a file without a
held-out table beside it is judged on a random fifth of its own rows, left out of the fit).  For each material:

* ``openpbr-fit fit`` with its defaults on the training samples (the table's file, or a copy of the rows not
  held out), in fresh processes: cold (an empty compile cache of its own) and then warm (that cache filled),
  timed as the user waits; the material the cold run writes is the one judged;
* the simple model: Lambert + isotropic GGX (diffuse RGB, specular RGB, roughness; 7 parameters, no Fresnel,
  separable Smith masking) fitted with ``scipy.optimize.least_squares`` (trust-region reflective, from three
  roughness starts) twice, on the fitter's relative residuals and on log-compressed ones;
* every fit judged on the held-out directions in two metrics: the linear relative RMSE the fitter reports,
  sqrt(mean(((p - o) / (|o| + 0.01 mean|o_c|))^2)), and a log-compressed RMSE,
  sqrt(mean((ln(p+ + s_c) - ln(o + s_c))^2)) with s_c = 0.01 mean|o_c| (p+ = max(p, 0)).

Writes DIR/measured.csv, DIR/measured.md, DIR/measured.png (measured, OpenPBR and simple-model spheres under one
light, the measured one looked up in the tables by the nearest direction pair, as ``--report`` does) and,
without ``--no-docs``/``--limit``/PATHs, the docs section ``measured`` and the README's headline.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))
sys.path.insert(0, str(ROOT))

SHARED = ROOT.parent / "shared" / "measured"
FLOOR = 0.01
STARTS = (0.1, 0.3, 0.6)


@dataclass
class Table:
    name: str
    samples: object
    heldout: object
    path: Path  # the file the material came from
    split: bool = False  # its held-out rows were drawn here (the command line fits a copy of the others)


# ------------------------------------------------------------------------------------------ the data

def tables(paths: List[str]) -> List[Table]:
    """The materials of ``paths`` (see the module); the shared set by default."""
    import openpbr_fit as opf

    roots = [Path(p) for p in paths] or [SHARED]
    found: List[Table] = []
    for root in roots:
        if root.is_file():
            samples = opf.load_samples(root)
            rng = np.random.default_rng(0)
            test = rng.random(len(samples)) < 0.2
            found.append(Table(root.stem, samples.select(np.flatnonzero(~test)), samples.select(np.flatnonzero(test)),
                               root, split=True))
            continue
        for s in sorted(root.rglob("samples.npz")):
            held = s.with_name("heldout.npz")
            found.append(Table(s.parent.name, opf.load_table(s),
                               opf.load_table(held) if held.exists() else None, s))
    return found


# ------------------------------------------------------------------------------------------ metrics

def _floors(obs: np.ndarray) -> np.ndarray:
    return FLOOR * np.mean(np.abs(obs), axis=0)


def relative_rmse(pred, obs) -> float:
    return float(np.sqrt(np.mean(((pred - obs) / (np.abs(obs) + _floors(obs) + 1e-12)) ** 2)))


def log_rmse(pred, obs) -> float:
    s = _floors(obs) + 1e-12
    return float(np.sqrt(np.mean((np.log(np.maximum(pred, 0.0) + s) - np.log(np.maximum(obs, 0.0) + s)) ** 2)))


# ------------------------------------------------------------------------------------------ the simple model

def lambert_ggx(x: np.ndarray, wo: np.ndarray, wi: np.ndarray) -> np.ndarray:
    """f cos(theta_i) of Lambert + isotropic GGX: x = (kd rgb, ks rgb, roughness), alpha = roughness^2."""
    kd, ks, r = x[:3], x[3:6], x[6]
    a2 = max(r, 1e-3) ** 4
    h = wo + wi
    h = h / np.linalg.norm(h, axis=-1, keepdims=True)
    ch = np.clip(h[:, 2], 1e-6, 1.0)
    d = a2 / (math.pi * ((a2 - 1.0) * ch * ch + 1.0) ** 2)
    co, ci = np.clip(wo[:, 2], 1e-6, 1.0), np.clip(wi[:, 2], 1e-6, 1.0)

    def g1(c):
        return 2.0 * c / (c + np.sqrt(a2 + (1.0 - a2) * c * c))

    spec = d * g1(co) * g1(ci) / (4.0 * co * ci)
    return (kd[None, :] / math.pi + ks[None, :] * spec[:, None]) * ci[:, None]


def fit_simple(samples, residual: str) -> np.ndarray:
    """The simple model's parameters fitted to ``samples`` on ``relative`` or ``log`` residuals."""
    from scipy.optimize import least_squares

    wo, wi = np.asarray(samples.wo, float), np.asarray(samples.wi, float)[:, 0]
    obs = np.asarray(samples.observed, float)
    s = _floors(obs) + 1e-12
    w = 1.0 / (np.abs(obs) + s)

    def res(x):
        p = lambert_ggx(x, wo, wi)
        if residual == "log":
            return (np.log(np.maximum(p, 0.0) + s) - np.log(np.maximum(obs, 0.0) + s)).ravel()
        return ((p - obs) * w).ravel()

    albedo = np.clip(np.percentile(obs / np.maximum(wi[:, 2:3], 1e-3), 20, axis=0) * math.pi, 1e-3, 1.0)
    best = None
    for r in STARTS:
        x0 = np.concatenate([albedo, np.full(3, 0.5), [r]])
        sol = least_squares(res, x0, bounds=([0.0] * 6 + [0.01], [1.0] * 3 + [np.inf] * 3 + [1.0]), method="trf",
                            max_nfev=200)
        if best is None or sol.cost < best.cost:
            best = sol
    return best.x


# ------------------------------------------------------------------------------------------ one material

@dataclass
class Fitted:
    """The material ``openpbr-fit fit`` wrote: its values, the structure they need, and its JSON document."""

    parameters: Dict[str, object]
    structure: object
    doc: dict

    @classmethod
    def read(cls, path: Path) -> "Fitted":
        from openpbr_fit._bsdf import structure_of

        doc = json.loads(path.read_text())
        values = {k: (np.asarray(v, float) if isinstance(v, list) else v) for k, v in doc["parameters"].items()}
        return cls(values, structure_of(values), doc)


def openpbr_prediction(fitted, samples) -> np.ndarray:
    """The fitted material's values of ``samples`` (one light each, unit illuminance: tables); ``fitted``: a
    :class:`Fitted` or an ``openpbr_fit.fit`` result (containment.py), anything with ``parameters`` and
    ``structure``."""
    from openpbr_fit._report import model_values

    return model_values(fitted.parameters, fitted.structure, np.asarray(samples.wo, float),
                        np.asarray(samples.wi, float)[:, 0]) * np.asarray(samples.illuminance, float)[:, 0]


def command_line_fits(table: Table, options: Dict[str, object]) -> Tuple[float, float, Fitted, str]:
    """(cold, warm wall seconds, the cold run's material, the warm run's structure) of ``openpbr-fit fit`` on the
    table's training samples: two fresh processes sharing a compile cache that starts empty
    (``OPENPBR_FIT_CACHE_DIR``).  A file split here is fitted from a copy of its training rows."""
    import os
    import subprocess
    import tempfile

    import openpbr_fit as opf

    with tempfile.TemporaryDirectory(prefix="measured-") as tmp:
        env = dict(os.environ, OPENPBR_FIT_CACHE_DIR=str(Path(tmp) / "cache"))
        source = table.path
        if table.split:
            source = Path(tmp) / "training.npz"
            s = table.samples
            opf.write_table(source, np.asarray(s.wo, float), np.asarray(s.wi, float)[:, 0],
                            np.asarray(s.observed, float), color_space=s.meta.color_space)
        walls, fitted = [], []
        extra = [f"--{k}={v}" for k, v in options.items()]
        for run in ("cold", "warm"):
            out = Path(tmp) / f"{run}.json"
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "openpbr_fit", "fit", str(source), "-o", str(out),
                                   "--quiet"] + extra, env=env, capture_output=True, text=True)
            walls.append(time.perf_counter() - t0)
            if proc.returncode not in (0, 3) or not out.exists():
                raise RuntimeError(f"{table.path}: fit failed (exit {proc.returncode}): {proc.stderr[-2000:]}")
            fitted.append(Fitted.read(out))
        return walls[0], walls[1], fitted[0], fitted[1].doc["fit"]["structure"]


def layer_gains(structure: str, candidates: List[dict]) -> Dict[str, object]:
    """For each layer of the chosen structure: how much higher the held-out cost of the search's fit of the
    structure without it is than the chosen structure's (a share; None where the search has no plausible fit of
    such a structure: it added that layer before another one, or refused one).  Labels are compared without
    ``anisotropic``."""
    def plain(label):
        return "+".join(x for x in label.split("+") if x != "anisotropic")

    held: Dict[str, float] = {}
    for c in candidates:
        if c.get("heldout_rmse") and not c.get("implausible"):
            key = plain(c["structure"])
            held[key] = min(held.get(key, math.inf), c["heldout_rmse"])
    parts = plain(structure).split("+")
    chosen = held.get("+".join(parts))
    gains: Dict[str, object] = {}
    for layer in parts[1:]:
        parent = held.get("+".join(x for x in parts if x != layer))
        gains[layer] = None if parent is None or chosen is None else round((parent / chosen) ** 2 - 1.0, 4)
    return gains


def measure(table: Table, options: Dict[str, object]) -> Tuple[Dict[str, object], Fitted]:
    held = table.heldout
    cold, warm, fitted, warm_structure = command_line_fits(table, options)
    fit = fitted.doc["fit"]
    obs = np.asarray(held.observed, float)
    pred = openpbr_prediction(fitted, held)
    row: Dict[str, object] = dict(
        material=table.name, samples=len(table.samples), heldout=len(held), structure=fit["structure"],
        cold_s=round(cold, 2), warm_s=round(warm, 2), warm_structure=warm_structure,
        fit_s=round(fit["wall_time_s"], 2), compile_s=round(fit["compile_time_s"], 2),
        train_rel=fit["metrics"]["relative_rmse"], heldout_rel=relative_rmse(pred, obs),
        heldout_log=log_rmse(pred, obs), warnings=len(fit["warnings"]),
        parameters=json.dumps({k: v for k, v in fitted.doc["parameters"].items()}, default=float),
        candidates=json.dumps([[c["structure"], round(c["cost"], 3),
                                c.get("heldout_rmse") and round(c["heldout_rmse"], 5), c.get("implausible")]
                               for c in fit["candidates"]]))
    row["layer_gains"] = json.dumps(layer_gains(fit["structure"], fit["candidates"]))
    wo, wi = np.asarray(held.wo, float), np.asarray(held.wi, float)[:, 0]
    for residual in ("relative", "log"):
        t1 = time.perf_counter()
        x = fit_simple(table.samples, residual)
        p = lambert_ggx(x, wo, wi)
        row[f"simple_{residual}_rel"] = relative_rmse(p, obs)
        row[f"simple_{residual}_log"] = log_rmse(p, obs)
        row[f"simple_{residual}_s"] = round(time.perf_counter() - t1, 2)
        row[f"simple_{residual}_x"] = json.dumps([round(float(c), 5) for c in x])
    row["simple_rel"] = min(row["simple_relative_rel"], row["simple_log_rel"])
    row["simple_log"] = min(row["simple_relative_log"], row["simple_log_log"])
    row["beats_rel"] = row["heldout_rel"] <= row["simple_rel"]
    row["beats_log"] = row["heldout_log"] <= row["simple_log"]
    return row, fitted


# ------------------------------------------------------------------------------------------ outputs

COLUMNS = ("material", "samples", "heldout", "structure", "cold_s", "warm_s", "warm_structure", "fit_s", "compile_s",
           "train_rel", "heldout_rel",
           "heldout_log", "simple_relative_rel", "simple_relative_log", "simple_log_rel", "simple_log_log",
           "simple_rel", "simple_log", "beats_rel", "beats_log", "layer_gains", "warnings", "simple_relative_s", "simple_log_s",
           "simple_relative_x", "simple_log_x", "parameters", "candidates")


def summary(rows: List[dict]) -> str:
    both = sum(bool(r["beats_rel"]) and bool(r["beats_log"]) for r in rows)
    med = lambda k: float(np.median([r[k] for r in rows]))  # noqa: E731
    return ("| on held-out directions | OpenPBR fit | Lambert + GGX |\n|---|---|---|\n"
            f"| median relative RMSE | {med('heldout_rel'):.3f} | {med('simple_rel'):.3f} |\n"
            f"| median log RMSE | {med('heldout_log'):.3f} | {med('simple_log'):.3f} |\n"
            f"| tables where OpenPBR's error is at most the simple model's, in both | {both} of {len(rows)} | |\n"
            f"| median time of a fit, `openpbr-fit fit` cold / warm | {med('cold_s'):.1f} s / {med('warm_s'):.1f} s "
            f"| {med('simple_relative_s') + med('simple_log_s'):.1f} s (both scipy fits) |")


def gains_text(row: dict) -> str:
    gains = json.loads(row["layer_gains"])
    return ", ".join(f"{layer} {'—' if g is None else f'+{100 * g:.0f} %'}" for layer, g in gains.items()) or "—"


def markdown(rows: List[dict], total: float) -> str:
    head = ("| material | chosen structure | `openpbr-fit fit` cold / warm | held-out rel. RMSE: OpenPBR / simple | "
            "held-out log RMSE: OpenPBR / simple | held-out cost without each layer | warnings |\n"
            "|---|---|---|---|---|---|---|")
    body = []
    for r in rows:
        mark = lambda ok: "" if ok else " ✗"  # noqa: E731
        other = "" if r["warm_structure"] == r["structure"] else f" (warm: {r['warm_structure']})"
        body.append(f"| {r['material']} | {r['structure']} | {r['cold_s']:.1f} s / {r['warm_s']:.1f} s{other} | "
                    f"{r['heldout_rel']:.3f} / {r['simple_rel']:.3f}{mark(r['beats_rel'])} | "
                    f"{r['heldout_log']:.3f} / {r['simple_log']:.3f}{mark(r['beats_log'])} | {gains_text(r)} | "
                    f"{r['warnings']} |")
    return (summary(rows) + f"\n\nWritten by `python experiments/measured.py` ({len(rows)} tables, {total:.0f} s in "
            "all, 2 CPU cores). Each material is fitted by `openpbr-fit fit samples.npz` with its defaults, in a fresh "
            "process, and the material it writes is judged on `heldout.npz`, directions it did not see. The time is "
            "what the user waits for: cold (an empty compile cache: tracing and compiling every structure the search "
            "tries) and warm (the same fit again, in another process). The simple model is Lambert + isotropic GGX "
            "(7 parameters) fitted with scipy on the fitter's relative residuals and on log-compressed ones; the "
            "better of the two in each metric is shown (✗: OpenPBR's error is the larger). *Held-out cost without each "
            "layer*: how much higher the held-out cost (the fit's own residual) of the search's fit of the structure "
            "without that layer is than the chosen structure's, from the fit's candidates (a layer is kept only when "
            "it lowers the held-out cost of the structure it extends by 2 %; —: the search has no plausible fit of such a "
            "structure: it added that layer before another, or refused the structure's layers).\n\n" + head + "\n"
            + "\n".join(body))


def spheres(results: List[Tuple[Table, object, np.ndarray]], path: Path, size: int = 64) -> None:
    """Measured | OpenPBR | simple model for each material (two materials a row): a sphere seen from +z under one
    light at 40 degrees, the measured one looked up in the tables (see ``openpbr_fit._report``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.spatial import cKDTree

    from openpbr_fit._report import lookup_key, model_values, sphere_pairs

    light = np.array([math.sin(math.radians(40)), 0.0, math.cos(math.radians(40))])
    inside, wo, wi, lit = sphere_pairs(size, light)
    rows = (len(results) + 1) // 2
    fig, axes = plt.subplots(rows, 6, figsize=(9, 1.6 * rows), squeeze=False)
    for k, (table, result, x) in enumerate(results):
        both = [table.samples] + ([table.heldout] if table.heldout is not None else [])
        tw = np.concatenate([np.asarray(s.wo, float) for s in both])
        ti = np.concatenate([np.asarray(s.wi, float)[:, 0] for s in both])
        tv = np.concatenate([np.asarray(s.observed, float) for s in both])
        _, nearest = cKDTree(lookup_key(tw, ti)).query(lookup_key(wo[lit], wi[lit]))
        values = [tv[nearest], model_values(result.parameters, result.structure, wo[lit], wi[lit]),
                  lambert_ggx(x, wo[lit], wi[lit])]
        scale = float(np.percentile(values[0], 99)) or 1.0
        for j, val in enumerate(values):
            ax = axes[k // 2, 3 * (k % 2) + j]
            img = np.zeros((size, size, 3))
            disk = np.zeros((int(inside.sum()), 3))
            disk[lit] = val / scale
            img[inside] = disk
            ax.imshow(np.clip(img, 0, 1) ** (1 / 2.2))
            ax.set_xticks([])
            ax.set_yticks([])
            if k < 2:
                ax.set_title(("measured", "OpenPBR fit", "Lambert + GGX")[j], fontsize=7)
            if j == 0:
                ax.set_ylabel(table.name, fontsize=6)
    for k in range(len(results), 2 * rows):
        for j in range(3):
            axes[k // 2, 3 * (k % 2) + j].axis("off")
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="*", help="tables, material folders or folders of them (default: ../shared/measured)")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    ap.add_argument("--limit", type=int, help="only the first N materials (no docs)")
    ap.add_argument("--no-docs", action="store_true", help="write DIR only, leave the docs and the README alone")
    ap.add_argument("--residual", help="openpbr_fit.fit's residual (default: its own); not the docs")
    args = ap.parse_args(argv)
    t_all = time.perf_counter()
    found = tables(args.paths)[:args.limit] if args.limit else tables(args.paths)
    if not found:
        print("no tables found", file=sys.stderr)
        return 2
    rows, drawn = [], []
    for table in found:
        row, fitted = measure(table, {} if args.residual is None else {"residual": args.residual})
        rows.append(row)
        drawn.append((table, fitted, np.asarray(json.loads(row["simple_relative_x"]))))
        print(f"{row['material']:24s} {row['structure']:40s} held-out rel {row['heldout_rel']:.3f} "
              f"(simple {row['simple_rel']:.3f}), log {row['heldout_log']:.3f} (simple {row['simple_log']:.3f}), "
              f"{row['cold_s']:.1f} s cold, {row['warm_s']:.1f} s warm", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "measured.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: r[k] for k in COLUMNS})
    text = markdown(rows, time.perf_counter() - t_all)
    (out / "measured.md").write_text(text + "\n", encoding="utf-8")
    spheres(drawn, out / "measured.png")
    if not (args.no_docs or args.limit or args.paths or args.residual):
        from _docs import replace_section

        replace_section("measured", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
