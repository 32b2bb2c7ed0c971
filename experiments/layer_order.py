"""What orders a layer round (the residual's chromatic share and grazing excess), on layered captures.

    python experiments/layer_order.py [--examples DIR] [--out DIR]

A layer round of the structure search queues the thin film first on a parent whose residual's chromatic
share (``openpbr_fit.fitting.chroma``) exceeds ``SearchConfig.film_first_chroma``, and otherwise after the coat and the
fuzz; it queues the fuzz before the coat on a parent that the data outshine at grazing views by more than
``SearchConfig.fuzz_first_excess`` (``openpbr_fit.fitting.grazing_excess``).  This script renders 13 layered materials (thin films on metals and dielectrics, coats and fuzz,
white and tinted, on example materials of the specification) like data_synthetic/ (a sphere, 64x64
pixels, 12 directional lights), once clean and once with 1 % noise, fits each with ``openpbr_fit.fit``
(the default search) in this process, and reports the better base's chromatic share beside the true and
the chosen structure, and which layer the round queued first.

Writes DIR/layer_order.md and the docs section (experiments/_docs.py) ``layer-order``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "experiments"))

import openpbr_fit as opf  # noqa: E402
from openpbr_fit import fitting  # noqa: E402
from openpbr_fit._render import write_capture  # noqa: E402
from _docs import replace_section  # noqa: E402
from make_synthetic import sphere_scene  # noqa: E402
from recovery import structure_label  # noqa: E402

# name: (example stem, changes to it)
CASES = {
    "film on titanium": ("titanium", {"specular_roughness": 0.2, "thin_film_weight": 1.0,
                                      "thin_film_thickness": 0.35, "thin_film_ior": 2.0}),
    "film on gold": ("gold", {"specular_roughness": 0.3, "thin_film_weight": 1.0, "thin_film_thickness": 0.6,
                              "thin_film_ior": 1.5}),
    "film on copper, weight 0.8": ("copper", {"specular_roughness": 0.15, "thin_film_weight": 0.8,
                                              "thin_film_thickness": 0.2, "thin_film_ior": 1.8}),
    "film on black plastic": ("toner_black", {"specular_roughness": 0.25, "thin_film_weight": 1.0,
                                              "thin_film_thickness": 0.45, "thin_film_ior": 1.6}),
    "film on gray card": ("gray_card", {"specular_roughness": 0.3, "thin_film_weight": 1.0,
                                        "thin_film_thickness": 0.3, "thin_film_ior": 2.2}),
    "carpaint (coat)": ("carpaint", {}),
    "tinted glossy coat on gray card": ("gray_card", {"coat_weight": 1.0, "coat_roughness": 0.05,
                                                      "coat_color": (0.9, 0.6, 0.3)}),
    "coat on gold": ("gold", {"specular_roughness": 0.4, "coat_weight": 1.0, "coat_roughness": 0.1}),
    "rough coat on brick": ("brick", {"coat_weight": 0.7, "coat_roughness": 0.3}),
    "velvet (fuzz)": ("velvet", {}),
    "white fuzz on gray card": ("gray_card", {"fuzz_weight": 1.0, "fuzz_roughness": 0.5, "fuzz_color": (1, 1, 1)}),
    "blue fuzz on copper": ("copper", {"specular_roughness": 0.4, "fuzz_weight": 0.8, "fuzz_roughness": 0.7,
                                       "fuzz_color": (0.4, 0.6, 0.9)}),
    "tinted fuzz on brick": ("brick", {"fuzz_weight": 1.0, "fuzz_roughness": 0.3, "fuzz_color": (0.9, 0.8, 0.7)}),
}
NOISE = (0.0, 0.01)


def _base_layers(c) -> bool:
    return set(c.layers) <= {"anisotropic", "emission"}


def _num(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


def _expected_first(truth: str) -> str:
    """The layer a round should queue first for a material of structure ``truth``."""
    layers = truth.split("+")[1:]
    return next((l for l in ("thin_film", "fuzz") if l in layers), "coat")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", default=str(ROOT / "tests" / "data" / "openpbr_spec" / "examples"))
    ap.add_argument("--out", default=str(ROOT / "experiments" / "results"))
    args = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        scene = Path(tmp) / "scene.json"
        scene.write_text(json.dumps(sphere_scene()))
        for name, (stem, changes) in CASES.items():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # example files clamp a few out-of-range colours
                base = opf.Material.load(Path(args.examples) / f"open_pbr_{stem}.mtlx")
            material = opf.Material({**base.parameters, **changes})
            truth = structure_label(material.parameters)
            for noise in NOISE:
                folder = Path(tmp) / f"capture_{len(rows)}"
                write_capture(folder, material, scene, noise=noise, seed=3)
                t0 = time.perf_counter()
                r = opf.fit(folder)
                wall = time.perf_counter() - t0
                bases = [c for c in r.candidates if _base_layers(c)]
                better = min(bases, key=lambda c: c.bic)
                film, film_ok = "", None
                if "thin_film" in truth:  # the film's thickness and IOR, fitted / true
                    p, t = r.parameters, material.parameters
                    film_ok = all(abs(p[k] / t[k] - 1.0) <= 0.02 for k in ("thin_film_thickness", "thin_film_ior"))
                    film = (f"{p['thin_film_thickness']:.3f} µm, {p['thin_film_ior']:.2f} / "
                            f"{t['thin_film_thickness']:.3f} µm, {t['thin_film_ior']:.2f}")
                rows.append(dict(name=name, noise=noise, truth=truth, chosen=r.fit_section()["structure"], film=film,
                                 film_ok=film_ok,
                                 base=better.label, chroma=better.chroma, grazing=better.grazing_excess,
                                 first=fitting.layer_order(better.chroma, parent_grazing=better.grazing_excess)[0],
                                 wall=wall))
                row = rows[-1]
                print(f"{name:34s} {100 * noise:.0f} %  true {truth:22s} chosen {row['chosen']:22s} "
                      f"{row['base']:24s} chroma {_num(row['chroma']):>6s}  grazing {_num(row['grazing']):>6s}  "
                      f"first {row['first']:9s} {wall:5.1f} s", flush=True)
    film = [r["chroma"] for r in rows if "thin_film" in r["truth"] and r["chroma"] is not None]
    other = [r["chroma"] for r in rows if "thin_film" not in r["truth"] and r["chroma"] is not None]
    fuzz = [r["grazing"] for r in rows if "fuzz" in r["truth"] and r["grazing"] is not None]
    coat = [r["grazing"] for r in rows if "coat" in r["truth"] and r["grazing"] is not None]
    right = sum(r["first"] == _expected_first(r["truth"]) for r in rows)
    lines = [f"Written by `python experiments/layer_order.py`: {len(rows)} captures ({len(CASES)} layered materials "
             f"on example materials, each clean and with 1 % noise, rendered like `data_synthetic/`), fitted "
             "with the default search in one process.",
             "",
             f"* The better base's chromatic share (`residual_chroma` of its candidate): {min(film):.2f}–{max(film):.2f} "
             f"under a thin film, {min(other):.2f}–{max(other):.2f} under a coat or fuzz; threshold "
             f"`SearchConfig.film_first_chroma` = {fitting.SearchConfig().film_first_chroma}.",
             f"* Its grazing excess (`grazing_excess`, the mean of −r at views beyond 60°): "
             f"{min(fuzz):.3f}–{max(fuzz):.3f} under fuzz, {min(coat):.3f}–{max(coat):.3f} under a coat; threshold "
             f"`SearchConfig.fuzz_first_excess` = {fitting.SearchConfig().fuzz_first_excess}.",
             f"* The round queued the true layer first in {right} of {len(rows)} captures; "
             f"the chosen structure is the true one in {sum(r['chosen'] == r['truth'] for r in rows)} of {len(rows)}; "
             f"the film's thickness and IOR are within 2 % of the truth in {sum(bool(r['film_ok']) for r in rows)} of "
             f"the {sum(r['film_ok'] is not None for r in rows)} film captures.",
             "",
             "| capture | noise | true structure | chosen | film: fitted / true | better base | chromatic share | "
             "grazing excess | queued first |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['name']} | {100 * r['noise']:.0f} % | {r['truth']} | {r['chosen']} | {r['film'] or '-'} | "
                     f"{r['base']} | {_num(r['chroma'])} | {_num(r['grazing'])} | {r['first']} |")
    text = "\n".join(lines)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "layer_order.md").write_text(text + "\n", encoding="utf-8")
    replace_section("layer-order", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
