"""Every threshold and budget of the fit, as one frozen settings object.

:class:`FitConfig` groups them as the fit's stages use them: the structure search (:class:`SearchConfig`), the
starts (:class:`StartsConfig`), the noise tests (:class:`NoiseConfig`), the refine on every sample
(:class:`RefineConfig`) and the uncertainty (:class:`UncertaintyConfig`).  Each field says in one line what it
does and which measurement set it (``experiments/`` names the script; the fitting notes in
``docs/fitting.md`` tell the story).  What a user chooses for a fit -- the solver, the dtype, the structure,
the weight floor, the step budget -- are the options of :func:`openpbr_fit.fit` and of the command line;
this object holds what the fitter's own measurements decided.

``fit(data, config=FitConfig(search=SearchConfig(bic_margin=5.0)))``; ``dataclasses.replace`` makes a changed
copy.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Tuple

import numpy as np

__all__ = ["FitConfig", "SearchConfig", "StartsConfig", "NoiseConfig", "RefineConfig", "UncertaintyConfig"]


@dataclass(frozen=True)
class SearchConfig:
    """The structure search: which candidates it tries and which it keeps (``docs/fitting.md``, "The search")."""

    bic_margin: float = 10.0
    """A layer is kept when it lowers the BIC by more than this (the usual 'very strong evidence', Kass & Raftery)."""
    significance: float = 1e-3
    """Relative RMSE below which a better fit is no evidence for more structure (the BIC's variance floor)."""
    layer_min_gain: float = 0.02
    """A layer must also lower the cost by this fraction, and one costing less to remove is removed (recovery.py)."""
    base_ratio: float = 10.0
    """The first layer round extends both bases unless one's cost is this factor above the other's."""
    samples: int = 6000
    """The search and the multi-starts run on a fixed random subset of at most this many samples (scaling.py)."""
    pairs: int = 1000
    """The search's subset holds at least this many neighbour pairs for the noise test's screen."""
    likely_share: float = 0.05
    """A round's first candidate whose cost falls to this share of its parent's has its results built early."""
    film_first_chroma: float = 0.4
    """A round queues the thin film first on a parent whose residual's chromatic share exceeds this (layer_order.py)."""
    fuzz_first_excess: float = 0.06
    """A round queues the fuzz before the coat on a parent this much too dark at grazing views (layer_order.py)."""
    grazing_view_cos: float = 0.5
    """Samples seen at more than 60 degrees from the normal (cos below this) are the grazing views."""
    heldout_share: float = 0.2
    """This share of the samples is held out of every solve, to judge the candidates (measured.py): whole images of
    a capture with ``heldout_images`` or more (every fifth, from the third), else samples at random."""
    heldout_images: int = 20
    """A capture of this many images or more holds out whole images, one with fewer random pixels: on the 12-image
    captures of data_synthetic, two held-out images left the coated capture's refine crawling at 3e-4 and the
    8-bit capture short of its rounding test (98.9 % of values within rounding, not 99 %)."""
    heldout_gain: float = 0.02
    """A layer is kept only where it lowers the held-out cost by this fraction, and one whose removal raises it by
    less is removed (measured.py, reference_captures.py)."""
    heldout_min: int = 200
    """No samples are held out of data with fewer than this many held-out or four times as many training samples."""


def _film_thicknesses() -> Tuple[float, ...]:
    return tuple(float(t) for t in np.linspace(0.05, 1.0, 48))


@dataclass(frozen=True)
class StartsConfig:
    """Where each candidate's solves start, and how the starts are screened (stability.py, recovery.py)."""

    screen_steps: int = 8
    """Every start runs this many LM steps; the best quarter runs twice as many more; the best one converges."""
    roughness: Tuple[float, ...] = (0.02, 0.1, 0.25, 0.5, 0.8)
    """specular_roughness starts of a base (a glossy truth from 0.3 lands in a broad-lobe minimum: stability.py)."""
    anisotropy: Tuple[float, ...] = (0.3,)
    """Anisotropy starts at every roughness start (a second at 0.85 did not help: reference_captures.py)."""
    coat_roughness: Tuple[float, ...] = (0.03, 0.2, 0.5)
    """coat_roughness starts of a coat candidate."""
    fuzz_roughness: Tuple[float, ...] = (0.3, 0.7)
    """fuzz_roughness starts of a fuzz candidate."""
    fresh_roughness: Tuple[float, ...] = (0.25, 0.8)
    """specular_roughness of a coat's or fuzz's starts fresh from the data (besides the ones warm from the parent)."""
    faint_weight: float = 0.03
    """A coat or fuzz candidate whose starts all end costlier than the structure it extends is solved once more,
    warm from that parent with the layer at this weight (measured.py: every start of chrome's metal+coat had
    ended at twice its metal's cost, in a near-black metal under the coat; layer_order.py: screened with the
    other starts, this one won the noise-free carpaint's coat and left it short of the floor)."""
    layer_weights: Tuple[Tuple[str, float], ...] = (
        ("coat_weight", 0.5), ("fuzz_weight", 0.5), ("thin_film_weight", 0.7), ("specular_roughness_anisotropy", 0.3))
    """The weight a layer starts at when its candidate adds it (parameter, value)."""
    film_grid_ior: Tuple[float, ...] = (1.3, 1.6, 2.0, 2.5)
    """thin_film_ior of the film's grid of costs (forward evaluations only)."""
    film_grid_thickness: Tuple[float, ...] = field(default_factory=_film_thicknesses)
    """thin_film_thickness (um) of the film's grid: above the 30 nm where the film fades out."""
    film_start_ior: Tuple[float, ...] = (1.4, 2.0, 2.6)
    """The film's LM starts at the grid's best optical thicknesses take each of these IORs."""
    film_optical_starts: int = 2
    """The number of the grid's best optical thicknesses (0.05 um apart) the film starts from."""
    film_neutral: Tuple[str, ...] = ("specular_color", "specular_ior")
    """Taken from the fit's start, not from the parent, for a film's grid and starts (the parent mimics the film)."""


@dataclass(frozen=True)
class NoiseConfig:
    """The tests that a residual is noise (or rounding), which end the search (``docs/fitting.md``, "Noise")."""

    z: float = 3.0
    """Standard errors by which the neighbour correlation must be shown below ``correlation``."""
    correlation: float = 0.02
    """The largest share of the cost a layer could still fit, shown by the correlation (= layer_min_gain)."""
    isolation: float = 15.0
    """The largest residuals' squares at most this times their neighbours' (noise 4-7, spikes 60-80)."""
    maps_share: float = 0.5
    """A capture's misfit whose squared residual lies this much in the pixels' own offsets (the same under every
    light) is reported as a texture (``_noise.maps_hint``: the relief capture's homogeneous fit, 51 % error)."""
    min_pairs: int = 200
    """The test needs at least this many neighbour pairs."""
    samples: int = 60000
    """The test runs over up to this many samples (the subset's pairs cannot show the correlation small enough)."""
    rounding_share: float = 0.99
    """A structure reproducing this share of an integer image's values within their rounding ends the search."""
    rounding_screen: float = 0.01
    """The subset screens for the rounding test at rounding_share less this (its binomial error is 0.07 %)."""


@dataclass(frozen=True)
class RefineConfig:
    """The chosen structure's refine on every sample, and the float64 polish (scaling.py, the coated capture)."""

    below: float = 1e-5
    """The refine is skipped when the search's fit reaches this relative RMSE on every sample, and stops there."""
    diag_floor: float = 1e-5
    """The refine's Marquardt scaling diag(JtJ) is floored at this fraction of its largest entry."""
    polish_steps: int = 100
    """float64 LM steps, at most, of a float32 fit whose JtJ leaves a direction unresolved."""
    polish_misfit: float = 0.03
    """No float64 polish where the search's noise test finds the residual not to be noise and the RMSE of the
    fit's weighted residual (relative, log or mixed) exceeds this: the misfit, not float32's resolution, bounds
    the values (measured.py: the polish lowered gold-metallic-paint's cost by 1e-4 of itself in 2.8 s warm, 10 s
    cold); the covariance is still float64."""
    progress_steps: int = 15
    """A long solve runs in pieces of this many steps, with a progress line after each."""
    release: Tuple[str, ...] = ("specular_ior",)
    """Parameters that, ending on the top of their norm range, are solved again with the released box (twice that
    top) and kept there only where the held-out cost falls by ``SearchConfig.heldout_gain`` (measured.py:
    metals and glossy paints measured as dielectrics); layers' IORs stay in their norm range."""


@dataclass(frozen=True)
class UncertaintyConfig:
    """The covariance and the undetermined test (stability.py, the narrow-highlight test)."""

    rcond_float32: float = 1e-5
    """Eigenvalues of JtJ's correlation form below this fraction of the largest are unresolved in float32."""
    rcond_float64: float = 1e-12
    """The same in float64."""
    loading: float = 0.1
    """A parameter takes part in an unresolved direction when its eigenvector component exceeds this."""

    def rcond(self, dtype: str) -> float:
        return self.rcond_float64 if dtype == "float64" else self.rcond_float32


@dataclass(frozen=True)
class FitConfig:
    """Every threshold and budget of the fit (see the module).  Frozen: share one; ``dataclasses.replace`` a copy."""

    search: SearchConfig = SearchConfig()
    starts: StartsConfig = StartsConfig()
    noise: NoiseConfig = NoiseConfig()
    refine: RefineConfig = RefineConfig()
    uncertainty: UncertaintyConfig = UncertaintyConfig()
    workers: int = 0
    """Threads for a round's candidates: 0 picks 2-4 from the cores; 1 runs every candidate in turn, in the
    caller's thread (the same choices: a round's outcome does not depend on the order its candidates end in)."""
