"""Shape perception: superquadric recovery from a point cloud by EMS (Liu et al. 2022), batched.

* :mod:`~vtcm_jax.shape.ems`: the pure EMS core: parametrisation, E-step, M-step, similarity
  switch, initialisation, one EM round, the whole fit as one program (:func:`fit_batch`);
* :mod:`~vtcm_jax.shape.optimisers`: Levenberg-Marquardt and L-BFGS for the M-step;
* :mod:`~vtcm_jax.shape.fit`: the host boundary: :func:`fit_superquadrics` (validated, padded,
  driven in rounds), :func:`fit_superquadric`, :func:`batched_fitter`, :func:`fit_to_dict`;
* :mod:`~vtcm_jax.shape.segmentation`: whole-scene depth views to the object's cloud: back-project
  and fuse (:func:`fuse`), RANSAC table plane (:func:`fit_plane`), the object's voxel cluster
  (:func:`segment`, :func:`segment_views`), what else survives being EMS's outliers.
"""

from vtcm_jax.shape import ems as ems
from vtcm_jax.shape import fit as fit
from vtcm_jax.shape import optimisers as optimisers
from vtcm_jax.shape import segmentation as segmentation
from vtcm_jax.shape.ems import AZ_INIT as AZ_INIT
from vtcm_jax.shape.ems import MAX_POINTS as MAX_POINTS
from vtcm_jax.shape.ems import MIN_POINTS as MIN_POINTS
from vtcm_jax.shape.ems import N_STATS as N_STATS
from vtcm_jax.shape.ems import POLISH_ITERS as POLISH_ITERS
from vtcm_jax.shape.ems import POOR_EPS1 as POOR_EPS1
from vtcm_jax.shape.ems import POOR_EPS2 as POOR_EPS2
from vtcm_jax.shape.ems import ROUND_ITERS as ROUND_ITERS
from vtcm_jax.shape.ems import SCALE_TO as SCALE_TO
from vtcm_jax.shape.ems import Carry as Carry
from vtcm_jax.shape.ems import Cloud as Cloud
from vtcm_jax.shape.ems import Options as Options
from vtcm_jax.shape.ems import SuperquadricFit as SuperquadricFit
from vtcm_jax.shape.ems import em_round as em_round
from vtcm_jax.shape.ems import fit_batch as fit_batch
from vtcm_jax.shape.ems import is_poor as is_poor
from vtcm_jax.shape.ems import pick_best as pick_best
from vtcm_jax.shape.ems import polish_finish as polish_finish
from vtcm_jax.shape.ems import prepare as prepare
from vtcm_jax.shape.ems import start_carry as start_carry
from vtcm_jax.shape.fit import batched_fitter as batched_fitter
from vtcm_jax.shape.fit import check_options as check_options
from vtcm_jax.shape.fit import fit_superquadric as fit_superquadric
from vtcm_jax.shape.fit import fit_superquadrics as fit_superquadrics
from vtcm_jax.shape.fit import fit_to_dict as fit_to_dict
from vtcm_jax.shape.fit import make_options as make_options
from vtcm_jax.shape.optimisers import lbfgs as lbfgs
from vtcm_jax.shape.optimisers import levenberg_marquardt as levenberg_marquardt
from vtcm_jax.shape.segmentation import Plane as Plane
from vtcm_jax.shape.segmentation import Segmentation as Segmentation
from vtcm_jax.shape.segmentation import SegmentParams as SegmentParams
from vtcm_jax.shape.segmentation import fit_plane as fit_plane
from vtcm_jax.shape.segmentation import fuse as fuse
from vtcm_jax.shape.segmentation import object_cloud as object_cloud
from vtcm_jax.shape.segmentation import segment as segment
from vtcm_jax.shape.segmentation import segment_params as segment_params
from vtcm_jax.shape.segmentation import segment_views as segment_views
from vtcm_jax.shape.segmentation import views_centre as views_centre
