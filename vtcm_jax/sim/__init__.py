"""MuJoCo / MJX scenes standing in for the paper's UR5 + Panda set-up.

* :mod:`vtcm_jax.sim.objects`: object specs, the ``paper30`` set, JSON spec parsing;
* :mod:`vtcm_jax.sim.scene`: the MJCF push scene (table, object on support spheres, finger pad);
* :mod:`vtcm_jax.sim.rollout`: batched MJX pushes and MuJoCo ray-cast images;
* :mod:`vtcm_jax.sim.dataset`: push choice and :class:`vtcm_jax.io.logs.Interaction` records;
* :mod:`vtcm_jax.sim.robots`: the UR5e + Panda variant (robosuite's models, CPU MuJoCo);
* :mod:`vtcm_jax.sim.robot_mjx`: the same robot push as one batched MJX program;
* :mod:`vtcm_jax.sim.household`: the ``household`` object set;
* :mod:`vtcm_jax.sim.sets`: the sets ``--objects`` names (``paper30``, ``household``, a JSON file);
* :mod:`vtcm_jax.sim.sensors`: the ZED 2i stereo-depth and Robotiq FT 300-S force models, the
  zero-load approach window and its tare;
* :mod:`vtcm_jax.sim.views`: whole-scene (or oracle) labelled initial views, ray-cast in MuJoCo.

``dataset.run_pushes`` (MJX: the finger pad, or ``robot="ur5e-panda"``) and
``robots.run_pushes`` (CPU MuJoCo robot) take the same arguments and yield the same ``(push,
Interaction)`` records.
"""

from vtcm_jax.sim import dataset as dataset
from vtcm_jax.sim import household as household
from vtcm_jax.sim import objects as objects
from vtcm_jax.sim import robot_mjx as robot_mjx
from vtcm_jax.sim import robots as robots
from vtcm_jax.sim import rollout as rollout
from vtcm_jax.sim import scene as scene
from vtcm_jax.sim import sensors as sensors
from vtcm_jax.sim import sets as sets
from vtcm_jax.sim import views as views
