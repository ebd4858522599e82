"""The lifelong predictive cross-modal loop (the paper's Fig. 2, Sec. III): pure, one ``lax.scan``.

* :mod:`~vtcm_jax.loop.lifelong`: :class:`LoopData`, the :class:`LoopState` carry, one
  :func:`loop_step`, :func:`lifelong` (the scan), order sweeps and the constant-prior baselines;
* :mod:`~vtcm_jax.loop.surprise`: the surprise score and the add rule.
"""

from vtcm_jax.loop import lifelong as lifelong
from vtcm_jax.loop import surprise as surprise
from vtcm_jax.loop.lifelong import LoopConfig as LoopConfig
from vtcm_jax.loop.lifelong import LoopData as LoopData
from vtcm_jax.loop.lifelong import LoopHistory as LoopHistory
from vtcm_jax.loop.lifelong import LoopState as LoopState
from vtcm_jax.loop.lifelong import init_state as init_state
from vtcm_jax.loop.lifelong import learn as learn
from vtcm_jax.loop.lifelong import lifelong_orders as lifelong_orders
from vtcm_jax.loop.lifelong import loop_step as loop_step
from vtcm_jax.loop.surprise import ALPHA as ALPHA
from vtcm_jax.loop.surprise import FORM as FORM
from vtcm_jax.loop.surprise import FORMS as FORMS
from vtcm_jax.loop.surprise import data_fraction as data_fraction
from vtcm_jax.loop.surprise import should_add as should_add
from vtcm_jax.loop.surprise import update as update
