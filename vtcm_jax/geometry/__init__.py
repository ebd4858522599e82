"""Geometry (pure JAX, no host code): superquadrics, pinhole cameras and planar rotations.

* :mod:`~vtcm_jax.geometry.superquadric`: implicit function (log space), radial distance,
  normals, volume, area, footprint, friction moment, sampling, trimesh export;
* :mod:`~vtcm_jax.geometry.camera`: OpenCV pinhole cameras, the default Zed2i-like rig;
* :mod:`~vtcm_jax.geometry.rotations`: yaw matrices, 2-D rotations, angle wrapping, ZYX Euler.
"""

from vtcm_jax.geometry import camera as camera
from vtcm_jax.geometry import rotations as rotations
from vtcm_jax.geometry import superquadric as superquadric
from vtcm_jax.geometry.camera import OBS_EYE as OBS_EYE
from vtcm_jax.geometry.camera import OBS_TARGET as OBS_TARGET
from vtcm_jax.geometry.camera import ZED2I_K as ZED2I_K
from vtcm_jax.geometry.camera import Camera as Camera
from vtcm_jax.geometry.camera import backproject_depth as backproject_depth
from vtcm_jax.geometry.camera import capsule_silhouette as capsule_silhouette
from vtcm_jax.geometry.camera import crop_intrinsics as crop_intrinsics
from vtcm_jax.geometry.camera import initial_view_cameras as initial_view_cameras
from vtcm_jax.geometry.camera import intrinsics as intrinsics
from vtcm_jax.geometry.camera import look_at as look_at
from vtcm_jax.geometry.camera import make_camera as make_camera
from vtcm_jax.geometry.camera import observation_camera as observation_camera
from vtcm_jax.geometry.camera import pixel_rays as pixel_rays
from vtcm_jax.geometry.camera import project as project
from vtcm_jax.geometry.camera import stack_cameras as stack_cameras
from vtcm_jax.geometry.rotations import euler_zyx as euler_zyx
from vtcm_jax.geometry.rotations import matrix_to_euler_zyx as matrix_to_euler_zyx
from vtcm_jax.geometry.rotations import wrap_angle as wrap_angle
from vtcm_jax.geometry.rotations import yaw_matrix as yaw_matrix
from vtcm_jax.geometry.rotations import yaw_quat as yaw_quat
from vtcm_jax.geometry.superquadric import EPS_MAX as EPS_MAX
from vtcm_jax.geometry.superquadric import EPS_MIN as EPS_MIN
from vtcm_jax.geometry.superquadric import area_ems as area_ems
from vtcm_jax.geometry.superquadric import canonical as canonical
from vtcm_jax.geometry.superquadric import clamp_eps as clamp_eps
from vtcm_jax.geometry.superquadric import cross_section as cross_section
from vtcm_jax.geometry.superquadric import dual_scale as dual_scale
from vtcm_jax.geometry.superquadric import footprint_implicit as footprint_implicit
from vtcm_jax.geometry.superquadric import footprint_log_implicit as footprint_log_implicit
from vtcm_jax.geometry.superquadric import footprint_normal as footprint_normal
from vtcm_jax.geometry.superquadric import footprint_project as footprint_project
from vtcm_jax.geometry.superquadric import footprint_radius as footprint_radius
from vtcm_jax.geometry.superquadric import friction_moment_ratio as friction_moment_ratio
from vtcm_jax.geometry.superquadric import implicit as implicit
from vtcm_jax.geometry.superquadric import log_implicit as log_implicit
from vtcm_jax.geometry.superquadric import normal as normal
from vtcm_jax.geometry.superquadric import radial_distance as radial_distance
from vtcm_jax.geometry.superquadric import sample_footprint_boundary as sample_footprint_boundary
from vtcm_jax.geometry.superquadric import sample_surface as sample_surface
from vtcm_jax.geometry.superquadric import signed_pow as signed_pow
from vtcm_jax.geometry.superquadric import surface_area as surface_area
from vtcm_jax.geometry.superquadric import surface_grid as surface_grid
from vtcm_jax.geometry.superquadric import surface_point as surface_point
from vtcm_jax.geometry.superquadric import to_mesh as to_mesh
from vtcm_jax.geometry.superquadric import volume as volume
