"""The cross-modal GP (CM-GP): a Gaussian mass prior from superquadric shape (tinygp).

* :mod:`~vtcm_jax.cmgp.gp`: the pure core: the fixed-capacity masked :class:`Model`, its
  kernel, log marginal likelihood, L-BFGS :func:`~vtcm_jax.cmgp.gp.refit` and
  :func:`~vtcm_jax.cmgp.gp.predict`, for use inside traced code (the lifelong loop);
* :mod:`~vtcm_jax.cmgp.api`: the validated, compiled entry points for host code, exported here:
  :func:`fit`, :func:`add`, :func:`refit`, :func:`predict`, :func:`log_marginal_likelihood`,
  and :data:`MODELS` (the named models of the CLI).

To change the kernel, edit ``_kernel`` in :mod:`vtcm_jax.cmgp.gp` (one place).
"""

from vtcm_jax.cmgp import api as api
from vtcm_jax.cmgp import gp as gp
from vtcm_jax.cmgp.api import AXIS_MAX as AXIS_MAX
from vtcm_jax.cmgp.api import DEFAULT_MODEL as DEFAULT_MODEL
from vtcm_jax.cmgp.api import LOOP_MODELS as LOOP_MODELS
from vtcm_jax.cmgp.api import MASS_RANGE as MASS_RANGE
from vtcm_jax.cmgp.api import MODELS as MODELS
from vtcm_jax.cmgp.api import add as add
from vtcm_jax.cmgp.api import check_masses as check_masses
from vtcm_jax.cmgp.api import check_shapes as check_shapes
from vtcm_jax.cmgp.api import fit as fit
from vtcm_jax.cmgp.api import log_marginal_likelihood as log_marginal_likelihood
from vtcm_jax.cmgp.api import predict as predict
from vtcm_jax.cmgp.api import refit as refit
from vtcm_jax.cmgp.gp import CAPACITY as CAPACITY
from vtcm_jax.cmgp.gp import DEFAULT_BOUNDS as DEFAULT_BOUNDS
from vtcm_jax.cmgp.gp import DEFAULT_HYPERPRIOR as DEFAULT_HYPERPRIOR
from vtcm_jax.cmgp.gp import DENSITY_PRIOR as DENSITY_PRIOR
from vtcm_jax.cmgp.gp import FEATURE_SCALE as FEATURE_SCALE
from vtcm_jax.cmgp.gp import GRAD_TOL as GRAD_TOL
from vtcm_jax.cmgp.gp import LEARN_MEAN_HYPERPRIOR as LEARN_MEAN_HYPERPRIOR
from vtcm_jax.cmgp.gp import LEARN_MEAN_SPLIT as LEARN_MEAN_SPLIT
from vtcm_jax.cmgp.gp import LENGTH_MIN as LENGTH_MIN
from vtcm_jax.cmgp.gp import LOG_HYPERPRIOR as LOG_HYPERPRIOR
from vtcm_jax.cmgp.gp import LS_STEPS as LS_STEPS
from vtcm_jax.cmgp.gp import M_MIN as M_MIN
from vtcm_jax.cmgp.gp import MIN_FIT as MIN_FIT
from vtcm_jax.cmgp.gp import POPULATION_SPLIT as POPULATION_SPLIT
from vtcm_jax.cmgp.gp import PRIOR_MEAN as PRIOR_MEAN
from vtcm_jax.cmgp.gp import PRIOR_STD as PRIOR_STD
from vtcm_jax.cmgp.gp import PRIOR_VAR as PRIOR_VAR
from vtcm_jax.cmgp.gp import ROBUST_MEAN as ROBUST_MEAN
from vtcm_jax.cmgp.gp import SIGMA_MIN as SIGMA_MIN
from vtcm_jax.cmgp.gp import VOLUME_SLOPE_PRIOR as VOLUME_SLOPE_PRIOR
from vtcm_jax.cmgp.gp import Bounds as Bounds
from vtcm_jax.cmgp.gp import D as D
from vtcm_jax.cmgp.gp import HyperPrior as HyperPrior
from vtcm_jax.cmgp.gp import Model as Model
from vtcm_jax.cmgp.gp import density_weight as density_weight
from vtcm_jax.cmgp.gp import empty as empty
from vtcm_jax.cmgp.gp import warmup as warmup
from vtcm_jax.cmgp.gp import with_data as with_data
from vtcm_jax.cmgp.gp import with_params as with_params
