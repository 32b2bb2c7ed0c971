"""The first stages: the fit's options checked, its data loaded and prepared, and its starting point.

Coarse to fine: the search runs on a fixed random subset of ``SearchConfig.samples`` samples; the chosen
structure is then refined on every sample, whose normal equations are summed over chunks of the subset's size,
each evaluated by the search's own compiled solve (:class:`~openpbr_fit._fit._problem.Chunks`).  So a capture
of any size compiles each structure's solve once, and its memory is that of one chunk's Jacobian.
"""

from __future__ import annotations

import math
import threading
import time
import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import jax.numpy as jnp
import numpy as np

from .._aot import device_array
from .._bsdf import MASKINGS, masking_flag
from .._capture import Samples, check_range, load_samples
from .._material import Material, check_value
from .._parameters import PARAMETERS, defaults
from .._solvers import SOLVERS
from ._config import FitConfig
from ._noise import neighbour_pairs, search_subset
from ._problem import RESIDUALS, Chunks, floor_columns, floors, residual_of, weights
from ._starts import Estimates, estimates

__all__ = ["WEIGHT_FLOOR", "FitOptions", "Origin", "FitData", "HeldOut", "Split", "Log", "check_options", "origin",
           "prepare", "load", "split"]

WEIGHT_FLOOR = 0.01
"""The default ``weight_floor`` (see :mod:`._problem`); the reported ``relative_rmse`` always uses 1 %."""


@dataclass(frozen=True)
class FitOptions:
    """What the user chose for a fit (the options of :func:`openpbr_fit.fit` and of ``openpbr-fit fit``)."""

    solver: str = "lm"
    dtype: str = "float32"
    max_steps: int = 100
    rtol: Optional[float] = None
    atol: Optional[float] = None
    multistart: bool = True
    max_samples: Optional[int] = None
    weight_floor: float = WEIGHT_FLOOR
    masking: str = MASKINGS[0]
    residual: str = RESIDUALS[0]

    @property
    def jdt(self):
        return jnp.float64 if self.dtype == "float64" else jnp.float32

    @property
    def tol_r(self) -> float:
        return self.rtol if self.rtol is not None else (1e-5 if self.dtype == "float32" else 1e-9)

    @property
    def tol_a(self) -> float:
        return self.atol if self.atol is not None else (1e-6 if self.dtype == "float32" else 1e-10)


def check_options(o: FitOptions) -> FitOptions:
    """``o`` with its weight floor as a float; ValueError naming the option (and its command-line flag) for a
    value that is not allowed, before anything is read."""
    if o.solver not in SOLVERS:
        raise ValueError(f"unknown solver {o.solver!r}; allowed: {', '.join(SOLVERS)}")
    if o.dtype not in ("float32", "float64"):
        raise ValueError(f"dtype must be 'float32' or 'float64', got {o.dtype!r}")
    try:
        floor_ok = math.isfinite(float(o.weight_floor)) and float(o.weight_floor) > 0.0
    except (TypeError, ValueError):
        floor_ok = False
    if not floor_ok:
        raise ValueError(f"weight_floor (--weight-floor) {o.weight_floor!r}: expected a finite number > 0 (the share "
                         f"of each channel's mean in every residual's weight; default {WEIGHT_FLOOR:g})")
    try:
        masking_flag(o.masking)
    except ValueError as e:
        raise ValueError(f"{e} (--masking)") from None
    if o.residual not in RESIDUALS:
        raise ValueError(f"residual (--residual) {o.residual!r}: expected one of {', '.join(RESIDUALS)}")
    for option, value in (("max_steps (--max-steps)", o.max_steps), ("max_samples (--max-samples)", o.max_samples)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1):
            raise ValueError(f"{option} {value!r}: expected a positive integer")
    return FitOptions(**{**o.__dict__, "weight_floor": float(o.weight_floor)})


@dataclass(frozen=True)
class Origin:
    """Where the fit starts from: every parameter's start value (the defaults, then ``init``, then ``freeze``),
    the estimates from the data, what the user froze and freed, and whether the colours come from the data."""

    start: Dict[str, Any]
    est: Estimates
    freeze: Dict[str, Any]
    free: Tuple[str, ...]
    colours_from_data: bool


def origin(samples: Samples, init, freeze: Optional[Mapping[str, Any]], free: Sequence[str]) -> Origin:
    """The :class:`Origin` of a fit (``init``: a Material, a mapping of values, or a .json/.mtlx path)."""
    start = defaults()
    if init is not None:
        if isinstance(init, Material):
            start.update(init.parameters)
        elif isinstance(init, Mapping):
            start.update(Material(init).parameters)
        else:
            start.update(Material.load(init).parameters)
    freeze = dict(freeze or {})
    for k, x in freeze.items():
        start[k] = check_value(k, x, where="freeze (--freeze)")
    for k in free:
        if k not in PARAMETERS or not PARAMETERS[k].is_numeric:
            raise ValueError(f"--free {k}: not a float/color3 OpenPBR parameter; see `openpbr-fit params`")
    return Origin(start, estimates(samples), freeze, tuple(free), init is None and "base_color" not in freeze)


class HeldOut:
    """Samples held out of every solve, as chunks of the search subset's shape (so that a candidate's compiled
    solve evaluates them: its cost at u, one step of budget 1 per chunk), and their residuals' host data."""

    def __init__(self, samples: Samples, o: FitOptions, size: int, host: Callable, floors_of: np.ndarray):
        self.samples = samples
        self.observed = np.asarray(samples.observed, dtype=float)
        # the training samples' floors (per channel), so that the residuals are those the fit minimises
        self.weights = 1.0 / (np.abs(self.observed) + floors_of)
        self.floor_columns = floor_columns(np.broadcast_to(floors_of, self.observed.shape), o.residual)
        columns = dict(wo=samples.wo, wi=samples.wi, illuminance=samples.illuminance, exposure=samples.exposure,
                       observed=self.observed, weight=self.weights, **self.floor_columns)
        self.chunks = Chunks({k: np.asarray(a) for k, a in columns.items()}, size, host, pad=True)
        self.m = int(self.observed.size)
        # the noise and rounding tests run over these samples too (the residual of data no solve saw)
        self.pairs = neighbour_pairs(samples, np.arange(len(samples)))
        quantum = np.asarray(samples.quantum, dtype=float)
        self.rounding = quantum * self.weights if np.any(quantum > 0) else None

    def residual(self, pred: np.ndarray) -> np.ndarray:
        return residual_of(np.asarray(pred, dtype=float), self.observed, self.weights, **self.floor_columns)


@dataclass
class FitData:
    """The samples as the fit uses them (see the module): their values and weights on the host, the search's
    subset on the device, every sample as chunks of the subset's shape, the neighbour pairs and rounding bounds
    of the noise tests, and the samples those tests run over."""

    samples: Samples
    observed: np.ndarray
    weights: np.ndarray
    columns: Dict[str, np.ndarray]
    host: Callable
    m: int
    coarse: bool
    subset: np.ndarray
    search: Dict[str, Any]
    chunks: Chunks
    pairs_all: Optional[np.ndarray]
    pairs_search: Optional[np.ndarray]
    pairs_test: Optional[np.ndarray]
    rounding_all: Optional[np.ndarray]
    rounding_search: Optional[np.ndarray]
    rounding_test: Optional[np.ndarray]
    n_test: int
    full_test: bool
    variance_floor: float

    floor_columns: Dict[str, np.ndarray] = field(default_factory=dict)
    """The problem's column of the channels' floors (N, 3) where the residual needs them (see
    :func:`floor_columns`)."""
    heldout: Optional["HeldOut"] = None
    """The held-out samples (None where none are)."""

    def residual(self, pred: np.ndarray) -> np.ndarray:
        """The fit's residual (N, 3) of every sample at predicted values (see :func:`residual_of`)."""
        return residual_of(np.asarray(pred, dtype=float), self.observed, self.weights, **self.floor_columns)

    @property
    def m_search(self) -> int:
        return int(np.prod(self.search["observed"].shape))

    def arrays_of(self, sel) -> Dict[str, Any]:
        return {k: self.host(np.asarray(a)[sel]) for k, a in self.columns.items()}


def prepare(samples: Samples, o: FitOptions, cfg: FitConfig, heldout: Optional[Samples] = None) -> FitData:
    """:class:`FitData` of the training ``samples``, and the ``heldout`` ones (under the fit's 64-bit mode)."""
    jdt = o.jdt
    obs = np.asarray(samples.observed, dtype=float)
    weights_all = weights(obs, o.weight_floor)

    def host(a):  # converted with numpy: an eager jnp conversion compiles an XLA call per process
        return device_array(a, jdt)

    floored = floor_columns(floors(obs, o.weight_floor), o.residual)
    columns = dict(wo=samples.wo, wi=samples.wi, illuminance=samples.illuminance, exposure=samples.exposure,
                   observed=obs, weight=weights_all, **floored)
    columns = {k: np.asarray(a) for k, a in columns.items()}
    everything = np.arange(len(samples))
    coarse = len(samples) > cfg.search.samples
    pairs_all = neighbour_pairs(samples, everything)  # for the noise test
    subset = search_subset(len(samples), pairs_all, cfg.search) if coarse else everything
    quantum = np.asarray(samples.quantum, dtype=float)
    rounding_all = quantum * weights_all if np.any(quantum > 0) else None  # the bound, as residuals are
    # every sample in chunks of the search's shape: the refine, the predictions and the curvature reuse the
    # search's compiled functions; only one chunk's Jacobian at a time
    chunks = Chunks(columns, len(subset), host)
    # the noise and rounding tests' samples: every chunk's, up to NoiseConfig.samples
    n_test = min(len(chunks.starts), max(1, cfg.noise.samples // chunks.size))
    full_test = n_test == len(chunks.starts)
    test_sel = everything if full_test else np.arange(n_test * chunks.size)
    return FitData(
        samples=samples, observed=obs, weights=weights_all, columns=columns, host=host, m=int(obs.size),
        coarse=coarse, subset=subset, search={k: host(a[subset]) for k, a in columns.items()}, chunks=chunks,
        pairs_all=pairs_all, pairs_search=neighbour_pairs(samples, subset),
        pairs_test=pairs_all if full_test or pairs_all is None else neighbour_pairs(samples, test_sel),
        rounding_all=rounding_all, rounding_search=rounding_all[subset] if rounding_all is not None else None,
        rounding_test=rounding_all[test_sel] if rounding_all is not None else None, n_test=n_test,
        full_test=full_test,
        variance_floor=max(16.0 * float(jnp.finfo(jdt).eps), cfg.search.significance) ** 2, floor_columns=floored,
        heldout=None if heldout is None else HeldOut(heldout, o, len(subset), host,
                                                     floors(obs, o.weight_floor)[0]))


class Split(NamedTuple):
    """The samples the fit solves on, and those it holds out to judge candidates (None: too few samples), with
    their positions among all the samples."""

    training: Samples
    heldout: Optional[Samples]
    train_index: np.ndarray
    heldout_index: np.ndarray


def split(samples: Samples, cfg: FitConfig) -> Split:
    """Holds out ``SearchConfig.heldout_share`` of the samples: for a capture of ``heldout_images`` or more images,
    whole images (every fifth, from the third: other lights, not pixels between solved ones); else samples at
    random."""
    share, n = cfg.search.heldout_share, len(samples)
    everything = Split(samples, None, np.arange(n), np.zeros(0, int))
    if share <= 0:
        return everything
    image = np.asarray(samples.image)
    images = np.unique(image)
    if samples.meta.source == "capture" and len(images) >= cfg.search.heldout_images:
        step = max(2, int(round(1.0 / share)))
        held = np.isin(image, images[2::step])
    else:
        held = np.random.default_rng(1).random(n) < share
    if held.sum() < cfg.search.heldout_min or (~held).sum() < 4 * cfg.search.heldout_min:
        return everything
    train, test = np.flatnonzero(~held), np.flatnonzero(held)
    return Split(samples.select(train), samples.select(test), train, test)


def resolved(o: FitOptions, samples: Samples) -> FitOptions:
    """The options with ``residual="auto"`` made concrete: ``mixed`` for samples without images (tables, MERL:
    measured reflectance, where the relative fit missed highlights and the log fit overshot the dim values,
    ``experiments/measured.py``), ``relative`` for captures (the residual every capture threshold was measured
    with; on our renders the three reach the same minimum, and on the noisy capture a mixed solve of the
    anisotropic base switched its specular lobe off, specular_color 0, and stopped there)."""
    if o.residual != "auto":
        return o
    return dataclasses.replace(o, residual="relative" if samples.meta.source == "capture" else "mixed")


def load(data, o: FitOptions) -> Samples:
    """The samples of ``data`` (a capture folder, MERL/table file, or :class:`Samples`), checked against the
    working precision and subsampled to ``max_samples``."""
    samples = data if isinstance(data, Samples) else load_samples(data)
    check_range(samples, o.dtype)  # values the working precision cannot hold fail here, before the solve
    if o.max_samples is not None:
        samples = samples.subsample(o.max_samples)
    return samples


class Log:
    """What the fit reports as it goes (thread-safe): progress lines, the cost history, and the spans of the
    first solve of each candidate (whose compile they include)."""

    def __init__(self, say: Optional[Callable[[str], None]]):
        self.t_start = time.perf_counter()
        self.say = say or (lambda msg: None)
        self.history: List[Tuple[float, float, str]] = []
        self.compile_spans: List[Tuple[float, float]] = []
        self._lock = threading.Lock()

    def cost(self, cost: float, label: str) -> None:
        with self._lock:
            self.history.append((time.perf_counter() - self.t_start, cost, label))

    def first_call(self, t0: float, t1: float) -> None:
        with self._lock:
            self.compile_spans.append((t0, t1))
