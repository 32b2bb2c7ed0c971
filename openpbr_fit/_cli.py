"""The ``openpbr-fit`` command line: a thin layer over the library."""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import List, Optional

from ._material import Material, MaterialWarning
from ._parameters import format_table


def _cmd_params(args) -> int:
    print(format_table())
    return 0


def _cmd_convert(args) -> int:
    src, dst = Path(args.input), Path(args.output)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MaterialWarning)
        material = Material.load(src)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    material.save(dst, overwrite=args.force)
    print(f"wrote {dst}", file=sys.stderr)
    return 0


def _parse_freeze(items):
    from ._parameters import PARAMETERS

    out = {}
    for item in items or ():
        if "=" not in item:
            raise ValueError(f"--freeze {item!r}: expected NAME=VALUE (a colour as R,G,B)")
        name, text = item.split("=", 1)
        name = name.strip()
        if name not in PARAMETERS:
            raise ValueError(f"--freeze {name}: unknown parameter; see `openpbr-fit params`")
        spec = PARAMETERS[name]
        try:
            if spec.type == "boolean":
                value = {"true": True, "false": False, "1": True, "0": False}[text.strip().lower()]
            elif spec.type == "color3":
                value = tuple(float(c) for c in text.split(","))
            else:
                value = float(text)
        except (KeyError, ValueError):
            raise ValueError(f"--freeze {name}={text}: expected a {spec.type} within {spec.range_text()}") from None
        out[name] = value
    return out


def enable_compilation_cache(folder=None) -> Path:
    """Turn on JAX's persistent compilation cache in a user cache folder (or ``folder``), and keep the
    fitter's own compiled functions in its ``executables`` subfolder (see ``openpbr_fit._aot``: a
    repeated fit then also skips tracing and lowering)."""
    import os

    import jax

    from . import _aot

    if folder is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        folder = os.path.join(base, "openpbr-fit", "jax")
    Path(folder).mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    _aot.enable(Path(folder) / "executables")
    return Path(folder)


def _cmd_fit(args) -> int:
    import time

    from ._fit import fit

    outputs = [Path(args.output)] + ([Path(args.mtlx)] if args.mtlx else [])
    for out in outputs:
        if out.exists() and not args.force:
            raise FileExistsError(f"{out} exists; pass --force to replace it")
    if Path(args.output).suffix.lower() != ".json":
        raise ValueError(f"-o {args.output}: the fitted material is written as .json (use --mtlx for MaterialX)")
    if args.mtlx and Path(args.mtlx).suffix.lower() != ".mtlx":
        raise ValueError(f"--mtlx {args.mtlx}: expected a .mtlx file name")
    if not args.no_cache:
        enable_compilation_cache()
    t0 = time.perf_counter()

    def progress(msg):
        if not args.quiet:
            print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", file=sys.stderr, flush=True)

    result = fit(
        args.folder, solver=args.solver, init=args.init, freeze=_parse_freeze(args.freeze), free=args.free or (),
        structure=args.structure, dtype=args.dtype, max_steps=args.max_steps, multistart=not args.no_multistart,
        max_samples=args.max_samples, weight_floor=args.weight_floor, masking=args.masking, progress=progress,
    )
    result.material.save(args.output, overwrite=args.force)
    if args.mtlx:
        result.material.save(args.mtlx, overwrite=args.force)
    if args.report:
        from ._report import write_report

        write_report(result, args.report)
    if not args.quiet:
        print(repr(result), file=sys.stderr)
        for w in result.warnings:
            print(f"warning: {w}", file=sys.stderr)
        print(f"wrote {', '.join(str(o) for o in outputs)}" + (f" and a report in {args.report}" if args.report else ""),
              file=sys.stderr)
    if not result.converged:
        print("openpbr-fit: the fit did not converge (outputs are complete; see fit.warnings)", file=sys.stderr)
        return 3
    return 0


def _cmd_render(args) -> int:
    from ._render import write_capture

    if bool(args.like) == bool(args.scene):
        raise ValueError("give exactly one of --like FOLDER (copy an existing capture's set-up) or --scene SCENE.json")
    out = write_capture(args.output, args.material, args.like or args.scene, noise=args.noise, seed=args.seed,
                        fmt=args.format, overwrite=args.force, masking=args.masking)
    print(f"wrote capture folder {out}", file=sys.stderr)
    return 0


def _masking_option(p, render: bool = False) -> None:
    from ._bsdf import MASKINGS

    default = ("the form recorded in MATERIAL's fit section, else separable" if render else
               "separable; use the form of the renderer the material is for")
    p.add_argument("--masking", default=None if render else MASKINGS[0], choices=MASKINGS,
                   help=f"Smith masking-shadowing form of the microfacet lobes (default: {default})")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="openpbr-fit",
        description="Fit OpenPBR Surface 1.1 materials to captures and measured BRDF samples.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("params", help="print the OpenPBR parameter table (ranges, defaults, units)")
    p.set_defaults(func=_cmd_params)

    p = sub.add_parser("convert", help="convert a material between .json and .mtlx")
    p.add_argument("input", help="material file (.json or .mtlx)")
    p.add_argument("output", help="output file (.json or .mtlx); not replaced unless --force")
    p.add_argument("--force", action="store_true", help="replace OUTPUT if it exists")
    p.set_defaults(func=_cmd_convert)

    from ._fit import LAYERS, WEIGHT_FLOOR
    from ._parameters import NUMERIC_PARAMETERS
    from ._solvers import SOLVERS

    p = sub.add_parser("fit", help="fit a material to a capture folder (or a MERL .binary / .npz / .csv table)",
                       description="Fit an OpenPBR material to measured data and write it as material JSON.")
    p.add_argument("folder", help="capture folder with capture.json, a MERL .binary file, or a .npz/.csv table")
    p.add_argument("-o", "--output", required=True, help="fitted material JSON (with a 'fit' section)")
    p.add_argument("--mtlx", help="also write the material as MaterialX")
    p.add_argument("--report", metavar="DIR", help="write measured/fitted/error PNGs and cost against time")
    p.add_argument("--solver", default="lm", choices=SOLVERS, help="least-squares solver (default: lm)")
    p.add_argument("--structure", default="auto",
                   help="'auto' (search by BIC) or e.g. 'metal+coat': a base (dielectric|metal) and layers from "
                        + ", ".join(LAYERS))
    p.add_argument("--freeze", action="append", metavar="NAME=VALUE",
                   help="hold a parameter fixed (colours as R,G,B); names: " + ", ".join(NUMERIC_PARAMETERS))
    p.add_argument("--free", action="append", metavar="NAME", help="fit a parameter that is held by default")
    p.add_argument("--init", metavar="MATERIAL", help="start from this material (.json or .mtlx)")
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    p.add_argument("--max-steps", type=int, default=100, help="solver steps per start (default 100)")
    p.add_argument("--max-samples", type=int, help="use at most this many samples (random subset)")
    p.add_argument("--weight-floor", type=float, default=WEIGHT_FLOOR, metavar="SHARE",
                   help="share of each channel's mean added to every value in its residual's weight; larger "
                        f"weighs the dim values less (default {WEIGHT_FLOOR:g})")
    _masking_option(p)
    p.add_argument("--no-multistart", action="store_true", help="a single start instead of a roughness search")
    p.add_argument("--no-cache", action="store_true", help="do not use JAX's persistent compilation cache")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--force", action="store_true", help="replace existing outputs")
    p.set_defaults(func=_cmd_fit)

    p = sub.add_parser("render", help="render a material into a capture folder (synthetic data)",
                       description="Render MATERIAL with the same camera, geometry and lights as an existing capture "
                                   "(--like) or a scene description (--scene: a capture.json whose images have no "
                                   "files yet), and write a complete capture folder with ground_truth.json.")
    p.add_argument("material", help="material file (.json or .mtlx)")
    p.add_argument("--like", metavar="FOLDER", help="capture folder whose set-up to copy")
    p.add_argument("--scene", metavar="SCENE.json", help="capture description to render")
    p.add_argument("-o", "--output", required=True, help="capture folder to write (not replaced unless --force)")
    p.add_argument("--noise", type=float, default=0.0, help="relative Gaussian noise level, e.g. 0.01 (default 0)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--format", default="exr", choices=("exr", "png"), help="exr (float) or png (8-bit sRGB)")
    _masking_option(p, render=True)
    p.add_argument("--force", action="store_true", help="replace OUTPUT if it exists")
    p.set_defaults(func=_cmd_render)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, FileExistsError, FileNotFoundError) as e:
        print(f"openpbr-fit: error: {e}", file=sys.stderr)
        return 2


JOIN_SECONDS = 60.0
""":func:`run` waits this long in all for the threads still running after main (a candidate's XLA compile
takes seconds); a thread still alive then gets the interpreter's ordinary exit, which also wakes idle
thread-pool workers."""


def run() -> None:
    """The ``openpbr-fit`` command: :func:`main`, then exit with its status.

    A layer-round candidate that is still compiling when the fit ends is waited for: its compiled solve is
    stored, so that the next run does not compile it again beside its own refine.  Then the process ends
    without the interpreter's teardown (``os._exit``, after flushing stdout and stderr): every output is
    written and closed by then, and tearing down JAX's client and executables took 0.24-0.33 s of a warm
    fit's ~2 s (measured from main's return to the process's exit)."""
    status = main()
    deadline = time.monotonic() + JOIN_SECONDS
    for thread in threading.enumerate():  # what the interpreter's shutdown would wait for (non-daemon threads)
        if thread is not threading.main_thread() and not thread.daemon:
            thread.join(max(0.0, deadline - time.monotonic()))
    if any(t.is_alive() and not t.daemon for t in threading.enumerate() if t is not threading.main_thread()):
        sys.exit(status)  # a thread that did not end in time (e.g. an idle pool's worker): the ordinary exit
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(int(status or 0))


if __name__ == "__main__":  # pragma: no cover
    run()
