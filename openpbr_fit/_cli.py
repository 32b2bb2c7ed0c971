"""The ``openpbr-fit`` command line: a thin layer over the library."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import List, Optional

from ._cache import CacheWarning, cache_disabled_by_environment, enable_compilation_cache
from ._capture import CaptureWarning
from ._material import Material, MaterialWarning
from ._outputs import Outputs, fill_text
from ._parameters import format_table


def _cmd_params(args) -> int:
    print(format_table())
    return 0


def _cmd_convert(args) -> int:
    src, dst = Path(args.input), Path(args.output)
    Material().to_text(dst)  # (an output name that is neither .json nor .mtlx fails first)
    with Outputs(force=args.force, inputs=(src,)) as out:
        staged = out.file(dst, "")
        material = Material.load(src)
        fill_text(staged, material.to_text(dst))
        _check_interrupted()
        out.commit()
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


def _parse_smooth(items):
    """``--smooth TAU`` (every map) or ``--smooth NAME=TAU`` (repeated): see :class:`openpbr_fit._spatial.Smoothing`."""
    if not items:
        return None
    out = {}
    for item in items:
        name, _, text = item.rpartition("=")
        try:
            tau = float(text)
        except ValueError:
            raise ValueError(f"--smooth {item!r}: expected TAU or NAME=TAU (an expected neighbour difference > 0)"
                             ) from None
        if not name:
            if len(items) > 1:
                raise ValueError(f"--smooth {item!r}: one TAU for every map, or NAME=TAU entries, not both")
            return tau
        out[name.strip()] = tau
    return out


def _cmd_fit(args) -> int:
    import time

    from ._capture import input_files
    from ._fit import FitConfig, fit
    from ._report import is_report_folder, write_report

    if args.maps:
        return _cmd_fit_maps(args)
    given = [flag for flag, name in (("--fit-normals/--keep-normals", "fit_normals"), ("--smooth", "smooth"),
                                     ("--memory-budget", "memory_budget"), ("--distributed", "distributed"))
             if getattr(args, name) not in (None, False)]
    if given:
        raise ValueError(f"{', '.join(given)}: only with --maps OUTDIR (texture maps)")
    if not args.output:
        raise ValueError("give -o MATERIAL.json (a material for the whole sample) or --maps OUTDIR (texture maps)")
    if Path(args.output).suffix.lower() != ".json":
        raise ValueError(f"-o {args.output}: the fitted material is written as .json (use --mtlx for MaterialX)")
    if args.mtlx and Path(args.mtlx).suffix.lower() != ".mtlx":
        raise ValueError(f"--mtlx {args.mtlx}: expected a .mtlx file name")
    inputs = input_files(args.folder) + ([Path(args.init)] if args.init else [])  # (reads capture.json: its errors first)
    with Outputs(force=args.force, inputs=inputs) as out:  # every output checked and staged before the fit
        staged_json = out.file(args.output, "-o")
        staged_mtlx = out.file(args.mtlx, "--mtlx") if args.mtlx else None
        staged_report = (out.folder(args.report, "--report", is_report_folder,
                                    "a report folder (image_NNN.png or slices.png and spheres.png, cost_vs_time.png, "
                                    "report.json) or an empty one")
                         if args.report else None)
        if not (args.no_cache or cache_disabled_by_environment()):
            enable_compilation_cache()
        t0 = time.perf_counter()

        def progress(msg):
            _check_interrupted()
            if not args.quiet:
                print(f"[{time.perf_counter() - t0:7.1f} s] {msg}", file=sys.stderr, flush=True)

        result = fit(
            args.folder, solver=args.solver, init=args.init, freeze=_parse_freeze(args.freeze), free=args.free or (),
            structure=args.structure, dtype=args.dtype, max_steps=args.max_steps, multistart=not args.no_multistart,
            max_samples=args.max_samples, weight_floor=args.weight_floor, masking=args.masking,
            residual=args.residual, progress=progress,
            config=FitConfig(),
        )
        fill_text(staged_json, result.material.to_text(args.output))
        if staged_mtlx is not None:
            fill_text(staged_mtlx, result.material.to_text(args.mtlx))
        if staged_report is not None:
            write_report(result, staged_report)
        _check_interrupted()
        out.commit()
    if not args.quiet:
        print(repr(result), file=sys.stderr)
        for w in result.warnings:
            print(f"warning: {w}", file=sys.stderr)
        written = [args.output] + ([args.mtlx] if args.mtlx else [])
        print(f"wrote {', '.join(str(o) for o in written)}" + (f" and a report in {args.report}" if args.report else ""),
              file=sys.stderr)
    if not result.converged:
        print("openpbr-fit: the fit did not converge (outputs are complete; see fit.warnings)", file=sys.stderr)
        return 3
    return 0


MAPS_ONLY = ("solver", "init", "free", "max_steps", "max_samples", "residual", "report", "mtlx", "output")
"""``fit`` options that a fit with ``--maps`` does not take (its outputs are the maps folder's)."""


def _cmd_fit_maps(args) -> int:
    """``fit FOLDER --maps OUTDIR``: a spatially varying fit, written as a maps folder."""
    from ._capture import input_files
    from ._maps import MAPS_FOLDER, fill_folder, is_maps_folder
    from ._progress import Bar
    from ._spatial import Smoothing, fit_maps
    from ._spatial._bands import parse_bytes
    from ._spatial._distributed import initialise

    given = [name for name in MAPS_ONLY if getattr(args, name) not in (None, False, [], ())
             and getattr(args, name) != args.fit_parser.get_default(name)]
    if given:
        flags = ", ".join("--" + n.replace("_", "-") if n != "output" else "-o" for n in given)
        raise ValueError(f"{flags}: not used with --maps (the maps folder holds material.json and material.mtlx)")
    smooth = _parse_smooth(args.smooth)
    memory = parse_bytes(args.memory_budget) if args.memory_budget is not None else None
    inputs = input_files(args.folder)
    # --distributed: every process fits its share of the rows; process 0 alone stages and writes the outputs
    # (jax.distributed starts before anything computes with JAX)
    collective = initialise() if args.distributed else None
    if smooth is not None:
        Smoothing(smooth)  # (a bad name or value fails before anything is staged)
    lead = collective is None or collective.lead
    with (Outputs(force=args.force, inputs=inputs) if lead else contextlib.nullcontext()) as out:
        staged, problem = None, None
        if lead:
            try:
                staged = out.folder(args.maps, "--maps", is_maps_folder, MAPS_FOLDER)
            except (ValueError, OSError) as e:
                problem = e
        if collective is not None and not collective.all(problem is None):  # (the others stop with process 0)
            raise problem or ValueError(f"--maps {args.maps}: process 0 could not stage the output (see its error)")
        if problem is not None:
            raise problem
        if not (args.no_cache or cache_disabled_by_environment()):
            enable_compilation_cache()
        bar = Bar() if not args.quiet and lead else None
        t0 = time.perf_counter()

        def log(line):
            _check_interrupted()
            if bar is not None:
                bar.close()
                print(f"[{time.perf_counter() - t0:7.1f} s] {line}", file=sys.stderr, flush=True)

        def progress(stage, done, total):
            _check_interrupted()
            if bar is not None:
                bar.update(stage, done, total)

        normals = None if args.fit_normals is None else args.fit_normals
        result = fit_maps(args.folder, structure=args.structure, normals=normals, freeze=_parse_freeze(args.freeze),
                          smooth=smooth, dtype=args.dtype, weight_floor=args.weight_floor, masking=args.masking,
                          memory=memory, collective=collective, progress=progress, log=log)
        if bar is not None:
            bar.close()
        if lead:
            fill_folder(result.material, staged)
            _check_interrupted()
            out.commit()
    if collective is not None:
        collective.barrier("openpbr-fit maps written")  # (the others end once process 0 has written)
    if not args.quiet and lead:
        print(f"{result.structure}: maps of {', '.join(result.material.maps)}; relative RMSE "
              f"{result.metrics['relative_rmse']:.3g} in {result.wall_time:.1f} s", file=sys.stderr)
        for w in result.warnings:
            print(f"warning: {w}", file=sys.stderr)
        print(f"wrote {args.maps}", file=sys.stderr)
    return 0


def _cmd_render(args) -> int:
    from ._render import write_capture

    if bool(args.like) == bool(args.scene):
        raise ValueError("give exactly one of --like FOLDER (copy an existing capture's set-up) or --scene SCENE.json")
    out = write_capture(args.output, args.material, args.like or args.scene, noise=args.noise, seed=args.seed,
                        fmt=args.format, overwrite=args.force, masking=args.masking)
    print(f"wrote capture folder {out}", file=sys.stderr)
    return 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer; expected a positive integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: expected a positive integer (>= 1)")
    return value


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
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("params", help="print the OpenPBR parameter table (ranges, defaults, units)")
    p.set_defaults(func=_cmd_params)

    p = sub.add_parser("convert", help="convert a material between .json and .mtlx")
    p.add_argument("input", help="material file (.json or .mtlx)")
    p.add_argument("output", help="output file (.json or .mtlx); not replaced unless --force")
    p.add_argument("--force", action="store_true", help="replace OUTPUT if it exists")
    p.set_defaults(func=_cmd_convert)

    from ._fit import LAYERS, MIXED_SHARE, RESIDUALS, WEIGHT_FLOOR
    from ._parameters import NUMERIC_PARAMETERS
    from ._solvers import SOLVERS

    p = sub.add_parser("fit", help="fit a material to a capture folder (or a MERL .binary / .npz / .csv table)",
                       description="Fit an OpenPBR material to measured data and write it as material JSON.")
    p.add_argument("folder", help="capture folder with capture.json, a MERL .binary file, or a .npz/.csv table")
    p.add_argument("-o", "--output", help="fitted material JSON (with a 'fit' section)")
    p.add_argument("--maps", metavar="OUTDIR",
                   help="fit texture maps instead (a capture's texels are its pixels): write OUTDIR with "
                        "material.json (version 2), material.mtlx, maps/*.exr, previews/*.png")
    p.add_argument("--fit-normals", dest="fit_normals", action="store_true", default=None,
                   help="with --maps: fit the shading normal per texel (the default, except for a capture whose "
                        "geometry is per-pixel maps: their normals are kept unless this is given)")
    p.add_argument("--keep-normals", dest="fit_normals", action="store_false",
                   help="with --maps: keep the capture geometry's normals")
    p.add_argument("--smooth", action="append", metavar="[NAME=]TAU",
                   help="with --maps: a smoothness prior (not the default): neighbouring texels' values differ by "
                        "about TAU (every map and the normal's slopes), or NAME=TAU per map (geometry_normal for "
                        "the slopes), repeated")
    p.add_argument("--memory-budget", metavar="SIZE",
                   help="with --maps: the memory the fit may use, e.g. 4G (default: half the memory available); a "
                        "capture too large for it is read in bands of image rows, again on every pass")
    p.add_argument("--distributed", action="store_true",
                   help="with --maps: one of several processes (hosts) that fit the capture together, each its "
                        "share of the rows (jax.distributed from JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES and "
                        "JAX_PROCESS_ID, or Slurm / Open MPI); process 0 writes the maps")
    p.add_argument("--mtlx", help="also write the material as MaterialX")
    p.add_argument("--report", metavar="DIR", help="write measured/fitted/error PNGs per image (a table or MERL file: measured and fitted slices "
                        "in theta_h, and spheres under three lights) and cost against time")
    p.add_argument("--solver", default="lm", choices=SOLVERS, help="least-squares solver (default: lm)")
    p.add_argument("--structure", default="auto",
                   help="'auto' (search by BIC) or e.g. 'metal+coat': a base (dielectric|metal) and layers from "
                        + ", ".join(LAYERS))
    p.add_argument("--freeze", action="append", metavar="NAME=VALUE",
                   help="hold a parameter fixed (colours as R,G,B); names: " + ", ".join(NUMERIC_PARAMETERS))
    p.add_argument("--free", action="append", metavar="NAME", help="fit a parameter that is held by default")
    p.add_argument("--init", metavar="MATERIAL", help="start from this material (.json or .mtlx)")
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"))
    p.add_argument("--max-steps", type=_positive_int, default=100, help="solver steps per start (default 100)")
    p.add_argument("--max-samples", type=_positive_int, help="use at most this many samples (random subset)")
    p.add_argument("--weight-floor", type=float, default=WEIGHT_FLOOR, metavar="SHARE",
                   help="share of each channel's mean added to every value in its residual's weight; larger "
                        f"weighs the dim values less (default {WEIGHT_FLOOR:g})")
    _masking_option(p)
    p.add_argument("--residual", default=RESIDUALS[0], choices=RESIDUALS,
                   help="what the fit minimises: mixed (a weighted mean of the relative and the log-compressed "
                        f"residual's squares, {MIXED_SHARE:g} the relative one's weight), relative, or "
                        "log-compressed residuals, all with the same floor; auto (the default): mixed for a table or "
                        "MERL file, relative for a capture")
    p.add_argument("--no-multistart", action="store_true", help="a single start instead of a roughness search")
    p.add_argument("--no-cache", action="store_true",
                   help="do not use the compile cache (also: OPENPBR_FIT_NO_CACHE=1; it lives in "
                        "OPENPBR_FIT_CACHE_DIR, else ~/.cache/openpbr-fit/jax)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--force", action="store_true",
                   help="replace existing outputs (a file, or a report folder; never an input)")
    p.set_defaults(func=_cmd_fit, fit_parser=p)

    p = sub.add_parser("render", help="render a material into a capture folder (synthetic data)",
                       description="Render MATERIAL with the same camera, geometry and lights as an existing capture "
                                   "(--like) or a scene description (--scene: a capture.json whose images have no "
                                   "files yet), and write a complete capture folder with its ground truth "
                                   "(ground_truth.json; for a material with maps, the maps folder ground_truth/).")
    p.add_argument("material", help="material file (.json or .mtlx), or a material with maps (its folder or that "
                                    "folder's version 2 material.json; the maps have the capture's height x width)")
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


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """The project's warnings as one line each on stderr (others as Python shows them)."""
    if issubclass(category, (MaterialWarning, CaptureWarning, CacheWarning)):
        print(f"openpbr-fit: warning: {message}", file=sys.stderr)
    else:
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


def _os_error(e: OSError) -> str:
    where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
    return f"{where}: {e.strerror or e}" if where else str(e.strerror or e)


INTERRUPTED = 130
"""Exit status after an interrupt (Ctrl-C: 128 + SIGINT) or SIGTERM (also 130: nothing was written)."""


_SIGNALLED: List[int] = []
"""The interrupts (SIGINT, SIGTERM) this process has received."""


def _interrupt(signum, frame):
    """An interrupt is recorded, then raised as KeyboardInterrupt.  Python ignores an exception raised in a
    garbage-collector callback, and JAX runs one on every collection: an interrupt that lands there is lost
    (a fit interrupted 2 s in ran to its end and wrote its outputs), so the record is checked again
    (:func:`_check_interrupted`) before outputs are committed and at each progress line."""
    _SIGNALLED.append(signum)
    raise KeyboardInterrupt


def _check_interrupted() -> None:
    """KeyboardInterrupt where this process was interrupted (in the main thread only: a worker's interrupt
    would end its own task, not the command)."""
    if _SIGNALLED and threading.current_thread() is threading.main_thread():
        raise KeyboardInterrupt


def main(argv: Optional[List[str]] = None) -> int:
    """The command line; returns its exit status: 0 done, 2 bad input or unusable outputs (nothing
    written), 3 a fit that did not converge (outputs complete), 130 interrupted (nothing written), 1 an
    internal error.  No traceback is shown unless ``--debug`` is given."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, _interrupt)
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning
        for category in (MaterialWarning, CaptureWarning, CacheWarning):
            warnings.simplefilter("always", category)  # each one is news (e.g. every clamped value)
        try:
            return args.func(args)
        except KeyboardInterrupt:
            print("openpbr-fit: interrupted; nothing was written", file=sys.stderr)
            return INTERRUPTED
        except Exception as e:  # noqa: BLE001 - every failure becomes one line (``--debug``: the traceback)
            if args.debug:
                raise
            print(f"openpbr-fit: error: {_message(e)}", file=sys.stderr)
            return 1 if _internal(e) else 2


def _internal(e: BaseException) -> bool:
    """Whether ``e`` is a failure of the program rather than of its input or environment."""
    return not isinstance(e, (ValueError, OSError, RecursionError, MemoryError))


def _message(e: BaseException) -> str:
    if isinstance(e, (FileExistsError, FileNotFoundError)) and not e.filename:
        return str(e)
    if isinstance(e, OSError):
        return _os_error(e)
    if isinstance(e, RecursionError):
        return "an input is nested too deeply to read"
    if isinstance(e, MemoryError):
        return "out of memory; use smaller or fewer images, or --max-samples"
    if _internal(e):
        return f"internal error ({type(e).__name__}: {e}); rerun with --debug for the traceback and report it"
    return str(e)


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
    if status == INTERRUPTED:  # nothing to wait for: no compile is wanted any more
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(status)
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
