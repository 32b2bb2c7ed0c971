"""A tile's device memory per texel: XLA's memory analysis of the spatially varying kernels.

    python experiments/tile_memory.py

Compiles the texel steps and the bordered terms (:mod:`openpbr_fit._spatial._problem`) for tiles of 128 and 512
texels of a 24 x 24 window of ``sv_relief`` (16 images, one light each), as a dielectric and with a coat, and prints
their arguments and temporaries per texel and per (slot x unknown).  ``TILE_BYTES`` in
``openpbr_fit/_spatial/_bands.py`` (the memory budget's tile size) rests on these numbers.
"""

from __future__ import annotations

import importlib
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))


def main() -> int:
    from test_maps_fit import window

    from openpbr_fit._fit._starts import estimates
    from openpbr_fit._spatial import _problem
    from openpbr_fit._spatial._candidate import SpatialKey, TexelStarts, solve_candidate
    from openpbr_fit._spatial._layout import texels_of
    from openpbr_fit._spatial._solver import SpatialSolver, Tiles

    starts = importlib.import_module("openpbr_fit._spatial._starts")
    samples = window("sv_relief", 48, 48)
    texels = texels_of(samples, 0.01)
    normals, albedo, _ = starts.photometric_stereo(texels)
    begin = TexelStarts(normals, starts.highlight_normals(texels, normals), albedo)
    idle = SpatialSolver(max_steps=0, outer_steps=0, restarts=0)
    print("| structure | tile | kernel | unknowns | MB | KB per texel | B per slot and unknown |")
    print("|---|---|---|---|---|---|---|")
    for label in ("dielectric", "dielectric+coat"):
        fit = solve_candidate(SpatialKey.parse(label), texels, begin, estimates(samples), idle, True, jnp.float32,
                              "separable")
        unknowns = fit.partition.p_size + fit.partition.q_size
        for size in (128, 512):
            tiles = Tiles(texels, fit.partition, fit.structure, size, jnp.float32)
            problem = tiles.problem(np.arange(size))
            p, q = tiles.padded(fit.solution.p[:size]), jnp.asarray(fit.solution.q, jnp.float32)
            kernels = (("texel steps", _problem.texel_steps_of,
                        (problem, p, q, jnp.full(size, 1e-3), jnp.zeros(size, bool), jnp.asarray(4), 1e-6)),
                       ("bordered terms", _problem.bordered_terms_of, (problem, p, q)))
            for name, fn, args in kernels:
                dynamic, static = eqx.partition(args, eqx.is_array)
                m = jax.jit(lambda d: fn(*eqx.combine(d, static))).lower(dynamic).compile().memory_analysis()
                total = m.temp_size_in_bytes + m.argument_size_in_bytes
                per_texel = total / size
                print(f"| {label} | {size} | {name} | {unknowns} | {total / 2 ** 20:.1f} | {per_texel / 1024:.1f} | "
                      f"{per_texel / (texels.slots * (unknowns + 1)):.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
