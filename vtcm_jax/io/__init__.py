"""The host boundary for files: interaction logs, point clouds, priors and atomic writes.

* :mod:`~vtcm_jax.io.logs`: the HDF5 interaction schema, declared once as a table of fields,
  with the writer, the validating reader and the schema document derived from it;
* :mod:`~vtcm_jax.io.clouds`: point-cloud loading, back-projection, fusion, table removal,
  validation, padding and subsampling;
* :mod:`~vtcm_jax.io.priors`: mass priors for re-estimation (flat, CM-GP datasets);
* :mod:`~vtcm_jax.io.files`: atomic writes honouring the umask, ``--out`` checks, XDG folders;
* :mod:`~vtcm_jax.io.slab`: rows that reader processes hand over on the RAM disk.
"""

from vtcm_jax.io import clouds as clouds
from vtcm_jax.io import files as files
from vtcm_jax.io import logs as logs
from vtcm_jax.io import priors as priors
from vtcm_jax.io import slab as slab
from vtcm_jax.io.clouds import CLOUD_SUFFIXES as CLOUD_SUFFIXES
from vtcm_jax.io.clouds import EXTENT_RANGE as EXTENT_RANGE
from vtcm_jax.io.clouds import MAX_COORD as MAX_COORD
from vtcm_jax.io.clouds import MESH_SAMPLES as MESH_SAMPLES
from vtcm_jax.io.clouds import MIN_POINTS as MIN_POINTS
from vtcm_jax.io.clouds import RANK_PROBLEMS as RANK_PROBLEMS
from vtcm_jax.io.clouds import SUBSAMPLE_SEED as SUBSAMPLE_SEED
from vtcm_jax.io.clouds import depth_to_points as depth_to_points
from vtcm_jax.io.clouds import fuse_views as fuse_views
from vtcm_jax.io.clouds import has_cloud_suffix as has_cloud_suffix
from vtcm_jax.io.clouds import is_cloud_file as is_cloud_file
from vtcm_jax.io.clouds import load_cloud as load_cloud
from vtcm_jax.io.clouds import pad_clouds as pad_clouds
from vtcm_jax.io.clouds import rank_codes as rank_codes
from vtcm_jax.io.clouds import remove_table as remove_table
from vtcm_jax.io.clouds import subsample as subsample
from vtcm_jax.io.clouds import subsample_keys as subsample_keys
from vtcm_jax.io.clouds import unit_warning as unit_warning
from vtcm_jax.io.clouds import validate_cloud as validate_cloud
from vtcm_jax.io.files import NAME_MAX as NAME_MAX
from vtcm_jax.io.files import atomic_write as atomic_write
from vtcm_jax.io.files import bench_results_dir as bench_results_dir
from vtcm_jax.io.files import check_output_dir as check_output_dir
from vtcm_jax.io.files import check_output_file as check_output_file
from vtcm_jax.io.files import current_umask as current_umask
from vtcm_jax.io.files import file_problem as file_problem
from vtcm_jax.io.files import json_lines as json_lines
from vtcm_jax.io.files import write_json_atomic as write_json_atomic
from vtcm_jax.io.files import xdg_dir as xdg_dir
from vtcm_jax.io.logs import CAMERA_FIELDS as CAMERA_FIELDS
from vtcm_jax.io.logs import CAMERA_NAMES as CAMERA_NAMES
from vtcm_jax.io.logs import DEFAULT_PUSHER_RADIUS as DEFAULT_PUSHER_RADIUS
from vtcm_jax.io.logs import FIELDS as FIELDS
from vtcm_jax.io.logs import MAX_DATASET_BYTES as MAX_DATASET_BYTES
from vtcm_jax.io.logs import MAX_DT as MAX_DT
from vtcm_jax.io.logs import MAX_FORCE as MAX_FORCE
from vtcm_jax.io.logs import MAX_FRICTION as MAX_FRICTION
from vtcm_jax.io.logs import MAX_SPEED as MAX_SPEED
from vtcm_jax.io.logs import PERCEPTION as PERCEPTION
from vtcm_jax.io.logs import READABLE_VERSIONS as READABLE_VERSIONS
from vtcm_jax.io.logs import RETREAT_GAP as RETREAT_GAP
from vtcm_jax.io.logs import ROBOT_JOINTS as ROBOT_JOINTS
from vtcm_jax.io.logs import ROBOTS as ROBOTS
from vtcm_jax.io.logs import SCHEMA_VERSION as SCHEMA_VERSION
from vtcm_jax.io.logs import SIMULATORS as SIMULATORS
from vtcm_jax.io.logs import SPEED_TOLERANCE as SPEED_TOLERANCE
from vtcm_jax.io.logs import TIME_TOLERANCE as TIME_TOLERANCE
from vtcm_jax.io.logs import UNIT_TOLERANCE as UNIT_TOLERANCE
from vtcm_jax.io.logs import CameraRecord as CameraRecord
from vtcm_jax.io.logs import Field as Field
from vtcm_jax.io.logs import Interaction as Interaction
from vtcm_jax.io.logs import read_interaction as read_interaction
from vtcm_jax.io.logs import read_settings as read_settings
from vtcm_jax.io.logs import schema_table as schema_table
from vtcm_jax.io.logs import validate_interaction as validate_interaction
from vtcm_jax.io.logs import write_interaction as write_interaction
from vtcm_jax.io.priors import FLAT as FLAT
from vtcm_jax.io.priors import MASS_RANGE as MASS_RANGE
from vtcm_jax.io.priors import Prior as Prior
from vtcm_jax.io.priors import load_prior as load_prior
from vtcm_jax.io.priors import save_gp_dataset as save_gp_dataset
from vtcm_jax.io.slab import SLAB_DIR as SLAB_DIR
from vtcm_jax.io.slab import SLAB_PREFIX as SLAB_PREFIX
from vtcm_jax.io.slab import Slab as Slab
from vtcm_jax.io.slab import create_slab as create_slab
from vtcm_jax.io.slab import read_slab as read_slab
from vtcm_jax.io.slab import remove_slab as remove_slab
from vtcm_jax.io.slab import remove_stale_slabs as remove_stale_slabs
from vtcm_jax.io.slab import write_slab_row as write_slab_row
