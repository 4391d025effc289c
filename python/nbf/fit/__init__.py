"""Inference by analysis-by-synthesis (docs/method.md section 6): fit a Neural Body Volume's pose
and camera to a feature map.

Layering: ``likelihood`` scores a posed NBV against an observed feature map (one render call
per evaluation); ``priors`` are stateless pose and shape terms (and a GMM file loader);
``fitter`` holds the schedule, the flip check, the hand-written Adam on static tensors and the
CUDA-graph capture. Tensors in, tensors out: depends on ``nbf.body``, ``nbf.nbv`` and
``nbf_ext`` only (never on ``nbf.data`` or training code).
"""

from .fitter import (FIT_SCHEDULES, RELEASE_FIT, RELEASE_STAGES, TRANSL_STAGES, FitConfig,
                     Fitter, FitResult, Stage, bank_depth_blindness, parse_fit_option)
from .likelihood import LikelihoodOutput, background_score
from .priors import GMMPrior, load_gmm_prior

__all__ = ["Fitter", "FitConfig", "FitResult", "Stage", "RELEASE_FIT", "RELEASE_STAGES",
           "TRANSL_STAGES",
           "FIT_SCHEDULES", "bank_depth_blindness", "parse_fit_option", "LikelihoodOutput",
           "background_score",
           "GMMPrior", "load_gmm_prior"]
