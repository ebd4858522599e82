"""Cross-modal GP (CM-GP): a Gaussian prior on mass from superquadric shape (METHOD.md Sec. 3).

Inputs are shape vectors ``beta = (eps1, eps2, ax, ay, az)`` (exponents, semi-axes in m), targets
are masses in kg (the dual filter's final mass means). The model follows Rasmussen & Williams
(2006), eqs. 2.25-2.26 and 2.30, with tinygp doing the kernel algebra and Cholesky solves.

Choices (METHOD.md **A8**, default): kernel ``Constant x RBF`` with ARD length scales (option: one
shared scale) plus learned white noise; option ``Constant + RBF`` (``additive=True``, then
``k = c + exp(-r^2/2)`` as scikit-learn's ``ConstantKernel() + RBF()``). Inputs are standardised
with the dataset's (masked) mean and std, targets normalised as scikit-learn's ``normalize_y``:
``t = (y - m0) / s_y`` with ``m0`` the masked mean and ``s_y`` the masked std (ddof 0). A zero
``s_y`` (one object, or equal masses) becomes the flat prior's 0.25 kg (A9), and with fewer than
two objects the hyper-parameters are not fitted but kept (defaults ``c = 1, l = 1,
sigma_n^2 = 0.1``), so one object gives ``N(y_1, ~0.11^2)`` near its shape and about the flat
prior's variance far from it.
Hyper-parameters ``(log c, log l_1..5, log sigma_n^2)`` maximise the log marginal likelihood with
optax L-BFGS (fixed iteration budget, ``lax.scan``), vmapped over a deterministic grid of
restarts plus the current parameters (warm start) and, if ``key`` is given, random restarts; the
best finite optimum wins. Parameters are clipped to box bounds inside the objective.

Prediction returns the *noisy-target* variance ``s_y^2 (c - k*^T K_y^-1 k* + sigma_n^2)``,
floored at ``sigma_min^2`` (A8), as scikit-learn's ``predict(return_std=True)`` with a
``WhiteKernel`` does. Positivity of mass: by default the GP models plain mass and the mean is
clipped at ``m_min`` (the GP mean reverts to ``m0 > 0`` away from data, so this only guards
wild interpolation); option ``log_mass=True`` models ``log y`` and returns the log-normal mean and
variance, positive by construction.

Fixed capacity: the dataset lives in ``[capacity]`` buffers with a boolean mask. Masked rows get
zero kernel rows/columns, unit diagonal and zero target, so ``K_y`` is block-diagonal with an
identity block: they drop out of every solve and determinant exactly, and the ``log 2 pi`` term
is counted for the valid rows only. A growing dataset therefore never recompiles.

Empty dataset (**A9**): the paper's flat prior ``N(0.5, 0.25^2)`` kg (variance 0.0625 kg^2).

**Calibrated model** (default, ``calibrated=True``; ``calibrated=False`` is the plain A8 model
above, equal to scikit-learn's). A prior fitted on one to three objects must not be confident,
and seeing one object must not make the prior of an unrelated shape worse than seeing none, so
the default is a hierarchical model whose prior, before any data, *is* the flat prior of A9:

* the target is mass in kg, the unit in which the filter's Gaussian prior and its error are
  measured (option ``log_mass=True`` models ``log y`` and returns log-normal moments; positive
  by construction, but at small n its mean and variance inflate by ``exp(var)`` factors);
* inputs are ``(eps1, eps2, ln ax, ln ay, ln az)`` on fixed scales (0.5, about their spread
  over everyday objects) and targets are not rescaled by their sample std: both are
  ill-defined for n < 3, and in natural units the hyper-parameters can carry a prior;
* the mean function is A9's 0.5 kg, and A9's variance 0.0625 kg^2 (:data:`PRIOR_VAR`) is
  split equally, for want of knowing better (:data:`POPULATION_SPLIT`), into the variance
  that shape explains (the kernel amplitude ``c``) and the variance it cannot explain (the
  white noise ``sigma_n^2``: fills and materials; the filter's final estimates add 3-10 %).
  So with no data, or far from it, the prediction is N(0.5, 0.25^2). Option
  ``learn_mean=True``: the objects of one home share a mean mass, unknown, so A9's variance
  is split in three (:data:`LEARN_MEAN_SPLIT`): a constant mean with prior N(0.5, PRIOR_VAR /
  3), integrated out as a constant kernel term (Rasmussen & Williams 2006, Sec. 2.7), then
  ``c`` and ``sigma_n^2``; far from every object seen, the prediction moves toward their mean.
  Not the default: at n = 1-3 it is overconfident on paper30, whose spread exceeds A9's (mean
  z^2 of a held-out object 1.6-2.2, against 1.3-1.5), though it lowers household's early
  mass MSE (benchmarks/README.md);
* ``c`` and ``sigma_n^2`` are MAP estimates under log-normal hyperpriors (:class:`HyperPrior`)
  with those medians (log-sd 0.5 and 1.5); the length scales have median 1 in the fixed units
  (log-sd 1), bounded below by the fit's resolution (``LENGTH_MIN``);
* the hyper-parameters are fitted from :data:`MIN_FIT` = 4 objects on and kept at the
  hyperprior's modes before: from 2-3 masses their MAP estimates shrink ``c`` and
  ``sigma_n^2`` at random, and the GP turns overconfident (mean z^2 of a held-out object of
  paper30 up to 2.5 at n = 2-3, against 1.3-1.5 with the modes; ``tests/cmgp``).

**Fitted mean** (option ``robust_mean=True``, ``vtcm demo --cm-gp robust-mean``). The
calibrated model's known mean of 0.5 kg cannot follow a set far from it: on objects of 1.5-3 kg
its predictions stay near 0.5 kg and the misfit is called noise. Here the mean is a
hyper-parameter under a Student-t prior (:data:`ROBUST_MEAN`: A9's mean and std, one degree of
freedom), whose heavy tails let the data move it when they disagree with A9 and keep it near A9
when they do not (O'Hagan 1979, "On outlier rejection phenomena in Bayes inference"). It is
fitted jointly with ``c``, ``l`` and ``sigma_n^2`` (MAP, the mean profiled out in each
objective by the t prior's EM fixed point), from :data:`MIN_FIT` objects on; before then the
model is the calibrated one. Its uncertainty joins the predictive variance by the Laplace
approximation at the MAP, as eq. 2.42 of Rasmussen & Williams (2006) does for a vague prior.
The CLI's default (:data:`vtcm_jax.cmgp.DEFAULT_MODEL`): on household it lowers the CM arm's
early mass MSE to 0.75x the flat prior's (calibrated 0.81x), on paper30 it matches the
calibrated GP (1.05x), 5 seeds on one H200 (benchmarks/README.md).

**Density average** (option ``density=True``, ``vtcm demo --cm-gp density``). Mass is density
times volume; where one material dominates a set, the volume says most of the mass, and a GP
over shape alone needs many objects to learn that. This model averages the calibrated GP with a
second one over the same data: a GP of ln(m / V(beta)) (the superquadric's volume; the
``volume_mean`` target) with :data:`LOG_HYPERPRIOR` and a constant mean of prior
:data:`DENSITY_PRIOR`. Their weights are their posterior probabilities from the evidence of the
masses seen (:func:`density_weight`; Bayesian model averaging, Rasmussen & Williams 2006,
Sec. 5.2, at fitted hyper-parameters), and the prediction is the mixture's mean and variance.
With no data both give A9. In the lifelong loop its first :data:`MIN_FIT` objects always join
the surprise GP (:mod:`vtcm_jax.loop.lifelong`). Where mass follows volume it pays: in
``vtcm study`` at a density spread of 0 the CM arm's early mass MSE is 0.26-0.45x the flat
prior's, against 0.53-0.66x with the default. Not the default, because on the built-in sets,
where volume says little, it costs: 0.83x against 0.77x (household) and 1.30x against 1.05x
(paper30) on 2 seeds (benchmarks/README.md).

**Volume mean** (option ``volume_basis=True`` with ``robust_mean``, ``vtcm demo --cm-gp
volume-mean``). Mass is density times volume, so the fitted mean is ``b + rho V(beta)`` (V in
litres): a second basis function of the GP's mean (Rasmussen & Williams 2006, Sec. 2.7), fitted
jointly with ``b`` from :data:`MIN_FIT` objects on, ``b`` under the t prior, ``rho`` under the
Gaussian :data:`VOLUME_SLOPE_PRIOR` (DENSITY_PRIOR's moments), their uncertainty in the
predictive variance by the Laplace approximation. Unlike an RBF over log semi-axes, it
extrapolates "heavier when larger" to sizes not yet seen, and learns a one-material set from a
few objects; on sets where volume says little it costs (paper30, benchmarks/README.md).
**Volume average** (``volume_average=True``, ``vtcm demo --cm-gp volume-average``): the
robust-mean GP and its volume-mean twin averaged by their Laplace evidence
(:func:`density_weight`), so the volume term is used where the masses seen support it.

The log-mass variant (``log_mass=True``) has a constant mean estimated by generalised least
squares with a vague prior, its uncertainty added to the predictive variance (Rasmussen &
Williams 2006, Sec. 2.7, eq. 2.42), and ln-unit hyperpriors (:data:`LOG_HYPERPRIOR`: ``c``
median 0.5, a factor e^0.7 between unrelated shapes, since pushable household objects of 10 g
to 1.5 kg span a ln-range of about 5; noise median 0.1). Its prior at n = 1-3 is honest but
about twice as wide as A9's, so the filter starts from less than the flat prior gives it.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tinygp import GaussianProcess, kernels, transforms

from vtcm_jax.geometry import superquadric as sq

D = 5  # beta = (eps1, eps2, ax, ay, az)
CAPACITY = 64
PRIOR_MEAN = 0.5  # kg, A9
PRIOR_VAR = 0.25**2  # kg^2, A9 ("sigma = 0.25^2" read as a variance)
PRIOR_STD = 0.25  # kg: target scale while it cannot be estimated (one object, equal masses)
SIGMA_MIN = 0.01  # kg: floor of the predictive std (A8)
M_MIN = 1e-3  # kg: floor of the predictive mean (plain-mass mode)
FEATURE_SCALE = 0.5  # natural units of (eps1, eps2, ln ax, ln ay, ln az) (calibrated model)
# shortest length scale of the calibrated model, in those units: 0.1 in eps and 10 % in the
# semi-axes, about what EMS resolves from partial, noisy views of one object
LENGTH_MIN = 0.2
GRAD_TOL = 1e-2  # max |d loss / d log-parameter| (nats) at which L-BFGS stops early
LS_STEPS = 8  # zoom line-search budget per L-BFGS iteration (vmapped: the slowest start sets it)
_LOG_2PI = float(np.log(2.0 * np.pi))


class Bounds(NamedTuple):
    """Box bounds (natural scale, on standardised X / normalised y) of the hyper-parameters."""

    amp: tuple[float, float] = (1e-2, 1e2)
    length: tuple[float, float] = (1e-2, 1e2)
    noise: tuple[float, float] = (1e-4, 1e1)  # 1e-4: float32 Cholesky of 64 points stays sound


DEFAULT_BOUNDS = Bounds()


# A9's variance split into (shape-explained c, unexplained sigma_n^2), kg^2
POPULATION_SPLIT = (PRIOR_VAR / 2, PRIOR_VAR / 2)
# learn_mean=True: (the set's mean mass, shape-explained c, unexplained sigma_n^2), kg^2
LEARN_MEAN_SPLIT = (PRIOR_VAR / 3, PRIOR_VAR / 3, PRIOR_VAR / 3)
MIN_FIT = 4  # objects from which the calibrated model's hyper-parameters are fitted


class HyperPrior(NamedTuple):
    """Gaussian priors ``(mean, std)`` on ``log c``, ``log l_d`` and ``log sigma_n^2``
    (natural units of the target; see the module docstring for their sources)."""

    log_amp: tuple[float, float] = (float(np.log(POPULATION_SPLIT[0])), 0.5)
    log_length: tuple[float, float] = (0.0, 1.0)
    log_noise: tuple[float, float] = (float(np.log(POPULATION_SPLIT[1])), 1.5)


DEFAULT_HYPERPRIOR = HyperPrior()  # the calibrated model in kg
LEARN_MEAN_HYPERPRIOR = HyperPrior((float(np.log(LEARN_MEAN_SPLIT[1])), 0.5), (0.0, 1.0),
                                   (float(np.log(LEARN_MEAN_SPLIT[2])), 1.5))
LOG_HYPERPRIOR = HyperPrior((float(np.log(0.5)), 0.5), (0.0, 1.0), (float(np.log(0.1)), 1.5))
# density=True: the prior of the density GP's constant mean, ln(kg/m^3) (median, std): the
# effective densities of pushable household objects, empty cartons (~50-250 kg/m^3) through
# wood (350-900), plastics and filled containers (900-1400) to glass (2500) and steel shells
# (sim/household.py's classes and sources), lie within 2 std of 500 kg/m^3 (68-3700)
DENSITY_PRIOR = (float(np.log(500.0)), 1.0)
# robust_mean=True: the set's mean mass has a Student-t prior (centre kg, scale kg, dof): A9's
# mean and std, with one degree of freedom (Cauchy), the weakly informative default of Gelman
# et al. (2008, Ann. Appl. Stat. 2, 1360) whose heavy tails let a set far from A9 move it
ROBUST_MEAN = (PRIOR_MEAN, PRIOR_STD, 1.0)
# volume_basis=True: Gaussian prior (mean, std), kg/L, of the mean's slope in the volume: the
# moments of DENSITY_PRIOR's log-normal (median 0.5 kg/L, ln-sd 1: mean 0.82, std 1.08 kg/L)
VOLUME_SLOPE_PRIOR = (0.5 * float(np.exp(0.5)), 0.5 * float(np.sqrt(np.expm1(1.0) * np.e)))
_IRLS_STEPS = 30  # fixed-point steps of the mean's MAP (EM for the t prior; monotone)


class Model(NamedTuple):
    """A CM-GP: data buffers, standardisation and hyper-parameters (a pytree of arrays)."""

    X: jax.Array  # [cap, 5] raw beta rows
    y: jax.Array  # [cap] masses, kg (0 in masked rows)
    mask: jax.Array  # [cap] bool, True for valid rows
    x_mean: jax.Array  # [5] standardisation of X (masked mean)
    x_std: jax.Array  # [5] (masked std, 1 where 0)
    y_mean: jax.Array  # [] m0 of the modelled target (mass, or log-mass), its mean
    y_std: jax.Array  # [] its std (1 where 0)
    log_amp: jax.Array  # [] log c (Constant kernel)
    log_length: jax.Array  # [5] log RBF length scales, standardised units
    log_noise: jax.Array  # [] log sigma_n^2 (WhiteKernel noise level)
    additive: jax.Array  # [] bool: Constant + RBF instead of Constant x RBF (A8 option)
    log_mass: jax.Array  # [] bool: GP on log(mass) (positivity option)
    log_density: jax.Array  # [] bool: GP on log(mass / volume(beta)) (volume_mean option)
    natural: jax.Array  # [] bool: fixed feature scales, log semi-axes, unscaled targets
    gls_mean: jax.Array  # [] bool: GLS constant mean with its variance added (R&W eq. 2.42)
    hyper: jax.Array  # [3, 2] (mean, std) of the log-normal hyperpriors; std 0 = none (MLE)
    mean_prior: jax.Array  # [2] (mean, variance) of the constant mean, raw target units:
    #                        finite variance (0: known) = a constant kernel term of that
    #                        variance around that mean; inf = vague GLS (eq. 2.42)
    density: Model | None = None  # the GP averaged with this one: the density GP
    #                                (``density=True``) or the volume-basis twin (volume_average)
    robust_mean: jax.Array | None = None  # [3] ROBUST_MEAN when the mean is fitted (else None)
    volume_slope: jax.Array | None = None  # [] kg/L, the fitted mean's slope in V(beta)
    #                                        (``volume_basis=True``; else None)

    @property
    def n(self) -> jax.Array:
        return jnp.sum(self.mask)


# ----------------------------------------------------------------------------- construction
def _float():
    return jax.dtypes.canonicalize_dtype(jnp.float64)  # float32 unless x64 is enabled


def empty(capacity: int = CAPACITY, *, calibrated: bool = True, additive: bool = False,
          log_mass: bool = False, volume_mean: bool = False,
          hyperprior: HyperPrior | None = None, learn_mean: bool = False,
          density: bool = False, robust_mean: bool = False,
          volume_basis: bool = False, volume_average: bool = False) -> Model:
    """An empty model of fixed ``capacity``; predicts the flat prior N(0.5, 0.25^2) (A9).

    ``calibrated`` (default) selects the calibrated model of the module docstring (mass in kg,
    natural units, A9 as the GP's prior, MAP under ``hyperprior``); ``False`` the plain A8
    model. ``log_mass`` models log mass instead (calibrated: with :data:`LOG_HYPERPRIOR` and a
    vague GLS mean), ``volume_mean`` the log apparent density ``log(y / V(beta))``.
    ``hyperprior`` (calibrated only) defaults to the one of the target. ``learn_mean``
    (calibrated, mass target): the set's mean mass is learned (module docstring). ``density``
    (calibrated, mass target): the model is averaged with a GP of log density, weighted by
    their evidence (:func:`density_weight`; module docstring). ``robust_mean`` (calibrated,
    mass target): from :data:`MIN_FIT` objects on, the mean is fitted under the Student-t
    prior :data:`ROBUST_MEAN` (module docstring); with ``volume_basis`` the fitted mean is
    ``b + rho V(beta)`` (module docstring). ``volume_average`` (with ``robust_mean``): the
    model is averaged with its ``volume_basis`` twin by their evidence (module docstring).
    """
    f = _float()
    log_target = log_mass or volume_mean
    if learn_mean and (log_target or not calibrated):
        raise ValueError("learn_mean needs the calibrated model of mass")
    if density and (log_target or not calibrated or learn_mean):
        raise ValueError("density needs the calibrated model of mass (without learn_mean)")
    if robust_mean and (log_target or not calibrated or learn_mean or density):
        raise ValueError("robust_mean needs the calibrated model of mass (no other option)")
    if (volume_basis or volume_average) and not robust_mean:
        raise ValueError("volume_basis and volume_average need robust_mean")
    if volume_basis and volume_average:
        raise ValueError("volume_average averages with the volume_basis model: give one")
    if hyperprior is None:
        hyperprior = (LOG_HYPERPRIOR if log_target else
                      LEARN_MEAN_HYPERPRIOR if learn_mean else DEFAULT_HYPERPRIOR)
    hyper = np.asarray([hyperprior.log_amp, hyperprior.log_length, hyperprior.log_noise], float)
    if not calibrated:
        hyper[:, 1] = 0.0
    # the constant mean: A9's, known (kg), or N(A9's, its share of A9's variance) when learned;
    # estimated (GLS, vague prior) for log targets
    mean_var = LEARN_MEAN_SPLIT[0] if learn_mean else 0.0
    mean_prior = [0.0, np.inf] if log_target else [PRIOR_MEAN, mean_var]
    return Model(
        X=jnp.zeros((capacity, D), f), y=jnp.zeros((capacity,), f),
        mask=jnp.zeros((capacity,), bool),
        x_mean=jnp.zeros((D,), f), x_std=jnp.ones((D,), f),
        y_mean=jnp.zeros((), f), y_std=jnp.ones((), f),
        log_amp=jnp.asarray(hyper[0, 0] if calibrated else 0.0, f),
        log_length=jnp.full((D,), hyper[1, 0] if calibrated else 0.0, f),
        log_noise=jnp.asarray(hyper[2, 0] if calibrated else np.log(0.1), f),
        additive=jnp.asarray(additive), log_mass=jnp.asarray(log_mass),
        log_density=jnp.asarray(volume_mean), natural=jnp.asarray(calibrated),
        gls_mean=jnp.asarray(calibrated), hyper=jnp.asarray(hyper, f),
        mean_prior=jnp.asarray(mean_prior, f),
        density=(_density_gp(capacity) if density else
                 empty(capacity, robust_mean=True, volume_basis=True) if volume_average else None),
        robust_mean=jnp.asarray(ROBUST_MEAN, f) if robust_mean else None,
        volume_slope=jnp.zeros((), f) if volume_basis else None)


def _density_gp(capacity: int) -> Model:
    """The density GP of ``density=True``: ln(mass / V(beta)) with :data:`LOG_HYPERPRIOR` and a
    constant mean of prior :data:`DENSITY_PRIOR` (a constant kernel term)."""
    m = empty(capacity, volume_mean=True)
    mu, sd = DENSITY_PRIOR
    return m._replace(mean_prior=jnp.asarray([mu, sd**2], m.X.dtype))


def with_data(model: Model, X, y, mask) -> Model:
    """The model holding the buffers ``X [cap, 5]``, ``y [cap]`` (kg), ``mask [cap]`` (the
    density GP of ``density=True`` too); no refit."""
    data = dict(X=jnp.asarray(X, model.X.dtype), y=jnp.asarray(y, model.y.dtype),
                mask=jnp.asarray(mask, bool))
    dens = None if model.density is None else model.density._replace(**data)
    return model._replace(**data, density=dens)


def warmup(model: Model):
    """How many objects ``[]`` the surprise rule always adds to this model: the first (A9; the
    plain model), or for the calibrated models the first :data:`MIN_FIT`, from which their
    hyper-parameters are fitted. Before then the GP's width is its hyperprior's (a predictive
    std of at least 0.18 kg, or a factor 2 for the density GP), so a push rarely surprises it,
    and a GP that is never given its MIN_FIT-th object is never fitted: it would starve."""
    return jnp.where(model.natural, MIN_FIT, 1)


def add(model: Model, x, y) -> Model:
    """Insert ``(x [5], y [] kg)`` into the first free slot; no refit (pure, jittable).

    A full buffer is left unchanged (inside jit nothing can raise; the validated entry point
    :func:`vtcm_jax.cmgp.add` raises instead). Call :func:`refit` afterwards.
    """
    if model.density is not None:
        return add(model._replace(density=None), x, y)._replace(density=add(model.density, x, y))
    x = jnp.asarray(x, model.X.dtype)
    y = jnp.asarray(y, model.y.dtype)
    idx = jnp.argmin(model.mask)  # first False
    free = ~model.mask[idx]
    return model._replace(
        X=model.X.at[idx].set(jnp.where(free, x, model.X[idx])),
        y=model.y.at[idx].set(jnp.where(free, y, model.y[idx])),
        mask=model.mask.at[idx].set(True))


# ----------------------------------------------------------------------------- kernel and LML
class _Masked(kernels.Kernel):
    """Zero covariance for masked inputs: ``k((x, m), (x', m')) = m m' k(x, x')``."""

    base: kernels.Kernel

    def evaluate(self, X1, X2):
        (x1, m1), (x2, m2) = X1, X2
        return m1 * m2 * self.base.evaluate(x1, x2)


def _kernel(log_amp, log_length, additive, mean_var=0.0):
    rbf = transforms.Linear(jnp.exp(-log_length), kernels.ExpSquared())
    amp = jnp.exp(log_amp)
    # both forms are cheap; select without a Python branch so `additive` can be a traced leaf
    return _Masked(_Select(amp * rbf, kernels.Constant(amp) + rbf, additive)
                   + kernels.Constant(mean_var))


class _Select(kernels.Kernel):
    a: kernels.Kernel
    b: kernels.Kernel
    use_b: jax.Array

    def evaluate(self, X1, X2):
        return jnp.where(self.use_b, self.b.evaluate(X1, X2), self.a.evaluate(X1, X2))


def _log_volume(X):
    """``log V(beta)`` ``[m]`` for rows ``X [m, 5]`` (semi-axes floored at 0.1 mm)."""
    beta = X.at[:, 2:].set(jnp.maximum(X[:, 2:], 1e-4))
    return jnp.log(jax.vmap(sq.volume)(beta))


def _volume_l(X):
    """``V(beta)`` in litres ``[m]`` for rows ``X [m, 5]``."""
    return 1e3 * jnp.exp(_log_volume(X))


def _basis(model: Model, X, maskf):
    """Rows ``[p, m]`` of the fitted mean's basis at rows ``X [m, 5]`` weighted by ``maskf``:
    the constant, and with ``volume_basis`` the volume (L)."""
    if model.volume_slope is None:
        return maskf[None]
    return jnp.stack([maskf, maskf * _volume_l(X)])


def _basis_prec(model: Model, curvature):
    """``[p]`` prior precisions of the fitted mean's coefficients: the t prior's ``curvature``
    (kg^-2) for the constant, :data:`VOLUME_SLOPE_PRIOR`'s ((kg/L)^-2) for the slope."""
    prec = [curvature]
    if model.volume_slope is not None:
        prec.append(jnp.asarray(VOLUME_SLOPE_PRIOR[1] ** -2, model.X.dtype))
    return jnp.stack(prec)


def _slope_log_prior(model: Model, b):
    """Log density (normalised) of the slope ``b[1:]`` under :data:`VOLUME_SLOPE_PRIOR`; 0
    without ``volume_basis``."""
    mu, sd = VOLUME_SLOPE_PRIOR
    return jnp.sum(-0.5 * ((b[1:] - mu) / sd) ** 2 - 0.5 * np.log(2 * np.pi * sd**2))


def _raw_target(model: Model, X, y, mask):
    """The modelled target of masses ``y``: mass, log mass or log apparent density."""
    ly = jnp.log(jnp.where(mask, y, 1.0))
    r = jnp.where(model.log_density, ly - _log_volume(X), ly)
    return jnp.where(model.log_mass | model.log_density, r, y)


def _features(model: Model, X):
    """The GP's inputs ``[m, 5]``: beta, or (eps1, eps2, log ax, log ay, log az) when natural."""
    logx = X.at[:, 2:].set(jnp.log(jnp.maximum(X[:, 2:], 1e-4)))
    return jnp.where(model.natural, logx, X)


def _standardised(model: Model):
    """(Xs [cap, 5], maskf [cap], t [cap]) with masked rows zeroed."""
    maskf = model.mask.astype(model.X.dtype)
    Xs = (_features(model, model.X) - model.x_mean) / model.x_std * maskf[:, None]
    raw = _raw_target(model, model.X, model.y, model.mask)
    t = (raw - model.y_mean) / model.y_std
    if model.volume_slope is not None:  # the fitted mean's volume term (natural units)
        t = t - model.volume_slope * _volume_l(model.X)
    return Xs, maskf, jnp.where(model.mask, t, 0.0)


def _gp(model: Model, log_amp, log_length, log_noise, Xs, maskf) -> GaussianProcess:
    diag = jnp.where(maskf > 0, jnp.exp(log_noise), 1.0)
    return GaussianProcess(_kernel(log_amp, log_length, model.additive, _mean_var(model)),
                           (Xs, maskf), diag=diag)


def _mean_var(model: Model):
    """Variance of the constant mean in normalised target units (0 when known or vague)."""
    v = model.mean_prior[1]
    ok = model.gls_mean & jnp.isfinite(v)
    return jnp.where(ok, v / model.y_std**2, 0.0)


def _log_t(prior, b):
    """Log density of the offset ``b`` (kg, from the centre) under the t prior ``[3]``, up to a
    constant."""
    scale, dof = prior[1], prior[2]
    return -0.5 * (dof + 1.0) * jnp.log1p(b**2 / (dof * scale**2))


def _robust_offset(model: Model, gp: GaussianProcess, H, t):
    """MAP ``[p]`` of the fitted mean's coefficients (the offset from the t prior's centre, kg;
    with ``volume_basis`` also the slope, kg/L) given the GP of the fitted hyper-parameters, the
    basis ``H [p, cap]`` and the targets ``t`` centred there: maximises ``-beta^T A beta / 2 +
    g^T beta + log t(beta_0) + log N(beta_1; mu_rho, s_rho^2)`` (:data:`VOLUME_SLOPE_PRIOR`)
    with ``A = H K^-1 H^T``, ``g = H K^-1 t`` by the t prior's EM fixed point ``beta = (A +
    W)^-1 (g + W mu)``, ``W = diag((nu + 1) / (nu s^2 + beta_0^2), s_rho^-2)``, ``mu = (0,
    mu_rho)``. Reuses the GP's Cholesky factor."""
    scale, dof = model.robust_mean[1], model.robust_mean[2]
    solve_l = gp.solver.solve_triangular
    KiH = solve_l(solve_l(H.T), transpose=True)  # [cap, p]
    A, g = H @ KiH, KiH.T @ t
    w0 = _basis_prec(model, jnp.asarray(1e-12, t.dtype))
    g = g + w0 * jnp.zeros_like(w0).at[1:].set(VOLUME_SLOPE_PRIOR[0])
    step = lambda _, b: jnp.linalg.solve(
        A + jnp.diag(w0.at[0].set((dof + 1.0) / (dof * scale**2 + b[0] ** 2))), g)
    return jax.lax.fori_loop(0, _IRLS_STEPS, step, jnp.linalg.solve(A + jnp.diag(w0), g))


def _robust_curvature(model: Model):
    """``-d^2 log t(b) / db^2`` at the fitted offset (kg^-2), floored at 0: the prior's share
    of the mean's precision in its Laplace approximation."""
    scale, dof = model.robust_mean[1], model.robust_mean[2]
    r2 = (model.y_mean - model.robust_mean[0]) ** 2
    v = dof * scale**2
    return jnp.maximum((dof + 1.0) * (v - r2) / (v + r2) ** 2, 0.0)


def _lml(model: Model, log_amp, log_length, log_noise, Xs, maskf, t, gp=None):
    """LML of the normalised targets of the valid rows (masked rows contribute exactly 0);
    ``gp``: the GP of these hyper-parameters, if already built."""
    if gp is None:
        gp = _gp(model, log_amp, log_length, log_noise, Xs, maskf)
    lp = gp.log_probability(t)
    n_pad = maskf.shape[0] - jnp.sum(maskf)
    return lp + 0.5 * n_pad * _LOG_2PI  # tinygp counts -1/2 log 2 pi for every row


def log_marginal_likelihood(model: Model, *, natural: bool = False):
    """Log marginal likelihood of the fitted hyper-parameters ``[]`` (pure, jittable).

    Default (``natural=False``): of the normalised targets ``(y - m0)/s_y`` given standardised
    inputs, which is exactly scikit-learn's ``log_marginal_likelihood_value_`` for
    ``GaussianProcessRegressor(normalize_y=True)`` fitted on the same standardised inputs.
    ``natural=True``: the density of the raw targets (kg, or log kg with ``log_mass``), i.e. the
    normalised value minus ``n log s_y`` (change of variables). 0 for an empty dataset.
    """
    Xs, maskf, t = _standardised(model)
    v = _lml(model, model.log_amp, model.log_length, model.log_noise, Xs, maskf, t)
    v = jnp.where(model.n > 0, v, 0.0)
    if natural:
        v = v - model.n * jnp.log(model.y_std)
    return v


# ----------------------------------------------------------------------------- fitting
def _restart_grid(dtype):
    """Deterministic restarts (c, l, sigma_n^2): short to long length scales at two noise levels,
    plus two near-linear starts (large c and l, little noise), where small smooth datasets such
    as "mass ~ density x volume" often have their optimum."""
    rows = [(1.0, 0.3, 1e-2), (1.0, 1.0, 1e-2), (1.0, 3.0, 1e-2), (1.0, 1.0, 0.3),
            (1.0, 3.0, 0.3), (1.0, 10.0, 0.3), (10.0, 10.0, 1e-3), (30.0, 30.0, 1e-4)]
    return jnp.log(jnp.asarray(rows, dtype))  # [8, 3]


def refit(model: Model, *, key=None, bounds: Bounds = DEFAULT_BOUNDS, n_steps: int = 30,
          shared_length: bool = False) -> Model:
    """Re-standardise and refit the hyper-parameters on the model's valid rows (pure, jittable;
    ``n_steps`` and ``shared_length`` static).

    Maximises the LML (times the model's hyperprior: MAP) with L-BFGS (``n_steps`` iterations)
    from 10 deterministic starts (the current parameters, the hyperprior's mode and an 8-point
    grid) plus 4 random ones when ``key`` is given; keeps the best.
    ``shared_length=True`` ties the five length scales (A8 option).
    """
    if model.density is not None:  # each GP of the average keeps its own hyper-parameters
        k1, k2 = (None, None) if key is None else jax.random.split(key)
        kw = dict(bounds=bounds, n_steps=n_steps, shared_length=shared_length)
        return refit(model._replace(density=None), key=k1, **kw)._replace(
            density=refit(model.density, key=k2, **kw))
    f = model.X.dtype
    maskf = model.mask.astype(f)
    n = jnp.sum(maskf)
    nz = jnp.maximum(n, 1.0)
    # standardisation (masked, ddof 0; a zero std becomes 1 as in scikit-learn)
    feats = _features(model, model.X)
    x_mean = jnp.sum(feats * maskf[:, None], 0) / nz
    x_std = jnp.sqrt(jnp.sum(((feats - x_mean) ** 2) * maskf[:, None], 0) / nz)
    x_std = jnp.where(x_std > 1e-12, x_std, 1.0)
    # natural units: fixed scales, the spread of each feature over everyday objects (eps in
    # [0.1, 1.9]: std ~0.5; semi-axes of 2-10 cm: std of ln ~0.45), defined for any n
    x_mean = jnp.where(model.natural, 0.0, x_mean)
    x_std = jnp.where(model.natural, FEATURE_SCALE, x_std)
    raw = _raw_target(model, model.X, model.y, model.mask)
    y_mean = jnp.sum(raw * maskf) / nz
    y_std = jnp.sqrt(jnp.sum((raw - y_mean) ** 2 * maskf) / nz)
    y_std = jnp.where(y_std > 1e-12, y_std, jnp.where(model.log_mass, 0.5, PRIOR_STD))
    y_std = jnp.where(model.natural, 1.0, y_std)
    # a known mean function centres the targets, so the LML is that of the GP with this mean
    y_mean = jnp.where(model.gls_mean & jnp.isfinite(model.mean_prior[1]), model.mean_prior[0],
                       y_mean)
    model = model._replace(x_mean=x_mean, x_std=x_std, y_mean=y_mean, y_std=y_std)
    if model.volume_slope is not None:  # refitted from zero, like the offset
        model = model._replace(volume_slope=jnp.zeros_like(model.volume_slope))
    Xs, maskf, t = _standardised(model)
    H = _basis(model, model.X, maskf)  # the fitted mean's basis (robust_mean)

    lo = jnp.log(jnp.asarray([bounds.amp[0]] + [bounds.length[0]] * D + [bounds.noise[0]], f))
    hi = jnp.log(jnp.asarray([bounds.amp[1]] + [bounds.length[1]] * D + [bounds.noise[1]], f))
    # natural units: no length scale below the shape fit's resolution (LENGTH_MIN), so two fits
    # of one shape (or of twins) that differ by fit noise are one input, and their different
    # masses are noise, not a kink
    lo = lo.at[1:1 + D].set(jnp.where(model.natural, jnp.maximum(lo[1:1 + D], np.log(LENGTH_MIN)),
                                      lo[1:1 + D]))

    def unpack(theta):
        theta = jnp.clip(theta, lo, hi)
        ll = jnp.where(shared_length, jnp.broadcast_to(theta[1], (D,)), theta[1:1 + D])
        return theta[0], ll, theta[1 + D]

    # log-normal hyperpriors (MAP); a std of 0 switches a prior off (maximum likelihood)
    h_mu = jnp.concatenate([model.hyper[:1, 0], jnp.full(D, model.hyper[1, 0]), model.hyper[2:, 0]])
    h_sd = jnp.concatenate([model.hyper[:1, 1], jnp.full(D, model.hyper[1, 1]), model.hyper[2:, 1]])
    h_on = h_sd > 0

    def loss(theta):
        z = jnp.where(h_on, (jnp.clip(theta, lo, hi) - h_mu) / jnp.where(h_on, h_sd, 1.0), 0.0)
        if model.robust_mean is None:
            return -_lml(model, *unpack(theta), Xs, maskf, t) + 0.5 * jnp.sum(z**2)
        # the mean's MAP for these hyper-parameters (profiled; by the envelope theorem its
        # gradient path does not matter at the optimum, so it is not differentiated); one
        # Cholesky factor serves the mean and the LML
        gp = _gp(model, *unpack(theta), Xs, maskf)
        b = jax.lax.stop_gradient(_robust_offset(model, gp, H, t))
        return (-_lml(model, *unpack(theta), Xs, maskf, t - b @ H, gp=gp)
                - _log_t(model.robust_mean, b[0]) - _slope_log_prior(model, b)
                + 0.5 * jnp.sum(z**2))

    opt = optax.lbfgs(linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=LS_STEPS))
    vg = optax.value_and_grad_from_state(loss)

    def solve(theta0):
        def step(carry):
            theta, state, k, _ = carry
            value, grad = vg(theta, state=state)
            grad = jnp.where(jnp.isfinite(grad), grad, 0.0)
            upd, state = opt.update(grad, state, theta, value=value, grad=grad, value_fn=loss)
            return optax.apply_updates(theta, upd), state, k + 1, jnp.max(jnp.abs(grad))

        # stop at a stationary point: near one, float32 noise makes the zoom line search spend
        # its whole budget on steps that change nothing (under vmap, once every start is there)
        go = lambda c: (c[2] < n_steps) & (c[3] > GRAD_TOL)
        theta, *_ = jax.lax.while_loop(go, step, (theta0, opt.init(theta0), 0,
                                                  jnp.asarray(jnp.inf, theta0.dtype)))
        theta = jnp.clip(theta, lo, hi)
        v = loss(theta)
        return theta, jnp.where(jnp.isfinite(v), v, jnp.inf)

    grid = _restart_grid(f)
    inits = jnp.concatenate([grid[:, :1], jnp.repeat(grid[:, 1:2], D, 1), grid[:, 2:]], 1)
    warm = jnp.concatenate([model.log_amp[None], model.log_length, model.log_noise[None]])
    inits = jnp.concatenate([warm[None], jnp.where(h_on, h_mu, warm)[None], inits], 0)
    if key is not None:  # extra random restarts, uniform in the log box
        u = jax.random.uniform(key, (4, 2 + D), f)
        inits = jnp.concatenate([inits, lo + u * (hi - lo)], 0)
    thetas, losses = jax.vmap(solve)(jnp.clip(inits, lo, hi))
    best = unpack(thetas[jnp.argmin(losses)])
    fitted = model._replace(log_amp=best[0], log_length=best[1], log_noise=best[2])
    if model.robust_mean is not None:  # the fitted mean centres the targets (natural units)
        b = _robust_offset(model, _gp(model, *best, Xs, maskf), H, t)
        fitted = fitted._replace(y_mean=model.y_mean + b[0])
        if model.volume_slope is not None:
            fitted = fitted._replace(volume_slope=b[1])
    # fewer than 2 objects (calibrated: MIN_FIT): the hyper-parameters are not identifiable (one
    # zero target drives c and sigma_n^2 to their lower bounds; 2-3 make the calibrated GP
    # overconfident), so keep the current ones (defaults: the hyperprior's modes; plain model
    # c = 1, l = 1, sigma_n^2 = 0.1, the flat prior's scale, A9)
    fit_from = jnp.where(model.natural, MIN_FIT, 2)
    return jax.tree.map(lambda a, b: jnp.where(n >= fit_from, a, b), fitted, model)


def with_params(model: Model, *, amp, length, noise) -> Model:
    """The model with given natural-scale hyper-parameters (c, l [5] or [], sigma_n^2)."""
    f = model.X.dtype
    return model._replace(
        log_amp=jnp.log(jnp.asarray(amp, f)),
        log_length=jnp.log(jnp.broadcast_to(jnp.asarray(length, f), (D,))),
        log_noise=jnp.log(jnp.asarray(noise, f)))


# ----------------------------------------------------------------------------- prediction
def predict(model: Model, Xq, *, include_noise: bool = True, sigma_min: float = SIGMA_MIN,
            m_min: float = M_MIN):
    """Predictive mass ``(mean [m], variance [m])`` in kg and kg^2 at shapes ``Xq [m, 5]``
    (pure, jittable; ``include_noise`` static). ``Xq [5]`` gives scalars.

    The variance includes the white noise unless ``include_noise`` is False and is floored at
    ``sigma_min^2``; an empty dataset gives N(0.5, 0.0625) (A9).
    """
    Xq = jnp.asarray(Xq, model.X.dtype)
    if Xq.ndim == 1:
        mu, var = predict(model, Xq[None], include_noise=include_noise, sigma_min=sigma_min,
                          m_min=m_min)
        return mu[0], var[0]
    if model.density is not None:  # the evidence-weighted mixture, moment-matched
        kw = dict(include_noise=include_noise, sigma_min=sigma_min, m_min=m_min)
        ms, vs = predict(model._replace(density=None), Xq, **kw)
        md, vd = predict(model.density, Xq, **kw)
        w = density_weight(model)
        return (1 - w) * ms + w * md, (1 - w) * vs + w * vd + w * (1 - w) * (ms - md) ** 2
    Xs, maskf, t = _standardised(model)
    gp = _gp(model, model.log_amp, model.log_length, model.log_noise, Xs, maskf)
    Xqs = (_features(model, Xq) - model.x_mean) / model.x_std
    ones = jnp.ones(Xq.shape[0], Xq.dtype)
    # constant mean: with a Gaussian prior (finite mean_prior variance: b = b0, its variance is
    # in the kernel), or GLS with a vague prior (R&W eq. 2.42): b = h^T K^-1 t / h^T K^-1 h
    # with h the mask; the prediction uses t - b h, and (1 - h^T K^-1 k*)^2 / (h^T K^-1 h)
    # joins the variance
    Ky = gp.kernel((Xs, maskf), (Xs, maskf)) + jnp.diag(
        jnp.where(maskf > 0, jnp.exp(model.log_noise), 1.0))
    Lk = jnp.linalg.cholesky(Ky)
    solve = lambda v: jax.scipy.linalg.cho_solve((Lk, True), v)
    Kinv_h = solve(maskf)
    known = jnp.isfinite(model.mean_prior[1])
    b0 = (model.mean_prior[0] - model.y_mean) / model.y_std
    hKh = jnp.maximum(maskf @ Kinv_h, 1e-12)
    b = jnp.where(known, b0, (Kinv_h @ t) / hKh)
    b = jnp.where(model.gls_mean, b, 0.0)
    if model.robust_mean is not None:  # the fitted mean is y_mean itself (natural units)
        b = jnp.where(model.n >= MIN_FIT, 0.0, b)
    # explicit zero test diagonal: tinygp's default adds sqrt(machine eps) (3e-4 in float32)
    cond = gp.condition(t - b * maskf, (Xqs, ones), diag=0.0).gp
    mu_n, var_n = cond.loc + b, cond.variance
    Ks = gp.kernel((Xs, maskf), (Xqs, ones))  # [cap, m]
    r2 = (1.0 - Kinv_h @ Ks) ** 2  # the mean's share of each prediction, squared (eq. 2.42)
    var_n = var_n + jnp.where(model.gls_mean & ~known, r2 / hKh, 0.0)
    if model.robust_mean is not None:  # the fitted mean's uncertainty (Laplace at the MAP)
        H = _basis(model, model.X, maskf)
        KiH = solve(H.T)  # [cap, p]
        R = _basis(model, Xq, ones) - KiH.T @ Ks  # [p, m]: each prediction's share of beta
        P = H @ KiH + jnp.diag(_basis_prec(model, _robust_curvature(model)))
        var_n = var_n + jnp.where(model.n >= MIN_FIT, jnp.sum(R * jnp.linalg.solve(P, R), 0),
                                  0.0)
        if model.volume_slope is not None:
            mu_n = mu_n + model.volume_slope * _volume_l(Xq)
    if include_noise:
        var_n = var_n + jnp.exp(model.log_noise)
    var_n = jnp.maximum(var_n, 0.0)
    mu = model.y_mean + model.y_std * mu_n
    var = model.y_std**2 * var_n
    mu = mu + jnp.where(model.log_density, _log_volume(Xq), 0.0)
    # log-mass and log-density: log-normal moments of exp(GP)
    logn = model.log_mass | model.log_density
    mu_ln = jnp.exp(mu + 0.5 * var)
    var_ln = jnp.expm1(var) * jnp.exp(2.0 * mu + var)
    mu = jnp.where(logn, mu_ln, jnp.maximum(mu, m_min))
    var = jnp.where(logn, var_ln, var)
    var = jnp.maximum(var, jnp.asarray(sigma_min, var.dtype) ** 2)
    have = model.n > 0
    return jnp.where(have, mu, PRIOR_MEAN), jnp.where(have, var, PRIOR_VAR)


def _log_evidence(model: Model) -> jax.Array:
    """Log evidence ``[]`` of the masses seen (natural units) at the fitted hyper-parameters:
    the LML, and for a fitted mean (``robust_mean``, from :data:`MIN_FIT` objects on) its
    coefficients integrated out by the Laplace approximation at their MAP, ``log p(beta) +
    p/2 log 2 pi - 1/2 log det P`` with ``P`` their posterior precision (MacKay 2003, eq. 28.8)."""
    lml = log_marginal_likelihood(model, natural=True)
    if model.robust_mean is None:
        return lml
    Xs, maskf, _ = _standardised(model)
    gp = _gp(model, model.log_amp, model.log_length, model.log_noise, Xs, maskf)
    H = _basis(model, model.X, maskf)
    solve_l = gp.solver.solve_triangular
    KiH = solve_l(solve_l(H.T), transpose=True)
    P = H @ KiH + jnp.diag(_basis_prec(model, _robust_curvature(model)))
    centre, scale, dof = model.robust_mean
    b = jnp.stack([model.y_mean - centre] + ([] if model.volume_slope is None
                                              else [model.volume_slope]))
    log_t = (jax.scipy.special.gammaln((dof + 1) / 2) - jax.scipy.special.gammaln(dof / 2)
             - 0.5 * jnp.log(dof * np.pi * scale**2) + _log_t(model.robust_mean, b[0]))
    occam = (log_t + _slope_log_prior(model, b) + 0.5 * H.shape[0] * _LOG_2PI
             - 0.5 * jnp.linalg.slogdet(P)[1])
    return lml + jnp.where(model.n >= MIN_FIT, occam, 0.0)


def density_weight(model: Model) -> jax.Array:
    """Posterior probability ``[]`` of the second GP of an averaged model (``density=True``: the
    density GP; ``volume_average=True``: the volume-basis GP): the two GPs' evidence for the
    masses seen, in kg (the density GP's, of ln(m / V), less ``sum ln m``, the change of
    variables), at their fitted hyper-parameters (type-II, Rasmussen & Williams 2006, Sec. 5.2;
    fitted means integrated out, :func:`_log_evidence`), with even prior odds. 1/2 with no data
    (both GPs then predict A9)."""
    if model.density is None:
        return jnp.zeros((), model.X.dtype)
    shape_gp, dens = model._replace(density=None), model.density
    jac = jnp.sum(jnp.where(dens.mask, jnp.log(jnp.where(dens.mask, dens.y, 1.0)), 0.0))
    jac = jnp.where(dens.log_density, jac, 0.0)
    gap = _log_evidence(dens) - jac - _log_evidence(shape_gp)
    # a non-finite evidence (a failed Cholesky) falls back to the shape GP, never a NaN prior
    return jnp.where(jnp.isfinite(gap), jax.nn.sigmoid(gap), 0.0)
