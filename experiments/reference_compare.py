"""Compare the project's OpenPBR BSDF with Adobe's openpbr-bsdf reference values.

Data: shared/reference/bsdf_eval_public.npz (or tests/data/ copy), computed with Adobe's openpbr-bsdf
(see shared/reference/README.md).  For every material we derive its Structure, jit once per structure
(float64), evaluate f |cos theta_i| at the 256 stored direction pairs, and report per group the median and
95th percentile of the relative error |ours - ref| / max(ref, 1e-3) over all RGB values, leaving out pairs
whose reference exceeds 1e3 in some channel (near-delta lobes).  Emission is compared the same way.

Usage:  python experiments/reference_compare.py [--worst N] [--npz PATH]
Writes experiments/results/reference_compare.md and, if the docs have the markers
<!-- reference-compare:start --> / <!-- reference-compare:end -->, replaces the text between them.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from openpbr_fit._bsdf import evaluate_bsdf, evaluate_emission, structure_of  # noqa: E402
from openpbr_fit._parameters import from_columns  # noqa: E402

SHARED = Path("/work/shared/reference/bsdf_eval_public.npz")
LOCAL = ROOT / "tests" / "data" / "bsdf_eval_public.npz"
REF_MAX = 1e3
FLOOR = 1e-3

#: Differences by design: where we follow the specification and Adobe's library does not.
DESIGN_NOTES = [
    "**Coat roughening** of the base lobes uses the spec's factor 2 (r'^4 = r^4 + 2 r_c^4); Adobe scales the "
    "coat term by (1 - 1/eta_c) and first roughens the coat by the fuzz. The two differ most under a nearly "
    "index-matched rough coat, which the spec lets roughen the base fully: the two worst random materials have "
    "coat_ior 1.005 and 1.091 (rand_pub_009's median error is 124 %, and 7 % with the roughening left out).",
    "**Coat darkening** follows the spec: K_s = F(mu_o, eta_c) (directional), K = lerp(K_s, K_r, r_b) with "
    "r_d = lerp(1, r, xi F_s); Adobe uses average Fresnel factors for K_s and for the base specularity.",
    "**Partial coat**: the spec lerps the IOR *ratio* lerp(n_b, eta_bc, C) and the base attenuation "
    "lerp(1, T_coat (1 - E_coat), C); Adobe lerps the coat IOR and multiplies per-side lerps of the absorption.",
    "**Emission under a coat** gets the one-way coat absorption only (the spec's L_e); Adobe also multiplies "
    "by (1 - E_coat(wo)) and by the coat-darkening factor.",
    "**Subsurface** (not thin-walled) is a diffuse-like EON lobe of albedo subsurface_color under the "
    "dielectric interface (the spec's permitted local approximation); Adobe treats it as untinted "
    "transmission into a volume left to the renderer (interface reflection + refraction lobe only).",
    "**Dispersion** changes only the refraction of the translucent base; Adobe also makes the Fresnel of the "
    "opaque base per-channel (ex_ materials that set a dispersion scale).",
    "**Minimum roughness**: none beyond a 1e-6 alpha floor; Adobe clamps roughness to 1e-3.",
    "**Metal multiple scattering** uses the same Kulla–Conty form on both sides, but our GGX albedo table is "
    "integrated by quadrature (converged to ~1e-4; `python -m openpbr_fit._lobes.tables ggx`): at roughness 0.2 "
    "Adobe's tabulated 1 - E at normal incidence is about half of the integral (its sampled table misses GGX's "
    "rare grazing tail; ours agrees there with a one-dimensional integral over the visible normals within the 3 % "
    "that tests/test_lobes_specular.py allows at roughness 0.15-0.5), which is most of the iso metal r0.2 and "
    "thin-film-metal p95. Below roughness 0.05 our "
    "compensation fades out smoothly (Adobe switches it off below 0.04): it carries < 5e-5 of the energy there, "
    "and its table ratio is unreliable at grazing angles.",
    "**Thin film over a dielectric** lowers the diffuse base by the ratio of the film's to the plain "
    "Fresnel albedo, so that a film that raises the reflectance cannot create energy (the spec: the film "
    "\"should not violate energy conservation\"); Adobe's diffuse lobe does not see the film (without the ratio "
    "the iso thin-film-dielectric errors fall from 2–6 % median to 0.05 %).",
]


def _load(path):
    d = np.load(path)
    return {k: d[k] for k in d.files}


def material_parameters(names, row):
    return from_columns(names, row)


def group_of(name, params):
    if name.startswith("iso_"):
        return "iso_"
    if name.startswith("rand_"):
        return "rand_pub_"
    if params["transmission_weight"] > 0.0 or params["subsurface_weight"] > 0.0:
        return "ex_ translucent/subsurface"
    return "ex_ opaque"


_JITS = {}


def _evaluator(structure):
    if structure not in _JITS:
        def f(params, wo, wi):
            return evaluate_bsdf(params, wo, wi, structure), evaluate_emission(params, wo, structure)

        _JITS[structure] = jax.jit(f)
    return _JITS[structure]


def relative_errors(ours, ref):
    """Relative errors over RGB for pairs with ref <= REF_MAX in every channel (flattened)."""
    keep = np.all(ref <= REF_MAX, axis=-1)
    err = np.abs(ours - ref) / np.maximum(ref, FLOOR)
    return err[keep].ravel()


def compare(path, worst=12, masking="separable"):
    d = _load(path)
    pnames = [str(x) for x in d["param_names"]]
    mats = [str(x) for x in d["material_names"]]
    per_group = defaultdict(list)
    per_group_em = defaultdict(list)
    per_mat = []
    t0 = time.time()
    for m, name in enumerate(mats):
        params = material_parameters(pnames, d["params"][m])
        s = structure_of(params).with_masking(masking)
        jp = {k: (jnp.asarray(v) if not isinstance(v, bool) else v) for k, v in params.items()}
        jp.pop("geometry_thin_walled")
        val, em = _evaluator(s)(jp, jnp.asarray(d["wo"][m]), jnp.asarray(d["wi"][m]))
        val, em = np.asarray(val), np.asarray(em)
        err = relative_errors(val, d["value"][m])
        em_ref = d["emission"][m]
        em_err = np.abs(em - em_ref) / np.maximum(em_ref, FLOOR) if np.any(em_ref > 0) or np.any(em > 0) else None
        g = group_of(name, params)
        per_group[g].append(err)
        if em_err is not None:
            per_group_em[g].append(em_err.ravel())
        per_mat.append((name, g, float(np.median(err)), float(np.percentile(err, 95)),
                        None if em_err is None else float(np.median(em_err)), s))
    elapsed = time.time() - t0
    return per_group, per_group_em, per_mat, elapsed, len(_JITS)


TARGETS = {"iso_": (0.01, 0.05), "ex_ opaque": (0.03, 0.10), "rand_pub_": (0.03, 0.10),
           "ex_ translucent/subsurface": (None, None)}


def height_correlated_groups(path):
    """Per group (median, p95) with the model's other masking form, ``masking="height_correlated"`` (every
    microfacet lobe and the albedo tables behind its energy balance)."""
    per_group = compare(path, masking="height_correlated")[0]
    return {g: (float(np.median(np.concatenate(e))), float(np.percentile(np.concatenate(e), 95)))
            for g, e in per_group.items()}


def format_report(per_group, per_group_em, per_mat, elapsed, n_struct, worst=12, masking=None):
    lines = ["| group | materials | values | median rel. err | p95 rel. err | target (median / p95) | emission median |",
             "|---|---|---|---|---|---|---|"]
    for g in ("iso_", "ex_ opaque", "rand_pub_", "ex_ translucent/subsurface"):
        if g not in per_group:
            continue
        e = np.concatenate(per_group[g])
        tm, tp = TARGETS[g]
        tgt = "-" if tm is None else f"{100 * tm:.0f} % / {100 * tp:.0f} %"
        em = "-" if g not in per_group_em else f"{100 * np.median(np.concatenate(per_group_em[g])):.2f} %"
        lines.append(f"| {g} | {len(per_group[g])} | {e.size} | {100 * np.median(e):.2f} % | "
                     f"{100 * np.percentile(e, 95):.2f} % | {tgt} | {em} |")
    lines.append("")
    lines.append(f"Relative error |ours - ref| / max(ref, 1e-3) over RGB; pairs with a reference value above 1e3 "
                 f"left out; float64, {n_struct} distinct structures, {elapsed:.0f} s.")
    if masking:
        lines.append("")
        lines.append("Masking: by default the microfacet lobes use the separable Smith G2 = G1(wo) G1(wi), as the "
                     "reference does (the table above). With the model's other form, `masking=\"height_correlated\"` "
                     "(G2 = 1 / (1 + Λ(wo) + Λ(wi)), Heitz 2014, in every microfacet lobe and in the albedo tables "
                     "of its energy balance), the same comparison gives median / p95 " + "; ".join(
                         f"{g} {100 * masking[g][0]:.2f} % / {100 * masking[g][1]:.2f} %"
                         for g in ("iso_", "ex_ opaque", "rand_pub_") if g in masking) + ".")
    lines.append("")
    lines.append(f"Worst {worst} materials by median error:")
    lines.append("")
    lines.append("| material | group | median | p95 | emission median | lobes |")
    lines.append("|---|---|---|---|---|---|")
    for name, g, med, p95, emm, s in sorted(per_mat, key=lambda r: -r[2])[:worst]:
        em = "-" if emm is None else f"{100 * emm:.1f} %"
        lines.append(f"| {name} | {g} | {100 * med:.2f} % | {100 * p95:.1f} % | {em} | {' '.join(s.on())} |")
    lines.append("")
    lines.append("Differences by design (we follow the specification, the reference does not):")
    lines.append("")
    lines.extend(f"- {n}" for n in DESIGN_NOTES)
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--npz", default=None)
    ap.add_argument("--worst", type=int, default=12)
    args = ap.parse_args(argv)
    path = Path(args.npz) if args.npz else (SHARED if SHARED.exists() else LOCAL)
    res = compare(path, args.worst)
    text = format_report(*res, worst=args.worst, masking=height_correlated_groups(path))
    print(text)
    out = ROOT / "experiments" / "results" / "reference_compare.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("# BSDF vs Adobe openpbr-bsdf reference\n\n" + text + "\n")
    sys.path.insert(0, str(ROOT / "experiments"))
    from _docs import replace_section

    replace_section("reference-compare", text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
