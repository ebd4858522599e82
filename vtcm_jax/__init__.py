"""vtcm_jax: batched visuo-tactile predictive cross-modal perception in JAX.

The families follow the paper's Fig. 2 (Dutta, Burdet & Kaboli 2024): superquadric shape from a
point cloud (:mod:`~vtcm_jax.shape`, over :mod:`~vtcm_jax.geometry`), a cross-modal GP mass
prior from the shape (:mod:`~vtcm_jax.cmgp`), a dual filter over pose and mass during a push
(:mod:`~vtcm_jax.filter`, over the process model of :mod:`~vtcm_jax.dynamics` and the renderer
of :mod:`~vtcm_jax.render`), and the lifelong loop whose surprise rule keeps the GP's dataset
sparse (:mod:`~vtcm_jax.loop`). :mod:`~vtcm_jax.sim` stands in for the robot, :mod:`~vtcm_jax.io`
holds logs, clouds and priors, :mod:`~vtcm_jax.pipelines` the jobs behind the ``vtcm`` command
(:mod:`~vtcm_jax.cli`). ARCHITECTURE.md describes the layout.

Importing the package adds one XLA flag unless it is set (:mod:`vtcm_jax.util.cpu_flags`):
jaxlib 0.10's CPU runtime otherwise deadlocks on batched linear algebra.
"""

from vtcm_jax import cmgp as cmgp
from vtcm_jax import dynamics as dynamics
from vtcm_jax import errors as errors
from vtcm_jax import filter as filter
from vtcm_jax import geometry as geometry
from vtcm_jax import io as io
from vtcm_jax import loop as loop
from vtcm_jax import pipelines as pipelines
from vtcm_jax import render as render
from vtcm_jax import shape as shape
from vtcm_jax import sim as sim
from vtcm_jax import util as util
from vtcm_jax.dynamics.push import push_rollout as push_rollout
from vtcm_jax.errors import InputError as InputError
from vtcm_jax.filter import estimator as estimator
from vtcm_jax.filter import learn as learn
from vtcm_jax.filter import observation as observation
from vtcm_jax.geometry import camera as camera
from vtcm_jax.geometry import superquadric as superquadric
from vtcm_jax.io import clouds as clouds
from vtcm_jax.io import logs as logs
from vtcm_jax.loop import surprise as surprise
from vtcm_jax.pipelines import synthetic as synthetic
from vtcm_jax.shape import SuperquadricFit as SuperquadricFit
from vtcm_jax.shape import fit_superquadric as fit_superquadric
from vtcm_jax.shape import fit_superquadrics as fit_superquadrics
from vtcm_jax.util.cpu_flags import avoid_cpu_wedge as _avoid_cpu_wedge
from vtcm_jax.version import __version__ as __version__

# no module above computes at import, so JAX's backend has not started and reads the flag
_avoid_cpu_wedge()
