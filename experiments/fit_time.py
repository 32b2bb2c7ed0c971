"""Where a fit's time goes, cold and warm: importing, tracing, lowering, compiling, loading stored executables, and
the rest (the solves themselves, the noise tests, the report).

    python experiments/fit_time.py [PATH ...] [--no-docs] [--out DIR]

Each input (default: data_synthetic/plastic, data_synthetic/coated and, where ``../shared/measured`` is there, the
measured tables specular-red-phenolic and gold-metallic-paint) is fitted with ``openpbr_fit.fit``'s defaults in two
fresh processes that share a compile cache which starts empty, as ``openpbr-fit fit`` does
(``enable_compilation_cache``): cold (every function traced, lowered and compiled, then stored) and warm (every
one loaded from the store).  Each process reports

* the import of ``openpbr_fit`` (JAX, equinox, optimistix and the package), and the fit's wall time;
* the seconds spent tracing (Python to a jaxpr), lowering (to StableHLO) and compiling (XLA), and loading stored
  executables, summed over the threads that did them (``openpbr_fit._aot.phases`` / ``spans``: two threads
  building at once count twice, so these may add up to more than the wall time);
* the rest: the fit's wall time not covered by any build or load;
* the cold run's builds by function (``openpbr_fit._aot.builds``): how many, and their stages' seconds.

Writes DIR/fit_time.md (default experiments/results) and, without ``--no-docs`` or PATHs, the docs section
``fit-time-breakdown`` (docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

SHARED = ROOT.parent / "shared" / "measured"
DEFAULT = [ROOT / "data_synthetic" / "plastic", ROOT / "data_synthetic" / "coated",
           SHARED / "merl" / "specular-red-phenolic" / "samples.npz",
           SHARED / "merl" / "gold-metallic-paint" / "samples.npz"]


def _union(spans) -> float:
    total, end = 0.0, float("-inf")
    for a, b in sorted(spans):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def child(path: str, cache: str) -> Dict[str, float]:
    """One fit in this process (see the module); its measures."""
    t0 = time.perf_counter()
    import openpbr_fit as opf
    from openpbr_fit import _aot

    t_import = time.perf_counter() - t0
    if opf.enable_compilation_cache(cache) is None:
        raise RuntimeError(f"the compile cache {cache} is not usable")
    import warnings

    t1 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = opf.fit(path)
    wall = time.perf_counter() - t1
    stages = {k: sum(b - a for a, b, s in _aot.phases(t1) if s == k) for k in ("trace", "lower", "compile")}
    spans = _aot.spans(t1)
    built: Dict[str, List[float]] = {}
    for _, _, name, seconds in _aot.builds(t1):
        entry = built.setdefault(name, [0, 0.0])
        entry[0] += 1
        entry[1] += seconds
    return dict(import_s=t_import, fit_s=wall, **{f"{k}_s": v for k, v in stages.items()}, builds=built,
                load_s=sum(b - a for a, b, k in spans if k == "load"),
                rest_s=wall - _union([(a, b) for a, b, _ in spans]),
                samples=int(result.metrics["samples"]), structure=result.candidate.label)


def measure(path: Path) -> List[Dict[str, object]]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="fit-time-") as tmp:
        for run in ("cold", "warm"):
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, __file__, "--child", str(path), str(Path(tmp) / "cache")],
                                  capture_output=True, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
            process = time.perf_counter() - t0
            if proc.returncode != 0:
                raise RuntimeError(f"{path}: the {run} fit failed: {proc.stderr[-2000:]}")
            row = json.loads(proc.stdout.strip().splitlines()[-1])
            name = path.parent.name if path.is_file() else path.name
            rows.append(dict(input=name, run=run, process_s=process, **row))
    return rows


def markdown(rows: List[Dict[str, object]], total: float) -> str:
    head = ("| input | samples | chosen | run | process | import | fit | trace | lower | compile | load | rest |\n"
            "|---|---|---|---|---|---|---|---|---|---|---|---|")
    body = [f"| {r['input']} | {r['samples']} | {r['structure']} | {r['run']} | {r['process_s']:.1f} s | "
            f"{r['import_s']:.1f} s | {r['fit_s']:.1f} s | {r['trace_s']:.1f} s | {r['lower_s']:.1f} s | "
            f"{r['compile_s']:.1f} s | {r['load_s']:.1f} s | {r['rest_s']:.1f} s |" for r in rows]
    return (f"Written by `python experiments/fit_time.py` ({total:.0f} s in all, 2 CPU cores). Each input is fitted "
            "with `openpbr_fit.fit`'s defaults in two fresh processes sharing a compile cache that starts empty, as "
            "`openpbr-fit fit` does: cold, then warm. *process*: the whole process; *import*: `import openpbr_fit`; "
            "*fit*: the fit's wall time. *trace*, *lower*, *compile* (XLA) and *load* (stored executables) are "
            "summed over the threads that did them (two building at once count twice); *rest*: the fit's wall "
            "time outside every build and load (the solves, the noise tests, the report).\n\n"
            + head + "\n" + "\n".join(body) + "\n\n" + builds_table(rows))


def builds_table(rows: List[Dict[str, object]]) -> str:
    """The cold runs' builds by function: how many, and their trace + lower + compile seconds."""
    cold = [r for r in rows if r["run"] == "cold"]
    named = ("lm_run", "prediction")
    head = ("The cold runs' builds by function (how many; their trace + lower + compile seconds, summed over the "
            "threads). `lm_run` is the Levenberg–Marquardt solve of one structure (one per structure the search "
            "tries and per sample shape), `prediction` the model's values at given parameters:\n\n"
            "| input | chosen | lm_run | prediction | the others |\n|---|---|---|---|---|")

    def cell(items) -> str:
        n, t = sum(c for c, _ in items), sum(x for _, x in items)
        return f"{n} ({t:.1f} s)" if n else "—"

    body = [f"| {r['input']} | {r['structure']} | "
            + " | ".join(cell([r["builds"][k]] if k in r["builds"] else []) for k in named)
            + f" | {cell([v for k, v in r['builds'].items() if k not in named])} |" for r in cold]
    return head + "\n" + "\n".join(body)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("paths", nargs="*", help="capture folders or tables (default: see the module)")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    ap.add_argument("--no-docs", action="store_true", help="write DIR only, leave the docs alone")
    ap.add_argument("--child", nargs=2, metavar=("PATH", "CACHE"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child(*args.child)))
        return 0
    t0 = time.perf_counter()
    paths = [Path(p) for p in args.paths] or [p for p in DEFAULT if p.exists()]
    rows = []
    for path in paths:
        rows += measure(path)
        for r in rows[-2:]:
            print(f"{r['input']:24s} {r['run']}: process {r['process_s']:.1f} s, fit {r['fit_s']:.1f} s, trace "
                  f"{r['trace_s']:.1f}, lower {r['lower_s']:.1f}, compile {r['compile_s']:.1f}, load "
                  f"{r['load_s']:.1f}, rest {r['rest_s']:.1f}", flush=True)
    text = markdown(rows, time.perf_counter() - t0)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "fit_time.md").write_text(text + "\n", encoding="utf-8")
    if not (args.no_docs or args.paths):
        from _docs import replace_section

        replace_section("fit-time-breakdown", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
