"""Generate ``data/fuzz_ltc.npz``: our own LTC table of the OpenPBR fuzz (Zeltner et al. 2022 volumetric sheen).

Run ``python -m openpbr_fit._lobes.fuzz_table`` (numpy + scipy; a few minutes on 2 cores).

Reference model (the one Zeltner, Burley & Chiang 2022, "Practical Multiple-Scattering Sheen Using Linearly
Transformed Cosines", fitted their "Volume" LTC table to; spec section "Fuzz"): a homogeneous, non-absorbing
(single-scattering albedo 1) layer of unit density and unit thickness, black below (light leaving through the
bottom is gone), filled with fibre-like SGGX microflakes (Heitz et al. 2015, "The SGGX Microflake Distribution")
whose fibres are aligned with the normal: S = diag(1, 1, sigma^2) with sigma = alpha^2, alpha = fuzz_roughness.
The specular microflake phase function is p(wi -> wo) = D(h) / (4 sigma(wi)) with h = normalize(wi + wo),
D(m) = 1 / (pi sigma (m^T S^-1 m)^2) and the projected area sigma(w) = sqrt(w^T S w), which is also the
extinction coefficient along w.  Up to ``MAX_BOUNCES`` = 16 scattering events are simulated (as the authors).

Everything below is our own code (numpy):

- Random walk: a path enters at the top along -wo (wo at cos theta = mu, azimuth 0), free flights with
  extinction sigma(dir), specular reflection off a visible microflake normal sampled exactly from the SGGX
  visible-normal distribution.  After the 16th scattering event the walk stops and the path counts as reflected
  along its current direction when that points upwards (the truncation of the authors' reference walk).  The sampler uses the fact that an SGGX ellipsoid is a linear image of the unit
  sphere: with the (diagonal) geometric map A = diag(1, 1, 1/sigma), a visible normal of the sphere seen from
  w' = normalize(A^-1 w) (uniform on the projected disk) maps to the visible microflake normal
  m = normalize(A^-1 u) (normals transform with A^-T = A^-1), and uniform projected area maps to uniform
  projected area because the map is affine.
- Directional albedo R(mu, alpha) = fraction of paths leaving through the top.
- Lobe shape: histogram of the exit directions on a (theta, phi) grid (phi in [0, pi], mirrored) divided by the
  bin solid angles, i.e. the value f * cos(theta_exit) per unit incident power (first theta row averaged over phi).
- LTC fit (Heitz et al. 2016 LTCs with the authors' 2-parameter inverse matrix
  M^-1 = [[A, 0, B], [0, A, 0], [0, 0, 1]]): minimise sum |R D_LTC(w) - value(w)|^3 over the bin centres
  (Nelder-Mead), sweeping roughness from 1 down to 0 per mu and starting each fit from the previous solution, as
  described by the authors.  Entries whose simulated R is below ``R_SKIP`` (too few exit paths to fit a shape)
  copy the coefficients of the next rougher entry.

Grid: mu_k = max(0.01, k/31), alpha_j = max(0.01, j/31), 32 x 32 (the resolution of the authors' table), stored as
float32 arrays A[mu, alpha], B[mu, alpha], R[mu, alpha] with the node axes.  fuzz.py interpolates bilinearly in
(mu, alpha) on the uniform k/31 grid.
"""

from __future__ import annotations

import pathlib
import time

import numpy as np

DATA_DIR = pathlib.Path(__file__).with_name("data")
OUT_NAME = "fuzz_ltc.npz"

N_MU = 32
N_ALPHA = 32
MAX_BOUNCES = 16
N_PATHS = 120000
N_THETA = 32
N_PHI = 32
R_SKIP = 5e-4
SEED = 20220807


def sggx_sigma(w: np.ndarray, s2: float) -> np.ndarray:
    """Projected area sqrt(w^T S w) of S = diag(1, 1, s2) for unit w (..., 3)."""
    return np.sqrt(np.maximum(w[..., 0] ** 2 + w[..., 1] ** 2 + s2 * w[..., 2] ** 2, 0.0))


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def sample_visible_normal(w: np.ndarray, sigma: float, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Visible microflake normal of S = diag(1, 1, sigma^2) seen from unit directions w (P, 3)."""
    wp = _normalize(w * np.array([1.0, 1.0, sigma]))
    # orthonormal frame around wp (branch-free, Duff et al. 2017)
    sgn = np.where(wp[:, 2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (sgn + wp[:, 2])
    b = wp[:, 0] * wp[:, 1] * a
    t1 = np.stack([1.0 + sgn * wp[:, 0] ** 2 * a, sgn * b, -sgn * wp[:, 0]], axis=-1)
    t2 = np.stack([b, sgn + wp[:, 1] ** 2 * a, -wp[:, 1]], axis=-1)
    r = np.sqrt(u1)
    phi = 2.0 * np.pi * u2
    d1, d2 = r * np.cos(phi), r * np.sin(phi)
    u = d1[:, None] * t1 + d2[:, None] * t2 + np.sqrt(np.maximum(1.0 - r * r, 0.0))[:, None] * wp
    return _normalize(u * np.array([1.0, 1.0, sigma]))


def phase(wi: np.ndarray, wo: np.ndarray, sigma: float) -> np.ndarray:
    """Specular SGGX phase function D(h) / (4 sigma(wi)), wi pointing away from the scattering point."""
    s2 = sigma * sigma
    h = wi + wo
    n = np.linalg.norm(h, axis=-1)
    h = h / np.maximum(n, 1e-300)[..., None]
    q = h[..., 0] ** 2 + h[..., 1] ** 2 + h[..., 2] ** 2 / s2
    d = 1.0 / (np.pi * sigma * q * q)
    return 0.25 * d / sggx_sigma(wi, s2)


def simulate(mu: float, alpha: float, n: int, rng: np.random.Generator,
             n_theta: int = N_THETA, n_phi: int = N_PHI, max_bounces: int = MAX_BOUNCES):
    """Random walk in the fuzz layer.  Returns (R, values[n_theta, n_phi]) with values = f cos(theta_exit)."""
    sigma = alpha * alpha
    s2 = sigma * sigma
    sin_t = np.sqrt(max(1.0 - mu * mu, 0.0))
    d = np.tile(np.array([-sin_t, 0.0, -mu]), (n, 1))  # propagation direction
    depth = np.zeros(n)  # below the top
    alive = np.ones(n, bool)
    exit_dirs = []
    for bounce in range(max_bounces + 1):
        idx = np.nonzero(alive)[0]
        if idx.size == 0:
            break
        dd = d[idx]
        if bounce == max_bounces:
            # Truncation after max_bounces scattering events, as the authors' reference random walk: the walk
            # stops and the path counts as reflected along its current direction if that points upwards.
            exit_dirs.append(dd[dd[:, 2] > 0.0])
            break
        st = sggx_sigma(dd, s2)
        t = -np.log1p(-rng.random(idx.size)) / np.maximum(st, 1e-300)
        z = depth[idx] - t * dd[:, 2]
        top = z < 0.0
        bottom = z > 1.0
        exit_dirs.append(dd[top])
        alive[idx[top | bottom]] = False
        inside = ~(top | bottom)
        ii = idx[inside]
        depth[ii] = z[inside]
        wi = -dd[inside]
        m = sample_visible_normal(wi, sigma, rng.random(ii.size), rng.random(ii.size))
        c = np.sum(m * wi, axis=-1, keepdims=True)
        d[ii] = _normalize(2.0 * c * m - wi)
    ex = np.concatenate(exit_dirs) if exit_dirs else np.zeros((0, 3))
    R = ex.shape[0] / n
    th = np.arccos(np.clip(ex[:, 2], -1.0, 1.0))
    ph = np.abs(np.arctan2(ex[:, 1], ex[:, 0]))  # mirrored into [0, pi]
    counts, _, _ = np.histogram2d(th, ph, bins=[n_theta, n_phi], range=[[0.0, 0.5 * np.pi], [0.0, np.pi]])
    te = np.linspace(0.0, 0.5 * np.pi, n_theta + 1)
    solid = (np.cos(te[:-1]) - np.cos(te[1:]))[:, None] * (np.pi / n_phi) * 2.0  # both mirrored halves
    values = counts / (n * solid)
    # The first theta row (around the normal) spreads nearly identical directions over all phi bins of tiny solid
    # angle: average it over phi to cut its variance (as the authors do).
    values[0, :] = values[0, :].mean()
    return R, values


def bin_centres(n_theta: int = N_THETA, n_phi: int = N_PHI) -> np.ndarray:
    th = (np.arange(n_theta) + 0.5) / n_theta * 0.5 * np.pi
    ph = (np.arange(n_phi) + 0.5) / n_phi * np.pi
    T, P = np.meshgrid(th, ph, indexing="ij")
    return np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1)


def ltc_value(w: np.ndarray, a: float, b: float) -> np.ndarray:
    """D_LTC(w) = max(z, 0)/pi (A / |M^-1 w|^2)^2 with M^-1 = [[A, 0, B], [0, A, 0], [0, 0, 1]]."""
    x = a * w[..., 0] + b * w[..., 2]
    y = a * w[..., 1]
    z = w[..., 2]
    l2 = x * x + y * y + z * z
    return np.maximum(z, 0.0) / np.pi * (a / l2) ** 2


def fit(values: np.ndarray, R: float, x0, dirs: np.ndarray):
    from scipy.optimize import minimize

    def objective(x):
        if x[0] <= 1e-4:
            return 1e30
        return float(np.sum(np.abs(R * ltc_value(dirs, x[0], x[1]) - values) ** 3))

    res = minimize(objective, np.asarray(x0, float), method="Nelder-Mead",
                   options={"xatol": 1e-6, "fatol": 1e-14, "maxiter": 4000})
    return res.x


def generate(n_paths: int = N_PATHS, seed: int = SEED, out_dir: pathlib.Path = DATA_DIR, verbose: bool = True):
    mus = np.maximum(0.01, np.linspace(0.0, 1.0, N_MU))
    alphas = np.maximum(0.01, np.linspace(0.0, 1.0, N_ALPHA))
    dirs = bin_centres()
    A = np.zeros((N_MU, N_ALPHA))
    B = np.zeros((N_MU, N_ALPHA))
    Rt = np.zeros((N_MU, N_ALPHA))
    t0 = time.time()
    for i, mu in enumerate(mus):
        x = np.array([1.0, 0.0])
        for j in range(N_ALPHA - 1, -1, -1):
            rng = np.random.default_rng([seed, i, j])
            R, values = simulate(float(mu), float(alphas[j]), n_paths, rng)
            Rt[i, j] = R
            if R >= R_SKIP:
                x = fit(values, R, x, dirs)
            A[i, j], B[i, j] = x
        if verbose:
            print(f"mu {mu:.3f} done ({time.time() - t0:.0f} s)", flush=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        out_dir / OUT_NAME,
        mu=mus, alpha=alphas, A=A.astype(np.float32), B=B.astype(np.float32), R=Rt.astype(np.float32),
        note=np.array(
            "LTC fit (A, B of M^-1 = [[A,0,B],[0,A,0],[0,0,1]]) and directional albedo R of the SGGX fibre volume "
            f"sheen (unit density/thickness, albedo 1, sigma = alpha^2, {MAX_BOUNCES} bounces), [mu, alpha] on "
            f"max(0.01, k/31); {n_paths} random-walk paths per entry; generated by openpbr_fit._lobes.fuzz_table"),
    )
    if verbose:
        print(f"{OUT_NAME} done ({time.time() - t0:.0f} s)")


if __name__ == "__main__":
    generate()
