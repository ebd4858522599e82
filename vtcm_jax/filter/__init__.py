"""The dual filter over pose and mass (the paper's Sec. II-D), its models and their learning.

* :mod:`~vtcm_jax.filter.dual`: belief, observation and parameter types, the Monte-Carlo
  prediction, Liu-West and Rao-Blackwellised mass updates, the conditional UKF, and
  :func:`make_dual_filter` (``DualFilter(init, step)``) with :func:`run` a ``lax.scan`` of it;
* :mod:`~vtcm_jax.filter.observation`: the observation vector, the one noise model
  (:func:`~vtcm_jax.filter.observation.noise_diag`) and the one Gaussian log-likelihood;
* :mod:`~vtcm_jax.filter.estimator`: the push and renderer models plugged into the filter,
  :func:`~vtcm_jax.filter.estimator.estimate_batch` (a compiled entry point);
* :mod:`~vtcm_jax.filter.learn`: the differentiable filter loss, optax fit of noise parameters.
"""

from vtcm_jax.filter import dual as dual
from vtcm_jax.filter import estimator as estimator
from vtcm_jax.filter import learn as learn
from vtcm_jax.filter import observation as observation
from vtcm_jax.filter.dual import POSE_DIM as POSE_DIM
from vtcm_jax.filter.dual import POSE_VAR as POSE_VAR
from vtcm_jax.filter.dual import THETA as THETA
from vtcm_jax.filter.dual import Belief as Belief
from vtcm_jax.filter.dual import DualFilter as DualFilter
from vtcm_jax.filter.dual import FilterOptions as FilterOptions
from vtcm_jax.filter.dual import FilterParams as FilterParams
from vtcm_jax.filter.dual import FilterResult as FilterResult
from vtcm_jax.filter.dual import Health as Health
from vtcm_jax.filter.dual import Observations as Observations
from vtcm_jax.filter.dual import StepInfo as StepInfo
from vtcm_jax.filter.dual import default_params as default_params
from vtcm_jax.filter.dual import filter_step as filter_step
from vtcm_jax.filter.dual import make_dual_filter as make_dual_filter
from vtcm_jax.filter.dual import make_observations as make_observations
from vtcm_jax.filter.dual import make_prior as make_prior
from vtcm_jax.filter.dual import make_priors as make_priors
from vtcm_jax.filter.dual import prior_belief as prior_belief
from vtcm_jax.filter.dual import run as run
from vtcm_jax.filter.dual import run_batch as run_batch
from vtcm_jax.filter.dual import tare_offsets as tare_offsets
from vtcm_jax.filter.dual import ukf_update as ukf_update
from vtcm_jax.filter.estimator import TOUCH_REACH as TOUCH_REACH
from vtcm_jax.filter.estimator import InteractionModel as InteractionModel
from vtcm_jax.filter.estimator import estimate as estimate
from vtcm_jax.filter.estimator import estimate_batch as estimate_batch
from vtcm_jax.filter.estimator import models_from_logs as models_from_logs
from vtcm_jax.filter.estimator import observations_from_log as observations_from_log
from vtcm_jax.filter.estimator import observations_from_logs as observations_from_logs
from vtcm_jax.filter.estimator import observe as observe
from vtcm_jax.filter.estimator import observe_soft as observe_soft
from vtcm_jax.filter.estimator import process as process
from vtcm_jax.filter.estimator import touch_start as touch_start
from vtcm_jax.filter.estimator import unmasked_observations as unmasked_observations
from vtcm_jax.filter.learn import Tunables as Tunables
from vtcm_jax.filter.learn import final_errors as final_errors
from vtcm_jax.filter.learn import fit as fit
from vtcm_jax.filter.learn import from_tunables as from_tunables
from vtcm_jax.filter.learn import loss as loss
from vtcm_jax.filter.learn import loss_and_grad as loss_and_grad
from vtcm_jax.filter.learn import loss_fn as loss_fn
from vtcm_jax.filter.learn import to_tunables as to_tunables
from vtcm_jax.filter.observation import N_FORCE as N_FORCE
from vtcm_jax.filter.observation import OCCLUSION_MARGIN as OCCLUSION_MARGIN
from vtcm_jax.filter.observation import check_observation as check_observation
from vtcm_jax.filter.observation import gaussian_loglik as gaussian_loglik
from vtcm_jax.filter.observation import inverse_noise as inverse_noise
from vtcm_jax.filter.observation import loglik_terms as loglik_terms
from vtcm_jax.filter.observation import make_noise as make_noise
from vtcm_jax.filter.observation import make_observation as make_observation
from vtcm_jax.filter.observation import noise_diag as noise_diag
from vtcm_jax.filter.observation import observation_vector as observation_vector
from vtcm_jax.filter.observation import occlusion_masks as occlusion_masks
from vtcm_jax.filter.observation import predict_loglik as predict_loglik
from vtcm_jax.filter.observation import predict_observation as predict_observation
from vtcm_jax.filter.observation import quadratic_loglik as quadratic_loglik
