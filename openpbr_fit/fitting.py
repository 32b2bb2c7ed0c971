"""The fitter's stages, made public for experiments, notebooks and tests.

:func:`openpbr_fit.fit` is the fitter; this module names the pieces it is made of, for code that drives or studies
one of them on its own (see ``docs/fitting.md``):

* settings: :class:`FitConfig` and its groups :class:`SearchConfig`, :class:`StartsConfig`, :class:`NoiseConfig`,
  :class:`RefineConfig`, :class:`UncertaintyConfig`; ``WEIGHT_FLOOR``, the default residual weight floor;
* the least-squares problem of a structure at the fitter's data-driven start: :func:`build_problem` (returning a
  :class:`ProblemSetup`), :class:`Problem`, every sample in chunks of one shape (:class:`Chunks`) and their
  summed :func:`normal_equations`;
* the structures: ``LAYERS``, ``LAYER_WEIGHT``, ``FIXED_BY_DEFAULT`` (parameters held unless freed, and why);
* the noise tests and the statistics that order the search: :func:`whiteness` (:class:`Whiteness`),
  :func:`neighbour_pairs`, :func:`search_subset`, :func:`rounding`, :func:`chroma`, :func:`grazing_excess`,
  :func:`layer_order`, :func:`misfit_warning` and ``MISFIT``, the text such a warning begins with;
* the results: :class:`FitResult`, :class:`Candidate`;
* the compiled kernels (:func:`lm_run`, :func:`curvature`, :func:`prediction`, :func:`dx_du`) and the pieces of a
  candidate's solve (:func:`solve_in_pieces`, :func:`prepare_solve`, :func:`halving`, :class:`SolveOptions`,
  :class:`Run`, :class:`Trial`) and of its uncertainty (:func:`covariance`);
* the runners of the search's rounds: :class:`Round`, :class:`Seat`, :class:`SequentialRunner`,
  :class:`ThreadedRunner`, :func:`gather`.
"""

from ._fit import *  # noqa: F401,F403
from ._fit import __all__  # noqa: F401
