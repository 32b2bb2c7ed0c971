"""BSDF evaluation and Jacobian throughput, and jit compile time, per material structure.

    python experiments/bench_bsdf.py [--n 100000] [--quick] [--out DIR] [--only STRUCTURE ...] [--dtype DTYPE]

For each structure (diffuse-only, plastic, metal, coated, fuzzy, thin-film, full opaque, and the full opaque
model with the height-correlated masking form) and dtype
(float32, float64): samples/s of evaluate_bsdf (jit, N direction pairs), samples/s of the dense
forward-mode Jacobian with respect to every free float/colour parameter of that structure, and the
compile time of each, each structure and dtype in a fresh process (the rates are the fastest of ten timed evaluations and five timed Jacobians after the compiling
run: this machine's speed varies with its other load; the compile time is the first run's time less that).  Writes experiments/results/bench_bsdf.md and the docs section (experiments/_docs.py)
`bsdf-throughput`.  ``--only`` / ``--dtype`` restrict the run to some structures / dtypes (repeatable; e.g.
``--only "full opaque" --dtype float32``): such a partial run writes DIR/bench_bsdf_partial.md and leaves the
README alone, as ``--quick`` does (DIR/bench_bsdf_quick.md).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import openpbr_fit as opf  # noqa: E402
from _docs import replace_section  # noqa: E402

MATERIALS = {
    "diffuse-only": {"specular_weight": 0.0, "base_diffuse_roughness": 0.5},
    "plastic": {"base_color": (0.7, 0.1, 0.1), "specular_roughness": 0.3},
    "metal": {"base_metalness": 1.0, "base_color": (0.9, 0.6, 0.3), "specular_roughness": 0.3,
              "specular_roughness_anisotropy": 0.5},
    "coated": {"base_color": (0.1, 0.5, 0.8), "coat_weight": 1.0, "coat_roughness": 0.1},
    "fuzzy": {"base_color": (0.3, 0.1, 0.5), "fuzz_weight": 0.7, "fuzz_roughness": 0.5},
    "thin-film": {"base_metalness": 1.0, "thin_film_weight": 1.0, "thin_film_thickness": 0.4},
    "full opaque": {"base_metalness": 0.5, "base_color": (0.6, 0.5, 0.4), "specular_roughness_anisotropy": 0.3,
                    "coat_weight": 0.5, "coat_roughness": 0.2, "coat_roughness_anisotropy": 0.2,
                    "fuzz_weight": 0.3, "thin_film_weight": 0.5, "emission_luminance": 1.0},
}
#: The full opaque model again with the other masking form (``masking="height_correlated"``).
MATERIALS["full opaque, height-correlated"] = MATERIALS["full opaque"]
MASKING = {"full opaque, height-correlated": "height_correlated"}


def _directions(n, rng):
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2]) + 1e-3
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _time(fn, *args, repeat=3):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return first - best, best


def bench(name, material, n, dtype):
    rng = np.random.default_rng(0)
    params = opf.Material(material).parameters
    s = opf.structure_of(params).with_masking(MASKING.get(name))
    part = opf.Partition.create(params)
    with jax.enable_x64(dtype == "float64"):
        jdt = jnp.float64 if dtype == "float64" else jnp.float32
        wo = jnp.asarray(_directions(n, rng), jdt)
        wi = jnp.asarray(_directions(n, rng), jdt)
        u0 = part.pack(params, dtype=jdt)
        frozen = {k: (v if isinstance(v, bool) else jnp.asarray(v, jdt)) for k, v in part.frozen.items()}
        part = opf.Partition(part.free, frozen)

        def value(u, wo, wi):
            return opf.evaluate_bsdf(part.unpack(u), wo, wi, s)

        # compiled with the fitter's XLA options (openpbr_fit.compiler_options(): see _aot.COMPILER_OPTIONS)
        ev = jax.jit(value, compiler_options=opf.compiler_options())
        jac = jax.jit(jax.jacfwd(lambda u, a, b: value(u, a, b).ravel()), compiler_options=opf.compiler_options())
        c_ev, t_ev = _time(ev, u0, wo, wi, repeat=10)
        c_j, t_j = _time(jac, u0, wo, wi, repeat=5)
    return dict(structure=name, dtype=dtype, params=part.size, eval_rate=n / t_ev, jac_rate=n / t_j,
                compile_eval=c_ev, compile_jac=c_j)


def _bench_in_subprocess(name, n, dtype):
    """bench() in a fresh Python process: the structures measured earlier in one process slowed the later
    ones (the full opaque model's Jacobian: 0.44 M samples/s as the 7th structure of a process, 0.59 in a
    process of its own, float32, same machine state)."""
    out = subprocess.run([sys.executable, __file__, "--child", name, "--n", str(n), "--dtype", dtype],
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"bench_bsdf child for {name} / {dtype} failed:\n{out.stderr}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--child", choices=list(MATERIALS), help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--quick", action="store_true", help="10^4 samples, float32 only, three structures")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    ap.add_argument("--only", action="append", choices=list(MATERIALS), metavar="STRUCTURE",
                    help="benchmark only this structure (repeatable); implies no README update")
    ap.add_argument("--dtype", action="append", choices=["float32", "float64"],
                    help="only this dtype (repeatable); implies no README update")
    args = ap.parse_args(argv)
    if args.child:  # one measurement, printed as JSON for the parent
        print(json.dumps(bench(args.child, MATERIALS[args.child], args.n, (args.dtype or ["float32"])[0])))
        return 0
    n = 10_000 if args.quick else args.n
    names = ["diffuse-only", "plastic", "metal"] if args.quick else list(MATERIALS)
    dtypes = ["float32"] if args.quick else ["float32", "float64"]
    partial = bool(args.only or args.dtype)
    if args.only:
        names = [m for m in MATERIALS if m in args.only]
    if args.dtype:
        dtypes = [d for d in ("float32", "float64") if d in args.dtype]
    rows = []
    for dtype in dtypes:
        for name in names:
            r = _bench_in_subprocess(name, n, dtype)
            rows.append(r)
            print(f"{name:14s} {dtype}  P={r['params']:2d}  eval {r['eval_rate'] / 1e6:7.2f} M/s  "
                  f"jacobian {r['jac_rate'] / 1e6:6.3f} M/s  compile {r['compile_eval']:.1f} s / "
                  f"{r['compile_jac']:.1f} s", flush=True)
    lines = [f"N = {n} direction pairs, {os.cpu_count()} CPU cores, jax {jax.__version__}, "
             f"{jax.devices()[0].platform}.", "",
             "| structure | dtype | free params | evaluate (M samples/s) | Jacobian (M samples/s) | "
             "compile evaluate (s) | compile Jacobian (s) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['structure']} | {r['dtype']} | {r['params']} | {r['eval_rate'] / 1e6:.2f} | "
                     f"{r['jac_rate'] / 1e6:.3f} | {r['compile_eval']:.1f} | {r['compile_jac']:.1f} |")
    text = "\n".join(lines)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = "bench_bsdf_quick" if args.quick else ("bench_bsdf_partial" if partial else "bench_bsdf")
    (out / (stem + ".md")).write_text(text + "\n")
    if not (args.quick or partial):
        replace_section("bsdf-throughput", text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
