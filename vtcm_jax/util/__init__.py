"""Helpers shared by every family: padding to fixed capacities, the device batch axis, and the
compiled programs' caches.

* :mod:`~vtcm_jax.util.padding`: the one capacity rule (powers of two) and the padding helpers;
* :mod:`~vtcm_jax.util.sharding`: a batch axis split over devices and hosts;
* :mod:`~vtcm_jax.util.cpu_flags`: the XLA flag that keeps the CPU runtime from wedging;
* :mod:`~vtcm_jax.util.compile_cache`: JAX's persistent compilation cache and ``jit``, whose
  programs a later ``vtcm`` process loads without tracing them;
* :mod:`~vtcm_jax.util.ahead`: programs compiled in background threads ahead of their first call.
"""

from vtcm_jax.util import ahead as ahead
from vtcm_jax.util import compile_cache as compile_cache
from vtcm_jax.util import cpu_flags as cpu_flags
from vtcm_jax.util import padding as padding
from vtcm_jax.util import sharding as sharding
from vtcm_jax.util.ahead import ENV_AHEAD as ENV_AHEAD
from vtcm_jax.util.ahead import MIN_CPUS_AHEAD as MIN_CPUS_AHEAD
from vtcm_jax.util.ahead import ahead_enabled as ahead_enabled
from vtcm_jax.util.ahead import ahead_wanted as ahead_wanted
from vtcm_jax.util.ahead import compile_ahead as compile_ahead
from vtcm_jax.util.ahead import drop_ahead as drop_ahead
from vtcm_jax.util.ahead import wait_ahead as wait_ahead
from vtcm_jax.util.ahead import wait_for as wait_for
from vtcm_jax.util.compile_cache import ENV_DIR as ENV_DIR
from vtcm_jax.util.compile_cache import ENV_OFF as ENV_OFF
from vtcm_jax.util.compile_cache import cache_dir as cache_dir
from vtcm_jax.util.compile_cache import disable_programs as disable_programs
from vtcm_jax.util.compile_cache import enable as enable
from vtcm_jax.util.compile_cache import jit as jit
from vtcm_jax.util.cpu_flags import NO_WEDGE_FLAG as NO_WEDGE_FLAG
from vtcm_jax.util.cpu_flags import avoid_cpu_wedge as avoid_cpu_wedge
from vtcm_jax.util.padding import MIN_CAPACITY as MIN_CAPACITY
from vtcm_jax.util.padding import capacity as capacity
from vtcm_jax.util.padding import fixed_size_cloud as fixed_size_cloud
from vtcm_jax.util.padding import next_pow2 as next_pow2
from vtcm_jax.util.padding import pad_leading as pad_leading
from vtcm_jax.util.padding import pad_to_multiple as pad_to_multiple
from vtcm_jax.util.padding import stack_rows as stack_rows
from vtcm_jax.util.sharding import AXIS as AXIS
from vtcm_jax.util.sharding import batch_mesh as batch_mesh
from vtcm_jax.util.sharding import initialize_distributed as initialize_distributed
from vtcm_jax.util.sharding import map_sharded as map_sharded
from vtcm_jax.util.sharding import replicate as replicate
from vtcm_jax.util.sharding import shard_batch as shard_batch
