"""The spatially varying texel solve against the obvious alternatives: time to the same map error.

    python experiments/svbrdf_alternatives.py [--quick] [--out DIR] [--no-docs]

The problem is the texel solve of a window of a synthetic capture (``data_synthetic/sv_relief``: a dielectric
with a roughness pattern and a normal-map relief; 64 x 64 texels at rows and columns 32..96, ``--quick`` 32 x 32
at 48..80), as ``openpbr_fit.fit_maps(..., structure="dielectric")`` builds it: its texels
(``_spatial._layout.texels_of``), its partition, structure and starts (``_spatial._candidate.solve_candidate``,
``texel_starts``; float32).  The shared q (``specular_ior``) is held at the truth, 1.5, so that only the texel
solve is compared.  Every method starts each texel from the same point, its photometric-stereo normal and albedo
at roughness 0.3 (the first of ``texel_starts``):

* ``ours``: ``SpatialSolver().inner`` (batched per-texel Levenberg-Marquardt, each texel with its own damping and
  convergence, converged texels compacted out between calls of ``block`` steps); also its ``multistart`` from
  the fit's four starts (labelled: it is the fit's texel solve, but not from the same single start);
* ``optx-lm (vmap)``: ``jax.vmap`` over ``optimistix.least_squares`` with ``optimistix.LevenbergMarquardt(rtol=1e-6,
  atol=1e-8)`` per texel (the residual ``TexelProblem.residual``), the whole vmapped solve jitted, ``max_steps``
  200 (in a development run of the 64 x 64 window the texels needed a median of 21 steps, a 99th percentile of 43,
  and one or two never met the solver's stop test, so the loop ran to its limit).  Under vmap the while loop runs
  until the slowest texel stops: the table gives the texel steps run (texels x loop iterations) and those the
  texels needed (the sum of their own ``num_steps``);
* ``adam``: Adam (written here) on the sum of every texel's cost, on the unconstrained p (kept within the
  unknowns' box, as ours), at a few learning rates, in jitted chunks of steps, up to a step and a time limit.

A texel is *accurate* when its base colour and roughness are within 0.01 of the truth and its normal within 1
degree (``TexelPartition.mapped_values`` of its p against the ground-truth maps).  For each method the table gives
the compile time (ours: its first call less a warm second one; the others: the ``.lower().compile()`` of the
jitted function; "as above": a row that runs an earlier row's executable), the warm wall time to 50, 60, 90, 95
and 99 % of the texels accurate (—: not reached), and the final share, total cost (½‖r‖² over every texel,
float32) and texel steps.  Times to a level are of whole runs stopped after k steps: ours at every block of
steps, optimistix at a grid of k refined by bisection to the first k that reaches the level (a wrapper adds a
traced step budget to the stock solver's termination, so that one executable serves every k; the row's final
figures are of the stock solver, unwrapped), Adam at every chunk (its state carried on).  For the two
Levenberg-Marquardt solvers the share is taken as rising with k: the runs stop once they reach every level at or
below the final share, and a level above it counts as not reached.

Writes DIR/svbrdf_alternatives.md, .csv (one row per method) and _curves.csv (share against time), and the docs
section ``svbrdf-alternatives`` (docs/maps.md) unless ``--quick`` or ``--no-docs``.
"""

from __future__ import annotations

import csv
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import openpbr_fit as opf  # noqa: E402
from openpbr_fit._fit._starts import estimates, started  # noqa: E402
from openpbr_fit._maps import NORMAL_MAP, MaterialMaps  # noqa: E402
from openpbr_fit._spatial._candidate import SpatialKey, TexelStarts, solve_candidate, texel_starts  # noqa: E402
from openpbr_fit._spatial._layout import texels_of  # noqa: E402
from openpbr_fit._spatial._solver import SpatialSolver, Tiles  # noqa: E402
from openpbr_fit._spatial._starts import highlight_normals, photometric_stereo  # noqa: E402
from _docs import arguments, publish  # noqa: E402

SECTION = "svbrdf-alternatives"
CAPTURE = "sv_relief"
STRUCTURE = "dielectric"
LEVELS = (0.50, 0.60, 0.90, 0.95, 0.99)
"""Shares of accurate texels timed (from the single start a fifth to a third of the texels end in another minimum,
so the lower levels are the ones that every method reaches)."""
TOLERANCE = 0.01
"""Base colour (every channel) and roughness."""
NORMAL_TOLERANCE = 1.0
"""Degrees."""
OPTX_RTOL, OPTX_ATOL = 1e-6, 1e-8
OPTX_MAX_STEPS = 200
ADAM_RATES = (0.01, 0.03, 0.1)
ADAM_CHUNK = 25
FULL = dict(origin=32, size=64, adam_steps=3000, adam_seconds=90.0)
QUICK = dict(origin=48, size=32, adam_steps=1500, adam_seconds=15.0)


# ------------------------------------------------------------------------------------------------ the problem

@dataclass
class Setup:
    """The texel problem of the window at the true shared values, and what judges a p."""

    tiles: Tiles
    q: np.ndarray
    starts: List[np.ndarray]
    truth: Dict[str, np.ndarray]
    solver: SpatialSolver = field(default_factory=SpatialSolver)

    @property
    def p0(self) -> np.ndarray:
        return self.starts[0]

    def whole(self):
        """The problem of every texel in one batch (no padding), for the vmapped alternatives."""
        t = self.tiles
        return Tiles(t.texels, t.partition, t.structure, t.texels.count, t.dtype).problem(np.arange(t.texels.count))


def window(samples: opf.Samples, origin: int, size: int) -> opf.Samples:
    """The samples whose pixel lies in rows and columns origin .. origin + size."""
    pixel = np.asarray(samples.pixel)
    r, c = pixel // samples.meta.width, pixel % samples.meta.width
    inside = (r >= origin) & (r < origin + size) & (c >= origin) & (c < origin + size)
    return samples.select(np.flatnonzero(inside))


def setup(origin: int, size: int) -> Setup:
    """The problem as ``fit_maps`` builds it (``solve_candidate`` with no step: its partition, structure and tiles)
    with q at the truth; the starts of ``texel_starts``."""
    samples = window(opf.load_samples(ROOT / "data_synthetic" / CAPTURE), origin, size)
    texels = texels_of(samples, 0.01)
    normals, albedo, _ = photometric_stereo(texels)
    starts = TexelStarts(normals, highlight_normals(texels, normals), albedo)
    key = SpatialKey.parse(STRUCTURE)
    idle = SpatialSolver(max_steps=0, outer_steps=0, restarts=0)
    fit = solve_candidate(key, texels, starts, estimates(samples), idle, True, jnp.float32, "separable")
    gt = MaterialMaps.load(ROOT / "data_synthetic" / CAPTURE / "ground_truth")
    part = fit.partition
    shared = {**fit.values, **{n: gt.material[n] for n in part.shared.free}}
    q = np.asarray(part.shared.pack(shared), dtype=float)
    begin = started(fit.values, part.shared.free)
    truth = {n: gt.maps[n].reshape((-1,) + gt.maps[n].shape[2:])[texels.index] for n in (*part.mapped, NORMAL_MAP)}
    return Setup(fit.parts.single(), q, texel_starts(part, key, starts, begin), truth)


def accurate(s: Setup, p: np.ndarray) -> float:
    """The share of texels within the tolerances (see the module)."""
    values, normals = s.tiles.partition.mapped_values(np.asarray(p, dtype=float))
    ok = np.ones(len(p), dtype=bool)
    for name, x in values.items():
        ok &= np.abs(x - s.truth[name]).reshape(len(p), -1).max(axis=1) <= TOLERANCE
    cos = np.clip(np.sum(normals * s.truth[NORMAL_MAP], axis=1), -1.0, 1.0)
    return float(np.mean(ok & (np.degrees(np.arccos(cos)) <= NORMAL_TOLERANCE)))


def total_cost(s: Setup, p: np.ndarray) -> float:
    return float(np.sum(s.solver.costs(s.tiles, np.asarray(p, dtype=float), s.q)))


# ------------------------------------------------------------------------------------------------ runs

@dataclass
class Run:
    method: str
    compile_s: Optional[float]
    """None: an earlier row's executable."""
    curve: List[Tuple[float, float]]
    """(warm seconds, accurate share) of each point measured."""
    share: float
    cost: float
    steps: str
    wall_s: float
    note: str = ""

    def time_to(self, level: float) -> Optional[float]:
        hits = [t for t, share in self.curve if share >= level]
        return min(hits) if hits else None


def timed(fn: Callable):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - t0, out


def run_ours(s: Setup, multi: bool) -> Run:
    """Ours from the single start (``inner``) or the fit's four (``multistart``), stopped after 1, 2, ... blocks
    of steps until it reaches every level it ends above.  The multistart runs the inner solve's executable (its
    lanes in tiles of the same size): no compile of its own."""
    def call(k: int):
        sv = replace(s.solver, max_steps=k)
        return timed(lambda: sv.multistart(s.tiles, s.starts, s.q) if multi else sv.inner(s.tiles, s.p0, s.q))

    cold, _ = call(s.solver.max_steps)
    wall, (p, _, conv, steps, *_) = call(s.solver.max_steps)
    final = accurate(s, p)
    curve = []
    for k in range(s.solver.block, s.solver.max_steps, s.solver.block):
        if _reached(curve, final):
            break
        t, out = call(k)
        curve.append((t, accurate(s, out[0])))
    label = "ours, 4 starts (multistart)" if multi else "ours (inner)"
    return Run(label, None if multi else cold - wall, curve + [(wall, final)], final, total_cost(s, p),
               f"{steps:,}", wall, note=f"{100 * conv.mean():.1f} % of texels converged")


def _reached(curve: List[Tuple[float, float]], final: float) -> bool:
    """Whether the points reach every level at or below the run's final share (the higher ones are taken as not
    reached: the share is taken as rising with the steps)."""
    return all(any(share >= lv for _, share in curve) for lv in LEVELS if lv <= final)


class Budgeted(optx.AbstractLeastSquaresSolver):
    """The stock solver with a step budget (traced: one executable for every budget) added to its termination."""

    inner: optx.AbstractLeastSquaresSolver
    budget: jax.Array
    rtol: float
    atol: float
    norm: Callable = eqx.field(static=True)

    def init(self, *args):
        return self.inner.init(*args), jnp.array(0)

    def step(self, fn, y, args, options, state, tags):
        y, inner, aux = self.inner.step(fn, y, args, options, state[0], tags)
        return y, (inner, state[1] + 1), aux

    def terminate(self, fn, y, args, options, state, tags):
        stop, result = self.inner.terminate(fn, y, args, options, state[0], tags)
        return stop | (state[1] >= self.budget), result

    def postprocess(self, fn, y, aux, args, options, state, tags, result):
        return self.inner.postprocess(fn, y, aux, args, options, state[0], tags, result)


def _texel_residual(p, args):
    problem, q, t = args
    return problem.residual(p, q, t)


@eqx.filter_jit
def optx_vmapped(problem, p0, q, solver):
    """Every texel's own ``optimistix.least_squares``, vmapped: (p, each texel's steps)."""
    def one(p, t):
        sol = optx.least_squares(_texel_residual, solver, p, (problem, q, t), max_steps=OPTX_MAX_STEPS, throw=False)
        return sol.value, sol.stats["num_steps"]

    return jax.vmap(one)(p0, jnp.arange(p0.shape[0]))


def _compiled(fn, *args):
    t0 = time.perf_counter()
    exe = fn.lower(*args).compile()
    return exe, time.perf_counter() - t0


def run_optx(s: Setup) -> Run:
    """The vmapped stock solve to convergence, and its curve from budgeted runs (see the module)."""
    problem, q = s.whole(), jnp.asarray(s.q, jnp.float32)
    p0 = jnp.asarray(s.p0, jnp.float32)
    lm = optx.LevenbergMarquardt(rtol=OPTX_RTOL, atol=OPTX_ATOL)
    stock, compile_s = _compiled(optx_vmapped, problem, p0, q, lm)
    wall, (p, steps) = timed(lambda: stock(problem, p0, q, lm))
    steps = np.asarray(steps)
    budgeted = lambda k: Budgeted(lm, jnp.asarray(k), lm.rtol, lm.atol, lm.norm)  # noqa: E731
    exe, _ = _compiled(optx_vmapped, problem, p0, q, budgeted(1))
    points: Dict[int, Tuple[float, float]] = {}

    def at(k: int) -> Tuple[float, float]:
        if k not in points:
            t, (pk, _) = timed(lambda: exe(problem, p0, q, budgeted(k)))
            points[k] = (t, accurate(s, pk))
        return points[k]

    final = accurate(s, p)
    _levels_by_bisection(at, int(steps.max()), final)
    run = Run("optx-lm (vmap)", compile_s, [points[k] for k in sorted(points)] + [(wall, final)], final,
              total_cost(s, p), f"{steps.max() * len(steps):,} run / {steps.sum():,} needed", wall)
    run.note = (f"{steps.max()} loop iterations; each texel's own steps: median {np.median(steps):.0f}, 99th "
                f"percentile {np.percentile(steps, 99):.0f}, {int(np.sum(steps >= OPTX_MAX_STEPS))} of {len(steps)} "
                f"texels ran to max_steps ({OPTX_MAX_STEPS}) without stopping")
    return run


def _levels_by_bisection(at: Callable[[int], Tuple[float, float]], top: int, final: float) -> None:
    """Evaluates ``at`` on a grid of k (1, ×√2, ..., ``top``) until it reaches every level at or below ``final``,
    then bisects to the first k that reaches each (the share taken as rising with k)."""
    grid = sorted({min(top, int(round(2 ** (i / 2)))) for i in range(0, 2 * int(np.log2(max(top, 1))) + 3)})
    seen = []
    for k in grid:
        if _reached([at(j) for j in seen], final):
            break
        at(k)
        seen.append(k)
    for level in LEVELS:
        hi = next((k for k in seen if at(k)[1] >= level), None)
        if hi is None:
            continue
        lo = max([k for k in seen if k < hi], default=0)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            lo, hi = (lo, mid) if at(mid)[1] >= level else (mid, hi)


@eqx.filter_jit
def adam_steps(problem, q, state, n, lr, lo, hi):
    """``n`` Adam steps (β 0.9, 0.999) on Σ_t ½‖r_t‖², p kept within [lo, hi]; state (p, m, v, i)."""
    rows = jnp.arange(state[0].shape[0])
    loss = lambda p: 0.5 * jnp.sum(jax.vmap(lambda x, t: problem.residual(x, q, t))(p, rows) ** 2)  # noqa: E731

    def step(_, st):
        p, m, v, i = st
        g = jax.grad(loss)(p)
        i, m, v = i + 1, 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
        m_hat, v_hat = m / (1 - 0.9 ** i), v / (1 - 0.999 ** i)
        return jnp.clip(p - lr * m_hat / (jnp.sqrt(v_hat) + 1e-8), lo, hi), m, v, i

    return jax.lax.fori_loop(0, n, step, state)


def run_adam(s: Setup, rate: float, max_steps: int, seconds: float, compiled=None) -> Tuple[Run, tuple]:
    """Adam at one learning rate, chunks of ``ADAM_CHUNK`` steps until ``max_steps`` or ``seconds`` of steps;
    ``compiled``: (the executable, its compile time) of an earlier rate (the rate is traced)."""
    problem, q = s.whole(), jnp.asarray(s.q, jnp.float32)
    p = jnp.asarray(s.p0, jnp.float32)
    state = (p, jnp.zeros_like(p), jnp.zeros_like(p), jnp.asarray(0.0, jnp.float32))
    lo, hi = s.tiles.p_lo, s.tiles.p_hi
    n, lr = jnp.asarray(ADAM_CHUNK), jnp.asarray(rate, jnp.float32)
    first = compiled is None
    if first:
        compiled = _compiled(adam_steps, problem, q, state, n, lr, lo, hi)
    exe, compile_s = compiled[0], (compiled[1] if first else None)
    elapsed, done, curve = 0.0, 0, []
    while done < max_steps and elapsed < seconds:
        t, state = timed(lambda: exe(problem, q, state, n, lr, lo, hi))
        elapsed, done = elapsed + t, done + ADAM_CHUNK
        curve.append((elapsed, accurate(s, state[0])))
    p = np.asarray(state[0])
    run = Run(f"adam, lr {rate:g}", compile_s, curve, curve[-1][1], total_cost(s, p), f"{done * len(p):,}",
              elapsed, note=f"{done} steps")
    return run, compiled


# ------------------------------------------------------------------------------------------------ output

def _seconds(x: Optional[float]) -> str:
    return "—" if x is None else f"{x:.2f} s"


def table(runs: List[Run], texels: int, label: str) -> str:
    head = ["method", "compile", *[f"time to {100 * lv:g} %" for lv in LEVELS], "final share", "final cost",
            "texel steps", "wall"]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in runs:
        compiled = "(as above)" if r.compile_s is None else f"{r.compile_s:.1f} s"
        cells = [r.method, compiled, *[_seconds(r.time_to(lv)) for lv in LEVELS],
                 f"{100 * r.share:.1f} %", f"{r.cost:.3g}", r.steps, f"{r.wall_s:.2f} s"]
        out.append("| " + " | ".join(cells) + " |")
    notes = "\n".join(f"- {r.method}: {r.note}" for r in runs if r.note)
    return (f"{label}: {texels} texels, `{STRUCTURE}`, `specular_ior` held at the truth; every method from "
            "each texel's photometric-stereo start at roughness 0.3, but the multistart (the fit's four starts)."
            "\n\n" + "\n".join(out) + "\n\nWarm times (compile excluded; float32, this machine's CPU) to the "
            "share of texels whose base colour and roughness are within 0.01 of the truth and normal within 1° "
            "(—: not reached); texel steps: texels × the steps each ran (optimistix: run by the vmapped loop / "
            "needed by each texel's own solve); wall: the whole run (ours: until every texel converged or ran "
            "its `max_steps`, 60; optimistix: until every texel stopped; Adam: its step or time limit).  Written "
            f"by `experiments/svbrdf_alternatives.py`.\n\n{notes}")


def write(runs: List[Run], out: Path, text: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "svbrdf_alternatives.md").write_text(text + "\n")
    with open(out / "svbrdf_alternatives.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "compile_s", *[f"time_to_{int(100 * lv)}_s" for lv in LEVELS], "final_share",
                    "final_cost", "texel_steps", "wall_s", "note"])
        for r in runs:
            reach = [("" if r.time_to(lv) is None else f"{r.time_to(lv):.4f}") for lv in LEVELS]
            w.writerow([r.method, "" if r.compile_s is None else f"{r.compile_s:.3f}", *reach,
                        f"{r.share:.4f}", f"{r.cost:.6g}", r.steps, f"{r.wall_s:.3f}", r.note])
    with open(out / "svbrdf_alternatives_curves.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["method", "seconds", "accurate_share"])
        for r in runs:
            w.writerows([r.method, f"{t:.4f}", f"{share:.4f}"] for t, share in r.curve)


def main(argv=None) -> int:
    args = arguments(__doc__).parse_args(argv)
    cfg = QUICK if args.quick else FULL
    s = setup(cfg["origin"], cfg["size"])
    say = lambda r: print(f"{r.method}: share {r.share:.3f}, cost {r.cost:.3g}, wall {r.wall_s:.2f} s, "  # noqa: E731
                          f"compile {r.compile_s} s; {r.note}", file=sys.stderr, flush=True)
    runs = []
    for multi in (False, True):
        runs.append(run_ours(s, multi))
        say(runs[-1])
    runs.append(run_optx(s))
    say(runs[-1])
    compiled = None
    for rate in ADAM_RATES:
        run, compiled = run_adam(s, rate, cfg["adam_steps"], cfg["adam_seconds"], compiled)
        runs.append(run)
        say(run)
    size, at = cfg["size"], cfg["origin"]
    text = table(runs, s.tiles.texels.count, f"`{CAPTURE}`, the {size} × {size} window at rows and columns "
                 f"{at}..{at + size}")
    write(runs, Path(args.out), text)
    publish(SECTION, text, docs=not (args.quick or args.no_docs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
