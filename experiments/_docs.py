"""Write what an experiment script measured into the docs, and its headline into the README.

Every generated table lives between ``<!-- name:start -->`` and ``<!-- name:end -->`` in one file of ``docs/``
(:data:`SECTIONS` says which).  :func:`replace_section` replaces it, then refreshes the README's headline tables
(:func:`write_headlines`), which are cut from those sections: the README shows a few rows and columns of three of
them and links to the rest.  ``python experiments/_docs.py`` refreshes the headlines alone.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path
from typing import Callable, Dict, List, Optional

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"

SECTIONS: Dict[str, str] = {
    "reference-compare": "bsdf.md",
    "bsdf-throughput": "bsdf.md",
    "reference-render": "bsdf.md",
    "reference-fit": "fitting.md",
    "layer-order": "fitting.md",
    "stability": "fitting.md",
    "recovery": "fitting.md",
    "measured": "fitting.md",
    "containment": "fitting.md",
    "fit-timing": "performance.md",
    "fit-time-breakdown": "performance.md",
    "error-vs-runtime": "performance.md",
    "scaling": "performance.md",
    "svbrdf-scaling": "maps.md",
    "svbrdf-alternatives": "maps.md",
    "svbrdf-smoothing": "maps.md",
    "svbrdf-scale-out": "maps.md",
    "svbrdf-gpu": "maps.md",
}


def _markers(name: str):
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def read_section(name: str, path: Path) -> Optional[str]:
    start, end = _markers(name)
    body = path.read_text(encoding="utf-8") if path.exists() else ""
    if start not in body or end not in body:
        return None
    return body.split(start, 1)[1].split(end, 1)[0].strip()


def _put(name: str, text: str, path: Path) -> bool:
    start, end = _markers(name)
    if not path.exists():
        return False
    body = path.read_text(encoding="utf-8")
    if start not in body or end not in body:
        return False
    head, rest = body.split(start, 1)
    _, tail = rest.split(end, 1)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(f"{head}{start}\n{text.strip()}\n{end}{tail}", encoding="utf-8")
    tmp.replace(path)
    return True


def arguments(doc: str):
    """An experiment's command line: ``--quick``, ``--out DIR`` (default experiments/results) and ``--no-docs``."""
    import argparse

    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    ap.add_argument("--no-docs", action="store_true")
    return ap


def publish(name: str, text: str, docs: bool) -> None:
    """Print an experiment's table and, where ``docs``, put it into its docs section (:func:`replace_section`)."""
    print(text)
    if docs:
        replace_section(name, text)


def replace_section(name: str, text: str) -> bool:
    """Put ``text`` into the docs section ``name`` (see :data:`SECTIONS`) and refresh the README's headlines;
    False if the section's markers are absent."""
    done = _put(name, text, DOCS / SECTIONS[name])
    if done:
        write_headlines()
    return done


# ------------------------------------------------------------------------------------------ headlines

def _first_table(text: str) -> List[List[str]]:
    """The rows (cells) of the first markdown table in ``text``, header first, without the rule."""
    rows, seen = [], False
    for line in text.splitlines():
        if line.startswith("|"):
            seen = True
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(re.fullmatch(r":?-+:?", c) for c in cells):
                rows.append(cells)
        elif seen:
            break
    return rows


def _table(rows: List[List[str]]) -> str:
    out = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(rows[0])]
    out += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(out)


def _columns(rows: List[List[str]], names: List[str], keep: Callable[[Dict[str, str]], bool] = lambda r: True):
    header = rows[0]
    idx = [header.index(n) for n in names]
    body = [r for r in rows[1:] if keep(dict(zip(header, r)))]
    return [[header[i] for i in idx]] + [[r[i] for i in idx] for r in body]


def _headline_reference() -> Optional[str]:
    text = read_section("reference-compare", DOCS / "bsdf.md")
    rows = _first_table(text or "")
    if not rows:
        return None
    rows = _columns(rows, ["group", "materials", "median rel. err", "p95 rel. err"])
    return (_table(rows) + "\n\nPer-value relative error of our BSDF against Adobe's openpbr-bsdf, written by "
            "`experiments/reference_compare.py`; where and why the two differ by design: "
            "[docs/bsdf.md](docs/bsdf.md#agreement-with-an-independent-implementation-adobe-openpbr-bsdf).")


def _headline_fit_time() -> Optional[str]:
    text = read_section("fit-timing", DOCS / "performance.md")
    rows = _first_table(text or "")
    if not rows:
        return None
    rows = _columns(rows, ["capture", "chosen", "relative RMSE", "cold wall (compile)", "warm wall"])
    return (_table(rows) + "\n\n`openpbr-fit fit FOLDER` on the 64×64×12 captures of `data_synthetic/` (2 CPU cores; "
            "warm: the compile cache filled), written by `experiments/bench_fit.py`; more in "
            "[docs/performance.md](docs/performance.md#fit-time-on-the-synthetic-captures).")


def _headline_error_vs_runtime() -> Optional[str]:
    text = read_section("error-vs-runtime", DOCS / "performance.md")
    rows = _first_table(text or "")
    if not rows:
        return None
    rows = _columns(rows, ["capture", "free", "lm", "optx-lm", "dogleg", "bfgs", "adam", "scipy-trf"],
                    keep=lambda r: r.get("dtype") == "float32" and "_like_" not in r.get("capture", ""))
    return (_table(rows) + "\n\nRun time (compile excluded) to an image relative RMSE of 1e-3 from the fitter's start, "
            "for the project's Levenberg–Marquardt (`lm`) and other solvers (—: not reached; in brackets the error "
            "where the run ended), written by `experiments/error_vs_runtime.py`; the plots and the 1e-4 level in "
            "[docs/performance.md](docs/performance.md#error-against-run-time).")


def _headline_measured() -> Optional[str]:
    text = read_section("measured", DOCS / "fitting.md")
    rows = _first_table(text or "")
    if not rows:
        return None
    return (_table(rows) + "\n\nFits of 14 measured materials' BRDF tables (MERL, RGL-EPFL, Nielsen), judged on "
            "directions they did not see, against Lambert + isotropic GGX fitted to the same tables; written by "
            "`experiments/measured.py`, the table per material in "
            "[docs/fitting.md](docs/fitting.md#measured-materials).")


def _headline_maps_scale() -> Optional[str]:
    text = read_section("svbrdf-scale-out", DOCS / "maps.md")
    rows = _first_table(text or "")
    if not rows:
        return None
    rows = _columns(rows, ["run", "texels", "cold wall", "warm wall", "peak RSS", "colour ok", "roughness ok",
                           "normal ok"],
                    keep=lambda r: "tiles of" not in r.get("run", "") and "CPU devices" not in r.get("run", ""))
    return (_table(rows) + "\n\nSpatially varying fits (`opf.fit_maps`, which `openpbr-fit fit FOLDER --maps OUT` "
            "runs; dielectric given, normals fitted, 16 lights, 2 CPU cores; cold: compiles included, warm: a second "
            "fit in the same process); ok: the share of texels within 0.01 of the "
            "truth (1° for the normal). Written by `experiments/svbrdf_scaling.py --scale-out`; devices, tile sizes "
            "and the rest in [docs/maps.md](docs/maps.md#scale-out).")


HEADLINES = {"headline-reference": _headline_reference, "headline-fit-time": _headline_fit_time,
             "headline-error-vs-runtime": _headline_error_vs_runtime, "headline-measured": _headline_measured,
             "headline-maps-scale": _headline_maps_scale}


def write_headlines() -> List[str]:
    """Refreshes the README's headline sections from the docs; returns the names written."""
    written = []
    for name, make in HEADLINES.items():
        text = make()
        if text is not None and _put(name, text, README):
            written.append(name)
    return written


if __name__ == "__main__":
    print("wrote", ", ".join(write_headlines()) or "nothing", file=sys.stderr)
