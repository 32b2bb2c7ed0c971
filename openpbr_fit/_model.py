"""The measurement model: samples -> the values a material predicts for them.

The right-hand side of the model that every reader's :class:`~openpbr_fit.Samples` obey (see
:mod:`openpbr_fit._capture`)::

    observed[s] = sum_l value(wo[s], wi[s, l]) * illuminance[s, l] + exposure[s] * emission(wo[s])

with ``value = f |cos theta_i|`` (:func:`~openpbr_fit.evaluate_bsdf`) and ``emission`` the emitted radiance
(:func:`~openpbr_fit.evaluate_emission`).  It lives beside the BSDF, not in the readers: data flow from the
capture to the samples, and from the samples and a material to this prediction.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Optional

import jax.numpy as jnp
import numpy as np

from ._bsdf import Structure, evaluate_bsdf, evaluate_emission

__all__ = ["predicted", "predict"]


def predicted(samples, value_fn: Callable, emission_fn: Optional[Callable] = None):
    """Right-hand side of the measurement model, (N, 3)::

        sum_l value_fn(wo, wi[:, l]) * illuminance[:, l] + exposure * emission_fn(wo)

    ``samples``: anything with the fields ``wo`` (N, 3), ``wi`` (N, L, 3), ``illuminance`` (N, L, 3) and
    ``exposure`` (N,) (a :class:`~openpbr_fit.Samples`).  ``value_fn(wo, wi) -> (..., 3)`` is f * |cos theta_i|
    and must broadcast (it is called with wo of shape (N, 1, 3) and wi of shape (N, L, 3));
    ``emission_fn(wo) -> (..., 3)`` radiance.  Works with numpy or jax arrays, under jit.
    """
    xp = jnp if any(isinstance(a, jnp.ndarray) for a in (samples.wo, samples.wi)) else np
    value = value_fn(samples.wo[:, None, :], samples.wi)
    out = xp.sum(value * samples.illuminance, axis=1)
    if emission_fn is not None:
        out = out + samples.exposure[:, None] * emission_fn(samples.wo)
    return out


def predict(samples, values: Mapping[str, Any], structure: Structure):
    """The OpenPBR material ``values`` (with the static lobe set ``structure``) through the model, (N, 3)."""
    emission = (lambda wo: evaluate_emission(values, wo, structure)) if structure.emission else None
    return predicted(samples, lambda wo, wi: evaluate_bsdf(values, wo, wi, structure), emission)
