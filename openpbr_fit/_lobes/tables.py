"""Generate the microfacet albedo lookup tables used by ``albedo.py``.

Run ``python -m openpbr_fit._lobes.tables`` to regenerate every ``.npz`` in ``openpbr_fit/_lobes/data/``.

All tables are our own numerical integrals (numpy, float64): the directional albedo of the GGX lobes of
``microfacet.py`` is estimated by importance sampling the distribution of visible normals (VNDF, Heitz 2018,
"Sampling the GGX Distribution of Visible Normals", JCGT 7(4)) with a seeded, stratified (jittered K x K) sample
set, in one set of tables per masking form of the lobes (``masking``): the separable Smith G2 = G1(wo) G1(wi)
(the default; files ``ggx_albedo.npz``, ``dielectric_albedo.npz``) and the height-correlated
G2 = 1 / (1 + Lambda(wo) + Lambda(wi)) (files ``*_height_correlated.npz``).  The estimator's weight is
G2 / G1(wo): G1(w) for the separable form, (1 + Lambda(wo)) / (1 + Lambda(wo) + Lambda(w)) for the other:

    E_R(mu)  = E_vndf[ F(wo.h) G2/G1(wo) ],        wi = reflect(wo, h), 0 if wi_z <= 0
    E_T(mu)  = E_vndf[ (1 - F(wo.h)) G2/G1(wo) ],  wt = refract(wo, h, eta), 0 if wt_z >= 0 or TIR

(E_T is the view-side albedo of ``ggx_transmission(..., adjoint=True)``).  Hemispherical averages
E_avg = 2 int_0^1 E(mu) mu dmu use Gauss-Legendre nodes in mu with the same estimator.

The F = 1 table (``ggx_albedo.npz``, used by the metal multiple-scattering compensation) is instead a deterministic
quadrature over half vectors (``ggx_albedo_quadrature``): there the loss 1 - E is small and dominated by GGX's heavy
tail reflecting light below the horizon, a rare event the Monte Carlo estimator resolved poorly (10-15 % off at
roughness 0.2, far worse below 0.13).  ``python -m openpbr_fit._lobes.tables ggx`` regenerates only the F = 1
tables, ``--masking separable|height_correlated`` only one masking form's tables.

Grids (alpha = ALPHA_MIN + r^2, the lobes' own floor):
    r   (roughness = sqrt(alpha))  uniform in [0, 1]
    mu  (cos theta_o)              uniform in [0, 1] (mu = 0 is evaluated at 1e-4: the limit of E as mu -> 0)
    dielectric, eta >= 1 ("outside"): x = sqrt(F0) uniform in [0, 1] (F0 = ((eta-1)/(eta+1))^2); albedo.py
        interpolates linearly in F0 between these nodes (E_R is nearly linear in F0); x = 1 is F = 1.
    dielectric, eta < 1 ("inside", light hits the interface from the dense side): q = sqrt(1 - eta^2) uniform in
        [0, 1] (q = cosine of the critical angle; E_R steps up at mu < q), q = 1 is eta = 0 (F = 1).
The dielectric tables are stored as uint16 unorm (value = k / 65535) to keep the files small, the F = 1 tables
as float32 complements 1 - E; axes are stored beside the data.
"""

from __future__ import annotations

import pathlib
import time

import numpy as np

from .albedo import table_file
from .microfacet import ALPHA_MIN, MASKINGS

DATA_DIR = pathlib.Path(__file__).with_name("data")

N_MU = 48
N_R = 40
N_X = 33
N_MU_METAL = 64  # (roughness, cos) node grid of the F = 1 table (finer than Adobe's 32 x 32: 1 - E is steep)
N_R_METAL = 64
N_QUAD_X = 1200  # log-tan(theta_h) nodes of the F = 1 quadrature
N_QUAD_PHI = 256  # phi nodes on [0, pi]
N_GAUSS = 32
K_STRAT = 24  # K x K stratified samples per dielectric table entry
SEED = 20240611

UNORM = 65535.0

#: How each file's note names its masking form (the separable files' notes are as they were before there were two).
_NOTE = {"separable": "separable Smith", "height_correlated": "height-correlated Smith"}


def _samples(k: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Jittered stratified samples on [0,1)^2 (k*k of them)."""
    rng = np.random.default_rng(seed)
    i, j = np.meshgrid(np.arange(k), np.arange(k), indexing="ij")
    u1 = (i.ravel() + rng.random(k * k)) / k
    u2 = (j.ravel() + rng.random(k * k)) / k
    return u1, u2


def _sample_vndf(wo: np.ndarray, alpha: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Isotropic GGX visible normals for views wo (P, 3), alphas (P,), samples (S,) -> h (P, S, 3)."""
    a = alpha[:, None]
    vx = a * wo[:, 0:1]
    vy = a * wo[:, 1:2]
    vz = np.broadcast_to(wo[:, 2:3], vx.shape)
    n = np.sqrt(vx * vx + vy * vy + vz * vz)
    vx, vy, vz = vx / n, vy / n, vz / n
    lensq = vx * vx + vy * vy
    inv = np.where(lensq > 0, 1.0 / np.sqrt(np.where(lensq > 0, lensq, 1.0)), 0.0)
    t1x = np.where(lensq > 0, -vy * inv, 1.0)
    t1y = np.where(lensq > 0, vx * inv, 0.0)
    # T2 = cross(V, T1) with T1 = (t1x, t1y, 0)
    t2x = -vz * t1y
    t2y = vz * t1x
    t2z = vx * t1y - vy * t1x
    r = np.sqrt(u1)[None, :]
    phi = 2.0 * np.pi * u2[None, :]
    p1 = r * np.cos(phi)
    p2 = r * np.sin(phi)
    s = 0.5 * (1.0 + vz)
    p2 = (1.0 - s) * np.sqrt(np.maximum(0.0, 1.0 - p1 * p1)) + s * p2
    p3 = np.sqrt(np.maximum(0.0, 1.0 - p1 * p1 - p2 * p2))
    nx = p1 * t1x + p2 * t2x + p3 * vx
    ny = p1 * t1y + p2 * t2y + p3 * vy
    nz = p2 * t2z + p3 * vz
    hx, hy, hz = a * nx, a * ny, np.maximum(nz, 0.0)
    hn = np.sqrt(hx * hx + hy * hy + hz * hz)
    return np.stack([hx / hn, hy / hn, hz / hn], axis=-1)


def _g1(w: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Smith G1 = 2|z| / (|z| + sqrt(z^2 + alpha^2 (x^2 + y^2))) for w (P, S, 3), alpha (P,)."""
    a = alpha[:, None]
    z = np.abs(w[..., 2])
    s = np.sqrt(w[..., 2] ** 2 + a * a * (w[..., 0] ** 2 + w[..., 1] ** 2))
    return 2.0 * z / np.maximum(z + s, 1e-300)


def _lambda(z: np.ndarray, alpha) -> np.ndarray:
    """Smith Lambda of isotropic GGX for |cos theta| = z: (sqrt(1 + alpha^2 tan^2) - 1) / 2 (z > 0)."""
    z = np.clip(np.abs(z), 1e-150, 1.0)
    return 0.5 * (np.sqrt(1.0 + alpha * alpha * (1.0 - z * z) / (z * z)) - 1.0)


def _weight(wo: np.ndarray, w: np.ndarray, alpha: np.ndarray, masking: str) -> np.ndarray:
    """G2(wo, w) / G1(wo), the VNDF estimator's weight, for views wo (P, 3) and directions w (P, S, 3)."""
    if masking == "separable":
        return _g1(w, alpha)
    lam_o = _lambda(wo[:, 2], alpha)[:, None]
    return (1.0 + lam_o) / (1.0 + lam_o + _lambda(w[..., 2], alpha[:, None]))


def _fresnel(c: np.ndarray, eta: np.ndarray) -> np.ndarray:
    """Exact unpolarised dielectric Fresnel, eta = n_t / n_i, eta = inf or 0 -> 1."""
    c = np.clip(np.abs(c), 0.0, 1.0)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        g2 = (eta * eta - 1.0) + c * c
        g = np.sqrt(np.where(g2 > 0, g2, 1.0))
        a = (g - c) / (g + c)
        b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
        f = 0.5 * a * a * (1.0 + b * b)
    f = np.where(g2 > 0, f, 1.0)
    f = np.where(np.isfinite(eta) & (eta > 0), f, 1.0)
    return np.clip(np.nan_to_num(f, nan=1.0), 0.0, 1.0)


def _albedos(mu: np.ndarray, alpha: np.ndarray, eta: np.ndarray | None, u1, u2, masking: str = "separable"):
    """(E_R, E_T) for flat arrays mu, alpha, eta (eta None -> F = 1, E_T = 0)."""
    mu = np.maximum(mu, 1e-4)
    wo = np.stack([np.sqrt(1.0 - mu * mu), np.zeros_like(mu), mu], axis=-1)
    h = _sample_vndf(wo, alpha, u1, u2)
    c = np.einsum("pk,psk->ps", wo, h)
    wr = 2.0 * c[..., None] * h - wo[:, None, :]
    g_r = np.where(wr[..., 2] > 0, _weight(wo, wr, alpha, masking), 0.0)
    if eta is None:
        return g_r.mean(axis=1), np.zeros_like(mu)
    e = eta[:, None]
    f = _fresnel(c, e)
    er = (f * g_r).mean(axis=1)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        sin2t = (1.0 - c * c) / (e * e)
        ok = (sin2t < 1.0) & np.isfinite(e) & (e > 0)
        ct = np.sqrt(np.where(ok, 1.0 - sin2t, 1.0))
        inv_e = np.where(ok, 1.0 / np.where(ok, e, 1.0), 0.0)
        wt = -wo[:, None, :] * inv_e[..., None] + (c * inv_e - ct)[..., None] * h
    g_t = np.where(ok & (wt[..., 2] < 0), _weight(wo, wt, alpha, masking), 0.0)
    et = ((1.0 - f) * g_t).mean(axis=1)
    return er, et


def _chunked(mu, alpha, eta, u1, u2, masking="separable", chunk=256):
    er = np.empty(mu.size)
    et = np.empty(mu.size)
    for s in range(0, mu.size, chunk):
        sl = slice(s, s + chunk)
        r, t = _albedos(mu[sl], alpha[sl], None if eta is None else eta[sl], u1, u2, masking)
        er[sl], et[sl] = r, t
    return er, et


def eta_outside(x: np.ndarray) -> np.ndarray:
    """eta >= 1 from x = sqrt(F0) in [0, 1] (x = 1 -> inf)."""
    with np.errstate(divide="ignore"):
        return np.where(x < 1.0, (1.0 + x) / np.maximum(1.0 - x, 0.0), np.inf)


def eta_inside(q: np.ndarray) -> np.ndarray:
    """eta < 1 from q = sqrt(1 - eta^2) in [0, 1] (q = 1 -> eta = 0)."""
    return np.sqrt(np.maximum(1.0 - q * q, 0.0))


def _to_unorm(a: np.ndarray) -> np.ndarray:
    return np.round(np.clip(a, 0.0, 1.0) * UNORM).astype(np.uint16)


def ggx_albedo_quadrature(mu: np.ndarray, alpha: float, n_x: int = N_QUAD_X, n_phi: int = N_QUAD_PHI,
                          masking: str = "separable") -> np.ndarray:
    """Deterministic E(mu) of GGX reflection with F = 1 and Smith G2 (``masking``), for an array of mu at one alpha.

    E(mu) = int D(h) G2(wo, wi) (wo.h) / mu dw_h over half vectors with wo.h > 0 and wi = reflect(wo, h) above
    the horizon.  theta_h is parametrised by x = log tan(theta_h) on [log(alpha) - 14, log(alpha) + 14] (midpoint
    rule, dtheta = sin cos dx: it resolves both the peak and GGX's heavy tail, whose below-horizon part carries
    most of the loss 1 - E at low roughness, e.g. ~alpha^2 at mu = 1), phi by the midpoint rule on [0, pi] (the
    integrand is symmetric).  Converged to ~1e-4 relative in 1 - E.
    """
    x = np.linspace(np.log(alpha) - 14.0, np.log(alpha) + 14.0, n_x)
    dx = x[1] - x[0]
    th = np.arctan(np.exp(x))
    c, s = np.cos(th), np.sin(th)
    t2 = (s / c) ** 2
    d = 1.0 / (np.pi * alpha * alpha * c**4 * (1.0 + t2 / (alpha * alpha)) ** 2)
    w_th = d * s * (s * c * dx)  # D(h) sin(theta) dtheta
    ph = (np.arange(n_phi) + 0.5) / n_phi * np.pi
    cp = np.cos(ph)
    out = np.empty(np.size(mu))
    for k, m in enumerate(np.atleast_1d(mu)):
        m = max(float(m), 1e-4)
        so = np.sqrt(max(1.0 - m * m, 0.0))
        oh = so * s[:, None] * cp[None, :] + m * c[:, None]  # wo.h
        zi = 2.0 * oh * c[:, None] - m  # wi.z
        ok = (oh > 0.0) & (zi > 0.0)
        lam_i = _lambda(zi, alpha)  # (zi <= 0 is masked out by ok)
        lam_o = _lambda(m, alpha)
        g2 = 1.0 / ((1.0 + lam_o) * (1.0 + lam_i)) if masking == "separable" else 1.0 / (1.0 + lam_o + lam_i)
        val = np.where(ok, g2 * oh / m, 0.0) * w_th[:, None]
        out[k] = 2.0 * val.sum() * (np.pi / n_phi)
    return out


def generate_ggx(out_dir: pathlib.Path = DATA_DIR, verbose: bool = True, masking: str = "separable") -> None:
    """ggx_albedo[_height_correlated].npz: 1 - E of GGX with F = 1 ("ideal metal") by deterministic quadrature.

    (Earlier versions used the stratified VNDF Monte Carlo estimator of the dielectric tables here; with F = 1 the
    loss 1 - E is a rare event at low roughness -- light reflected below the horizon by GGX's tail -- and the
    estimate was off by 10-15 % at roughness 0.2 and by factors of 2 to 1e4 below roughness 0.13.)
    """
    t0 = time.time()
    gl_x, gl_w = np.polynomial.legendre.leggauss(N_GAUSS)
    gmu = 0.5 * (gl_x + 1.0)
    gw = 0.5 * gl_w
    r_m = np.linspace(0.0, 1.0, N_R_METAL)
    mu_m = np.linspace(0.0, 1.0, N_MU_METAL)
    ec = np.empty((N_R_METAL, N_MU_METAL))
    ec_avg = np.empty(N_R_METAL)
    for i, r in enumerate(r_m):
        a = ALPHA_MIN + r * r
        ec[i] = 1.0 - ggx_albedo_quadrature(mu_m, a, masking=masking)
        ec_avg[i] = 1.0 - 2.0 * (ggx_albedo_quadrature(gmu, a, masking=masking) * gmu * gw).sum()
    ec = np.clip(ec, 0.0, 1.0)
    ec_avg = np.clip(ec_avg, 0.0, 1.0)
    out_dir.mkdir(parents=True, exist_ok=True)
    name = table_file("ggx_albedo", masking)
    np.savez_compressed(
        out_dir / name,
        roughness=r_m, mu=mu_m, Ec=ec.astype(np.float32), Ec_avg=ec_avg.astype(np.float32),
        note=np.array(f"Ec = 1 - E(mu, r) of GGX reflection with F = 1 ({_NOTE[masking]}), alpha = 1e-6 + r^2, "
                      "[r, mu], float32 (the complement keeps relative precision at low roughness); "
                      "Ec_avg = 1 - 2 int E mu dmu (32-point Gauss-Legendre); deterministic quadrature "
                      "(tables.ggx_albedo_quadrature); generated by openpbr_fit._lobes.tables"),
    )
    if verbose:
        print(f"{name} done ({time.time() - t0:.1f} s)")


def generate(k: int = K_STRAT, seed: int = SEED, out_dir: pathlib.Path = DATA_DIR, verbose: bool = True,
             masking: str = "separable") -> None:
    """Both tables of one masking form: generate_ggx and dielectric_albedo[_height_correlated].npz."""
    out_dir.mkdir(parents=True, exist_ok=True)
    u1, u2 = _samples(k, seed)
    gl_x, gl_w = np.polynomial.legendre.leggauss(N_GAUSS)
    gmu = 0.5 * (gl_x + 1.0)
    gw = 0.5 * gl_w  # weights on [0, 1]
    t0 = time.time()

    generate_ggx(out_dir, verbose=verbose, masking=masking)
    t0 = time.time()

    # ---- dielectric, both sides ----
    r_d = np.linspace(0.0, 1.0, N_R)
    mu_d = np.linspace(0.0, 1.0, N_MU)
    x_d = np.linspace(0.0, 1.0, N_X)
    arrays = {"roughness": r_d, "mu": mu_d, "x_outside": x_d, "q_inside": x_d}
    for side, eta_of in (("outside", eta_outside), ("inside", eta_inside)):
        X, R, M = np.meshgrid(x_d, r_d, mu_d, indexing="ij")
        er, et = _chunked(M.ravel(), ALPHA_MIN + R.ravel() ** 2, eta_of(X.ravel()), u1, u2, masking)
        arrays[f"E_R_{side}"] = _to_unorm(er.reshape(X.shape))
        arrays[f"E_T_{side}"] = _to_unorm(et.reshape(X.shape))
        X, R, G = np.meshgrid(x_d, r_d, gmu, indexing="ij")
        er, et = _chunked(G.ravel(), ALPHA_MIN + R.ravel() ** 2, eta_of(X.ravel()), u1, u2, masking)
        arrays[f"E_R_avg_{side}"] = (2.0 * (er.reshape(X.shape) * gmu * gw).sum(axis=2)).astype(np.float32)
        arrays[f"E_T_avg_{side}"] = (2.0 * (et.reshape(X.shape) * gmu * gw).sum(axis=2)).astype(np.float32)
        if verbose:
            print(f"dielectric {side} done ({time.time() - t0:.1f} s)")
    arrays["note"] = np.array(
        f"GGX dielectric albedos ({_NOTE[masking]}, exact Fresnel), indexed [x, r, mu]; E_R reflection, E_T "
        "transmission (view-side, adjoint BTDF); outside: eta >= 1, x = sqrt(F0); inside: eta < 1, "
        "q = sqrt(1 - eta^2); 3-D tables uint16 unorm, *_avg float32 [x, r]; generated by openpbr_fit._lobes.tables")
    name = table_file("dielectric_albedo", masking)
    np.savez_compressed(out_dir / name, **arrays)
    if verbose:
        print(f"{name} done ({time.time() - t0:.1f} s)")


def main(argv=None) -> None:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m openpbr_fit._lobes.tables", description=__doc__.splitlines()[0])
    ap.add_argument("which", nargs="?", choices=("all", "ggx"), default="all",
                    help="ggx: only the F = 1 tables (seconds); all (default) also the dielectric tables (minutes)")
    ap.add_argument("--masking", choices=MASKINGS, action="append",
                    help="only this masking form's tables (repeatable; default: every form)")
    args = ap.parse_args(argv)
    for masking in args.masking or MASKINGS:
        if args.which == "ggx":
            generate_ggx(masking=masking)
        else:
            generate(masking=masking)


if __name__ == "__main__":
    main()
