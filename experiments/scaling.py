"""Scaling: fit time and peak memory against the number of samples and the number of free parameters.

    python experiments/scaling.py [--quick] [--out DIR] [--no-million-fit] [--no-readme]

Samples are BRDF tables (``wi, wo, value`` with value = f·|cos θi| from :func:`openpbr_fit.evaluate_bsdf`
in float64, with 1 % relative noise) written as .npz and read back with :func:`openpbr_fit.load_samples`; half of the
pairs lie near the mirror direction so that the highlight is sampled.  Every configuration runs in a
fresh subprocess (so that compile caches and peak memory are its own), which

1. fits the true structure with ``opf.fit(samples, structure=..., multistart=False)`` (float32, default
   solver ``lm``), then again (three times up to 20000 samples, the fastest counts): the first call
   includes compilation, the later ones reuse the compiled programs; compile time = first wall time -
   later wall time; per-iteration time = a later call's solve time on all samples / its iterations
   (for more than ``SearchConfig.samples`` samples the fitter first
   solves on a 6000-sample subset, then refines on all samples: the per-iteration time is the
   refinement's);
2. times one LM iteration directly: the normal equations (residual, forward-mode Jacobian, JᵀJ and
   Jᵀr: what the LM evaluates once per step) on all samples, summed over chunks as the fitter's refine
   does, first call and best of later calls, and the residual alone (the BSDF forward cost);
3. reports its peak resident memory (``resource.getrusage(RUSAGE_SELF).ru_maxrss``) after loading the
   data, after the fit, and after the iteration timing.

Sweeps: samples 10³, 10⁴, 10⁵, 10⁶ for a dielectric (plastic-like) material; free parameters for
structures from ``dielectric`` to ``dielectric+anisotropic+coat+fuzz+thin_film`` at 5000 samples (one
solve stage).  ``--no-million-fit`` skips the fit above ``FIT_LIMIT`` samples (only the iteration
timing runs there; the fit time is then estimated as the iterations of the 10⁵ refinement times the
measured iteration).  The fitter's refine sums its normal equations over chunks of
``SearchConfig.samples`` samples, each evaluated by the search's compiled solve; the iteration timing
does the same (so its first call compiles that solve for the chunk shape).

Writes DIR/scaling.md, DIR/scaling.csv, DIR/scaling.png and the docs section (experiments/_docs.py) ``scaling`` (not with
--quick).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

ROOT = Path(__file__).resolve().parents[1]

NAME = "scaling"
SECTION = "scaling"
SAMPLE_SWEEP = (1000, 10_000, 100_000, 1_000_000)
PARAM_SAMPLES = 5000
STRUCTURES = ("dielectric", "metal", "dielectric+coat", "dielectric+coat+fuzz", "metal+coat+thin_film",
              "dielectric+anisotropic+coat+fuzz+thin_film")
QUICK_SAMPLES = (1000, 30_000)
QUICK_PARAM_SAMPLES = 1000
QUICK_FIT_LIMIT = 6000  # --quick: the 30000-sample row only times one LM iteration
QUICK_STRUCTURES = ("dielectric", "dielectric+coat")
NOISE = 0.01
"""Relative (multiplicative Gaussian) noise of the table values: with noise-free data the fitter would stop
after its 6000-sample search (a fit below ``SearchConfig.significance`` is not refined on all samples), and the
samples sweep would not measure the fit on all samples."""
FIT_LIMIT = 200_000  # with --no-million-fit, above this many samples the fit is skipped
CHILD_TIMEOUT = 1800

LAYER_VALUES = {
    "coat": {"coat_weight": 0.7, "coat_roughness": 0.12, "coat_ior": 1.5},
    "fuzz": {"fuzz_weight": 0.5, "fuzz_roughness": 0.4, "fuzz_color": (0.85, 0.8, 0.9)},
    "thin_film": {"thin_film_weight": 0.8, "thin_film_thickness": 0.45, "thin_film_ior": 1.6},
    "anisotropic": {"specular_roughness_anisotropy": 0.5},
}


def truth_for(structure: str) -> Dict[str, Any]:
    base, *layers = structure.split("+")
    if base == "metal":
        p: Dict[str, Any] = {"base_metalness": 1.0, "base_color": (0.92, 0.7, 0.4),
                             "specular_color": (1.0, 0.95, 0.9), "specular_roughness": 0.3}
    else:
        p = {"base_color": (0.55, 0.2, 0.1), "base_diffuse_roughness": 0.25, "specular_roughness": 0.35,
             "specular_ior": 1.5}
    for layer in layers:
        p.update(LAYER_VALUES[layer])
    return p


def _rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: kilobytes


# ------------------------------------------------------------------------------------------ child

def _directions(rng, n):
    import numpy as np

    z = rng.uniform(0.05, 1.0, n)
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    s = np.sqrt(1.0 - z * z)
    return np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=-1)


def make_table(path: Path, structure: str, n: int, seed: int = 0) -> None:
    """n (wo, wi) pairs, half near the mirror direction, and their f·|cos θi| (float64) with NOISE."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    import openpbr_fit as opf

    rng = np.random.default_rng(seed)
    wo = _directions(rng, n)
    wi = _directions(rng, n)
    half = n // 2
    mirror = wo[:half] * np.array([-1.0, -1.0, 1.0]) + rng.normal(0.0, 0.25, (half, 3))
    mirror[:, 2] = np.abs(mirror[:, 2]) + 0.02
    wi[:half] = mirror / np.linalg.norm(mirror, axis=-1, keepdims=True)
    params = opf.Material(truth_for(structure)).parameters
    with jax.enable_x64(True):
        values = {k: (v if isinstance(v, bool) else jnp.asarray(v, jnp.float64)) for k, v in params.items()}
        s = opf.structure_of(params)
        fn = jax.jit(lambda a, b: opf.evaluate_bsdf(values, a, b, s))
        chunk = 1 << 17
        value = np.concatenate([np.asarray(fn(wo[i:i + chunk], wi[i:i + chunk])) for i in range(0, n, chunk)])
    value = value * (1.0 + NOISE * rng.standard_normal(value.shape))
    opf.write_table(path, wo, wi, value)


def child(cfg: Dict[str, Any]) -> Dict[str, Any]:
    import numpy as np

    t_start = time.perf_counter()
    import jax

    import openpbr_fit as opf
    from openpbr_fit import fitting
    from openpbr_fit._parameters import PARAMETERS

    SEARCH_SAMPLES = fitting.SearchConfig().samples

    n, structure = int(cfg["n"]), cfg["structure"]
    out: Dict[str, Any] = {"n": n, "structure": structure, "rss_import_mb": _rss_mb()}
    with tempfile.TemporaryDirectory(prefix="openpbr-scaling-") as tmp:
        path = Path(tmp) / "samples.npz"
        make_table(path, structure, n)
        samples = opf.load_samples(path)
    out["samples"] = len(samples)
    out["rss_data_mb"] = _rss_mb()
    truth = opf.Material(truth_for(structure)).parameters

    if cfg["fit"]:
        cold = opf.fit(samples, structure=structure, multistart=False)
        out["rss_fit_mb"] = _rss_mb()
        # warm calls: the same iterations each time; the fastest is the least disturbed by other processes
        warms = [opf.fit(samples, structure=structure, multistart=False) for _ in range(3 if n <= 20_000 else 1)]
        warm = min(warms, key=lambda r: r.candidate.seconds)
        cand = warm.candidate
        out.update(
            fit_cold_s=cold.wall_time, fit_warm_s=min(r.wall_time for r in warms),
            compile_s=max(cold.wall_time - min(r.wall_time for r in warms), 0.0),
            fit_reported_compile_s=cold.compile_time, iterations=int(cand.iterations),
            solve_s=float(cand.seconds), per_iteration_s=float(cand.seconds) / max(int(cand.iterations), 1),
            search_iterations=int(next((c.iterations for c in warm.candidates), cand.iterations)),
            converged=bool(warm.converged), rel_rmse=float(warm.metrics["relative_rmse"]),
            free_parameters=sum(PARAMETERS[k].channels for k in warm.free), chosen=warm.candidate.label,
            max_param_error=max(float(np.max(np.abs(np.asarray(warm.parameters[k], float)
                                                    - np.asarray(truth[k], float)))) for k in warm.free
                                if k not in warm.undetermined),
        )

    if cfg["step"]:
        # one LM iteration on all samples at the fitter's start values, in float32
        setup = fitting.build_problem(samples, structure)
        part, structure_ = setup.problem.partition, setup.problem.structure
        # as the fitter's refine does: every sample in chunks of the search's size, each chunk's normal
        # equations from the search's compiled solve (one step: an evaluation), summed on the host
        chunks = fitting.Chunks.of(setup.problem, SEARCH_SAMPLES)
        problems = chunks.problems(part, structure_)
        u = setup.u0

        def step(_, y):
            return fitting.normal_equations(problems, y)

        def forward(_, y):
            return chunks.predict(structure_, part.unpack(y))

        out["chunks"] = len(problems)

        def timed(fn, reps):
            ts = []
            for _ in range(reps):
                t = time.perf_counter()
                jax.block_until_ready(fn(None, u))
                ts.append(time.perf_counter() - t)
            return ts

        reps = 2 if n >= 500_000 else 3
        ts = timed(step, reps + 1)
        out.update(step_first_s=ts[0], step_s=min(ts[1:]), step_compile_s=max(ts[0] - min(ts[1:]), 0.0),
                   step_free_parameters=part.size)
        out["rss_step_mb"] = _rss_mb()
        fs = timed(forward, reps + 1)
        out.update(forward_s=min(fs[1:]))
        out.setdefault("free_parameters", part.size)
    out["child_wall_s"] = time.perf_counter() - t_start
    return out


def run_child(cfg: Dict[str, Any]) -> Dict[str, Any]:
    env = dict(os.environ)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--child", json.dumps(cfg)],
                              capture_output=True, text=True, env=env, timeout=CHILD_TIMEOUT)
    except subprocess.TimeoutExpired:
        return dict(cfg, error=f"timed out after {CHILD_TIMEOUT} s", process_s=time.perf_counter() - t0)
    wall = time.perf_counter() - t0
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout)[-600:].strip().replace("\n", " | ")
        why = "killed (out of memory?)" if proc.returncode in (-9, 137) else f"exit {proc.returncode}"
        return dict(cfg, error=f"{why}: {tail}", process_s=wall)
    res = json.loads(lines[-1][len("RESULT "):])
    res["process_s"] = wall
    return dict(cfg, **res)


# ------------------------------------------------------------------------------------------ parent

COLUMNS = ["sweep", "structure", "samples", "free_parameters", "fit_cold_s", "fit_warm_s", "compile_s",
           "fit_reported_compile_s", "iterations", "search_iterations", "solve_s", "per_iteration_s", "converged",
           "rel_rmse", "max_param_error", "step_s", "step_compile_s", "forward_s", "rss_import_mb", "rss_data_mb",
           "rss_fit_mb", "rss_step_mb", "chunks", "process_s", "error"]


def fmt(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return str(x)
    return f"{x:.{digits}g}"


def _plot(path: Path, samples_rows, param_rows) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    ax = axes[0]
    for key, label in (("step_s", "one LM iteration (J, JᵀJ)"), ("forward_s", "residual only"),
                       ("per_iteration_s", "per iteration in the fit"), ("fit_cold_s", "fit, cold"),
                       ("fit_warm_s", "fit, warm"), ("compile_s", "compile")):
        pts = [(r["samples"], r[key]) for r in samples_rows if r.get(key)]
        if pts:
            ax.loglog(*zip(*pts), marker="o", label=label)
    ax.set_xlabel("samples")
    ax.set_ylabel("seconds")
    ax.set_title("time against samples (dielectric)", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[1]
    for key, label in (("rss_fit_mb", "fit"), ("rss_step_mb", "after one LM iteration"), ("rss_data_mb", "data")):
        pts = [(r["samples"], r[key]) for r in samples_rows if r.get(key)]
        if pts:
            ax.loglog(*zip(*pts), marker="o", label=label)
    ax.set_xlabel("samples")
    ax.set_ylabel("peak RSS (MB)")
    ax.set_title("peak memory against samples", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[2]
    for key, label in (("per_iteration_s", "per iteration"), ("compile_s", "compile"), ("fit_warm_s", "fit, warm"),
                       ("step_s", "one LM iteration (direct)")):
        pts = sorted((r["free_parameters"], r[key]) for r in param_rows if r.get(key) and r.get("free_parameters"))
        if pts:
            ax.semilogy(*zip(*pts), marker="o", label=label)
    ax.set_xlabel("free parameters")
    ax.set_ylabel("seconds")
    ax.set_title(f"time against free parameters ({param_rows[0]['samples'] if param_rows else '?'} samples)",
                 fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1000 samples (fit) and 30000 (one iteration only), "
                    "two structures")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    ap.add_argument("--no-million-fit", action="store_true", help="skip the fit above 200000 samples (time one "
                    "iteration only)")
    ap.add_argument("--no-readme", action="store_true", help="write DIR only, leave README.md alone")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        res = child(json.loads(args.child))
        print("RESULT " + json.dumps(res), flush=True)
        return 0
    t_all = time.perf_counter()
    sizes = QUICK_SAMPLES if args.quick else SAMPLE_SWEEP
    n_param = QUICK_PARAM_SAMPLES if args.quick else PARAM_SAMPLES
    structures = QUICK_STRUCTURES if args.quick else STRUCTURES
    limit = QUICK_FIT_LIMIT if args.quick else (FIT_LIMIT if args.no_million_fit else float("inf"))
    jobs: List[Dict[str, Any]] = []
    for n in sizes:
        jobs.append({"sweep": "samples", "n": n, "structure": "dielectric", "fit": n <= limit, "step": True})
    for st in structures:
        if st == "dielectric" and n_param in sizes:
            continue  # the samples sweep has this one
        jobs.append({"sweep": "parameters", "n": n_param, "structure": st, "fit": True, "step": False})
    rows = []
    for job in jobs:
        r = run_child(job)
        rows.append(r)
        print(f"{r['sweep']:10s} {r['structure']:44s} n={r['n']:<8d} free {fmt(r.get('free_parameters'))}  "
              f"fit cold {fmt(r.get('fit_cold_s'))} s warm {fmt(r.get('fit_warm_s'))} s  it {fmt(r.get('iterations'))}"
              f"  per-it {fmt(r.get('per_iteration_s'))} s  step {fmt(r.get('step_s'))} s  "
              f"rss {fmt(r.get('rss_fit_mb') or r.get('rss_step_mb'))} MB  {r.get('error', '')}", flush=True)
    samples_rows = [r for r in rows if r["sweep"] == "samples"]
    param_rows = [dict(r) for r in rows if r["sweep"] == "parameters"]
    shared = next((r for r in samples_rows if r["n"] == n_param), None)
    if shared is not None:
        param_rows.insert(0, dict(shared, sweep="parameters"))
    for r in rows:
        r.setdefault("samples", r["n"])
    total = time.perf_counter() - t_all
    write_outputs(Path(args.out), samples_rows, param_rows, args, total, readme=not args.quick and not args.no_readme)
    return 0


def write_outputs(out: Path, samples_rows, param_rows, args, total, readme: bool) -> None:
    from openpbr_fit.fitting import SearchConfig  # here, after the children: the parent's memory is not measured

    SEARCH_SAMPLES = SearchConfig().samples

    out.mkdir(parents=True, exist_ok=True)
    suffix = "_quick" if args.quick else ""
    with open(out / f"{NAME}{suffix}.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS)
        for r in samples_rows + param_rows:
            w.writerow(["" if r.get(c) is None else (f"{r[c]:.6g}" if isinstance(r[c], float) else r[c])
                        for c in COLUMNS])
    _plot(out / f"{NAME}{suffix}.png", samples_rows, param_rows)

    lines = [f"Written by `python experiments/scaling.py` ({os.cpu_count()} CPU cores, float32, solver lm, "
             f"{total:.0f} s in all). Each row is a fresh process; BRDF tables of the true structure with "
             f"{NOISE:.0%} relative noise (so the relative RMSE of a good fit is about {NOISE:g}); "
             f"`opf.fit(samples, structure=..., multistart=False)` called once cold and again warm (compile = "
             f"cold − warm wall time; warm: the fastest of 3 calls up to 20000 samples); one LM iteration = "
             f"the normal equations on all samples (residual, forward-mode Jacobian, JᵀJ, Jᵀr), summed over "
             f"chunks of {SEARCH_SAMPLES} samples as in the fitter's refine; peak memory = the process's "
             f"`ru_maxrss`. Plot: "
             f"`experiments/results/{NAME}.png`.\n",
             "Against the number of samples (dielectric):\n",
             "| samples | free | fit cold s | fit warm s | compile s | iterations (search + all) | s / iteration "
             "in the fit | one LM iteration s | residual s | µs / sample / iteration | rel RMSE | peak RSS MB (fit / "
             "iteration) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in samples_rows:
        if r.get("error"):
            lines.append(f"| {r['n']} | | failed: {r['error'][:120]} | | | | | | | | | |")
            continue
        its = "-" if r.get("iterations") is None else (
            f"{r['search_iterations']} + {r['iterations']}" if r["samples"] > 6000 else f"{r['iterations']}")
        per_sample = r["step_s"] / r["samples"] * 1e6 if r.get("step_s") else None
        lines.append(f"| {r['samples']} | {fmt(r.get('free_parameters'))} | {fmt(r.get('fit_cold_s'))} | "
                     f"{fmt(r.get('fit_warm_s'))} | {fmt(r.get('compile_s'))} | {its} | "
                     f"{fmt(r.get('per_iteration_s'))} | {fmt(r.get('step_s'))} | {fmt(r.get('forward_s'))} | "
                     f"{fmt(per_sample)} | {fmt(r.get('rel_rmse'), 2)} | {fmt(r.get('rss_fit_mb'), 4)} / "
                     f"{fmt(r.get('rss_step_mb'), 4)} |")
    lines += ["", f"Against the number of free parameters ({param_rows[0]['samples'] if param_rows else '-'} samples, "
                  "one solve stage):\n",
              "| structure | free | fit cold s | fit warm s | compile s | iterations | s / iteration | converged | "
              "rel RMSE | max param err | peak RSS MB |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in sorted(param_rows, key=lambda r: (r.get("free_parameters") or 0)):
        if r.get("error"):
            lines.append(f"| {r['structure']} | | failed: {r['error'][:120]} | | | | | | | | |")
            continue
        lines.append(f"| {r['structure']} | {fmt(r.get('free_parameters'))} | {fmt(r.get('fit_cold_s'))} | "
                     f"{fmt(r.get('fit_warm_s'))} | {fmt(r.get('compile_s'))} | {fmt(r.get('iterations'))} | "
                     f"{fmt(r.get('per_iteration_s'))} | {fmt(r.get('converged'))} | {fmt(r.get('rel_rmse'), 2)} | "
                     f"{fmt(r.get('max_param_error'), 2)} | {fmt(r.get('rss_fit_mb'), 4)} |")
    notes = []
    ok = [r for r in samples_rows if r.get("step_s") and not r.get("error")]
    if len(ok) >= 2:
        a, b = ok[0], ok[-1]
        growth = (b["step_s"] / a["step_s"]) / (b["samples"] / a["samples"])
        notes.append(f"One LM iteration from {a['samples']} to {b['samples']} samples: {a['step_s']:.3g} s → "
                     f"{b['step_s']:.3g} s, {growth:.2g}× what linear growth predicts (below 1: fixed costs dominate "
                     f"the small sizes). Peak memory {fmt(a.get('rss_step_mb'), 4)} → "
                     f"{fmt(b.get('rss_step_mb'), 4)} MB.")
    worse = [r for r in samples_rows + param_rows if r.get("rel_rmse") is not None and r["rel_rmse"] > 1.5 * NOISE]
    if worse:
        notes.append("Above the noise level (a local minimum from the single start, multistart=False): "
                     + ", ".join(f"{r['structure']} at {r['samples']} samples (relative RMSE {r['rel_rmse']:.2g})"
                                 for r in worse) + "; their iteration counts are those of that descent.")
    chunked = [r for r in samples_rows if (r.get("chunks") or 1) > 1]
    notes.append(f"Above {SEARCH_SAMPLES} samples the refine's normal equations are summed over chunks of "
                 f"{SEARCH_SAMPLES} samples, each evaluated by the search's compiled solve ("
                 + (", ".join(f"{r['samples']} samples: {r['chunks']} chunks" for r in chunked) or "no row here")
                 + "), so the forward-mode Jacobian's working memory is that of one chunk, and no capture size "
                   "compiles anything the search has not.")
    big = [r for r in samples_rows if not r.get("fit")]
    ref = next((r for r in reversed(samples_rows) if r.get("iterations") and r["samples"] > 6000), None)
    for r in big:
        if r.get("error"):
            notes.append(f"{r['n']} samples: {r['error'][:200]}.")
        elif r.get("step_s"):
            msg = (f"{r['samples']} samples: the fit was not run (skipped); one LM iteration took "
                   f"{r['step_s']:.3g} s and {fmt(r.get('rss_step_mb'), 4)} MB peak")
            if ref is not None:
                msg += (f", so the refinement on all samples ({ref['iterations']} iterations at {ref['samples']}) "
                        f"would take about {ref['iterations'] * r['step_s']:.0f} s after the 6000-sample search")
            notes.append(msg + ".")
    text = "\n".join(lines + [""] + ["* " + n for n in notes])
    (out / f"{NAME}{suffix}.md").write_text(text + "\n", encoding="utf-8")
    print(text)
    if readme:
        sys.path.insert(0, str(ROOT / "experiments"))
        from _docs import replace_section

        replace_section(SECTION, text)


if __name__ == "__main__":
    sys.exit(main())
