"""Batch re-estimation of logged interactions (``vtcm estimate``).

Each log (:mod:`vtcm_jax.io.logs`) is turned into the filter's inputs: its initial cloud PC_0 is
fitted with EMS (one batched call per chunk), the fitted superquadric and pose give the push
model and the renderer's reference pose, the measured pusher path gives the contact path, and
the logged images and forces the observations (tared by the log's zero-load approach readings
when it has them; the pixels that the pad and, in a robot log, the arm cover are masked). A log
whose ``view_depth`` holds the raw whole-scene views (``perception = realistic``) is segmented
here (:func:`vtcm_jax.shape.segmentation.object_cloud`, keyed by the log's id) and that cloud,
outliers and all, is fitted; an oracle log's logged cloud is used as it is. The dual filter then
runs on the whole chunk as one jitted, vmapped call
(:func:`vtcm_jax.filter.estimator.estimate_batch`); chunks have a fixed size (the last is
padded), so every chunk reuses one compiled program, and with several devices the chunk's batch
axis is sharded over them (:mod:`vtcm_jax.util.sharding`).

Priors on mass: ``flat`` (the paper's N(0.5, 0.25^2)), a CM-GP (:mod:`vtcm_jax.cmgp`) fitted to
a dataset of (shape, mass) pairs, or one fixed Gaussian.

Nothing is lost and nothing is silent: results are keyed by stable ids (the path relative to the
inputs' common folder, :func:`stable_ids`; colliding ids are reported), each log's PRNG key is
derived from its file stem and the seed (:func:`log_key`), so a result does not depend on its
batch mates, its chunk or the folder names of the command line, and the settings (prior, seed,
C, filter options and noise, version) are stored with the results: a resume with other settings
is refused (:func:`open_results`). A bad log is reported by name, recorded under ``errors``, and
the batch goes on.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from typing import NamedTuple

import h5py
import jax
import jax.numpy as jnp
import numpy as np

from vtcm_jax import filter as F
from vtcm_jax.errors import InputError
from vtcm_jax.filter.estimator import estimate_batch, models_from_logs
from vtcm_jax.io import slab as io_slab
from vtcm_jax.io.clouds import pad_clouds, unit_warning, validate_cloud
from vtcm_jax.io.files import check_output_file, write_json_atomic
from vtcm_jax.io.logs import MAX_DATASET_BYTES, read_interaction
from vtcm_jax.io.priors import Prior
from vtcm_jax.shape import fit_superquadrics
from vtcm_jax.shape.segmentation import object_cloud
from vtcm_jax.sim import robots
from vtcm_jax.util import ahead, sharding
from vtcm_jax.util.padding import fixed_size_cloud, pad_leading
from vtcm_jax.version import __version__

__all__ = ["stable_ids", "run_settings", "open_results", "log_key", "build_inputs",
           "reestimate"]

CLOUD_POINTS = 2048  # PC_0 capacity for the renderer (subsampled / padded with a mask)
LOG_SUFFIXES = (".h5", ".hdf5")


# ----------------------------------------------------------------------------- ids, settings
def _strip_suffix(p: str) -> str:
    for s in LOG_SUFFIXES:
        if p.lower().endswith(s):
            return p[: -len(s)]
    return p


def stable_ids(paths: Iterable[str], root: str | None = None):
    """Stable result ids for log files: the path relative to ``root`` (default: the common
    folder of all the files), without the .h5/.hdf5 suffix, with "/" separators; so
    ``a/x-0.h5`` and ``b/x-0.h5`` get ids ``a/x-0`` and ``b/x-0``, and an id does not depend on
    which other files are in the batch. ``root`` is used only if every file lies under it.

    Returns ``(root, items, collisions, repeats)``: ``items`` the ``(id, path)`` pairs in input
    order, one per id; ``collisions`` ``(key, path, id, first_path)`` for a file whose id is
    taken by another file (``key``: its relative path with the suffix, unique); ``repeats`` the
    paths that name a file already listed (estimated once)."""
    paths = list(paths)
    absp = [os.path.abspath(p) for p in paths]
    if not paths:
        return root, [], [], []
    common = os.path.commonpath([os.path.dirname(a) for a in absp])
    if root is None or os.path.commonpath([common, root]) != root:
        root = common
    items, collisions, repeats, seen, real = [], [], [], {}, set()
    for p, a in zip(paths, absp, strict=True):
        r = os.path.realpath(a)
        if r in real:
            repeats.append(p)
            continue
        real.add(r)
        rel = os.path.relpath(a, root).replace(os.sep, "/")
        rid = _strip_suffix(rel)
        if rid in seen:
            collisions.append((rel, p, rid, seen[rid]))
            continue
        seen[rid] = p
        items.append((rid, p))
    return root, items, collisions, repeats


def id_hash(rid: str) -> int:
    """A 32-bit hash of a result id's last part, the log's file stem (SHA-256, so it is the same
    in every process). Only the stem: an id is the path relative to the folder the inputs share,
    so ``a/x`` in one command line is ``x`` in another, and the same log must get the same
    numbers."""
    return int.from_bytes(hashlib.sha256(rid.rsplit("/", 1)[-1].encode()).digest()[:4], "little")


def log_key(seed: int, rid: str):
    """The PRNG key of one log: ``fold_in(PRNGKey(seed), id_hash(id))``. A result depends on
    its file stem and the seed only, never on its batch mates, its chunk or how the command line
    names its folder."""
    return jax.random.fold_in(jax.random.PRNGKey(seed), id_hash(rid))


def log_keys(seed: int, rids: list[str]):
    """:func:`log_key` of many logs ``[B, 2]``: one vmapped fold, not a device call per log."""
    hashes = np.array([id_hash(r) for r in rids], np.uint32)
    return jax.vmap(jax.random.fold_in, (None, 0))(jax.random.PRNGKey(seed), hashes)


def run_settings(prior: Prior, *, seed: int, options: F.FilterOptions, params: F.FilterParams,
                 n_points: int = CLOUD_POINTS) -> dict:
    """Everything a result depends on besides the log: recorded in the results file, and a
    resume with other settings is refused (:func:`open_results`)."""
    s = {
        "version": __version__,
        "prior": prior.describe(),
        "seed": int(seed),
        "sigma_points": int(options.n_sigma),
        "filter_options": {k: v for k, v in options._asdict().items() if k != "n_sigma"},
        "noise": {k: np.asarray(v, np.float64).tolist() for k, v in params._asdict().items()},
        "cloud_points": int(n_points),
    }
    return json.loads(json.dumps(s))  # as it reads back from the file


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def settings_diff(old: dict, new: dict) -> str:
    """A short text of what differs, e.g. ``seed 0 -> 1, sigma_points 100 -> 32``."""
    a, b = _flat(old), _flat(new)
    keys = sorted(set(a) | set(b), key=lambda k: (k not in a or k not in b, k))  # changed first
    diffs = [f"{k} {a.get(k, '(none)')} -> {b.get(k, '(none)')}" for k in keys
             if a.get(k) != b.get(k)]
    text = ", ".join(diffs[:4]) + (f" and {len(diffs) - 4} more" if len(diffs) > 4 else "")
    return text if len(text) < 300 else text[:297] + "..."


def open_results(out: str | None, settings: dict, *, force: bool = False) -> dict:
    """The results document to resume from, checked before any work: ``out`` must be writable,
    and an existing ``out`` must be a results file of this command made with the same
    ``settings`` (with ``force``, one made with other settings is started afresh). Raises
    :class:`InputError` (``--out: ...``)."""
    fresh = {"settings": settings, "root": None, "results": {}, "errors": {}}
    if out is None:
        return fresh
    check_output_file(out, "--out")
    if not os.path.exists(out):
        return fresh
    try:
        with open(out, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        raise InputError(f"--out: {out} exists but is not a JSON results file; move it away "
                         "or choose another --out") from None
    shape_ok = (isinstance(doc, dict) and isinstance(doc.get("results", {}), dict)
                and isinstance(doc.get("errors", {}), dict)
                and isinstance(doc.get("settings", {}), dict)
                and all(isinstance(r, dict) and "mass_mean" in r
                        for r in doc.get("results", {}).values()))
    if not shape_ok or not ({"results", "errors", "settings"} & set(doc)):
        raise InputError(f"--out: {out} is not a results file of vtcm estimate (expected "
                         '{"settings": ..., "results": {...}, "errors": {...}}); move it away')
    doc.setdefault("results", {})
    doc.setdefault("errors", {})
    old = doc.get("settings")
    if old != settings and (old is not None or doc["results"]):
        if force:
            return fresh
        why = ("holds results without recorded settings" if old is None else
               f"was made with other settings ({settings_diff(old, settings)})")
        raise InputError(f"--out: {out} {why}; pass --force to discard its results, or "
                         "choose another --out")
    doc["settings"] = settings
    doc.setdefault("root", None)
    return doc


def build_inputs(
    inters: list,
    fits,
    prior: Prior,
    *,
    n_points: int = CLOUD_POINTS,
    seed: int = 0,
    pusher_radius: float | None = None,
    ids: list[str] | None = None,
    base_obs: list | None = None,
):
    """Filter inputs ``(priors, observations, models, betas)`` for logged interactions, batched.

    ``fits`` is the batched :class:`vtcm_jax.shape.SuperquadricFit` of their clouds. The contact
    path is the logged pusher centre advanced by the pusher radius (m; default: each log's
    ``pusher_radius``) along the push direction (the front of the finger pad touches the object).
    A cloud larger than ``n_points`` is subsampled with a generator seeded by ``seed`` and the
    log's id (``ids``, default its index), so the choice does not depend on the batch mates.
    ``base_obs``: per log, its unmasked host observations, offline tare, if already made (the
    reader's, :func:`_read_checked`; the logs' ``images`` are then not needed).
    """
    ids = [str(i) for i in range(len(inters))] if ids is None else ids
    priors, models, betas = _log_models(inters, fits, prior, n_points=n_points, seed=seed,
                                        pusher_radius=pusher_radius, ids=ids)
    obss = _log_observations(inters, base_obs)
    return jax.tree.map(jnp.asarray, priors), jax.tree.map(jnp.asarray, obss), models, betas


def _log_models(inters, fits, prior, *, n_points, seed, pusher_radius, ids):
    """:func:`build_inputs`' ``(priors (host), models, betas)``: what depends on the fits."""
    betas = np.asarray(fits.beta)
    pose0 = np.stack([np.asarray(fits.translation)[:, 0], np.asarray(fits.translation)[:, 1],
                      np.asarray(fits.yaw)], 1).astype(np.float32)
    mean, var = prior.for_shapes(betas)
    clouds, cmasks = zip(*(fixed_size_cloud(it.cloud, n_points,
                                  np.random.default_rng([int(seed), id_hash(rid)]))
                           for it, rid in zip(inters, ids, strict=True)), strict=True)
    models = F.touch_start(models_from_logs(inters, betas, pose0, np.stack(clouds),
                                            np.stack(cmasks), pusher_radius=pusher_radius), pose0)
    return F.make_priors(pose0, mean, var), models, betas


def _log_observations(inters, base_obs=None, arm=None, occlusion=True):
    """:func:`build_inputs`' observations (host): what does not depend on the fits. ``arm``:
    the logs' :func:`_arm_mask` if already made."""
    arm = [_arm_mask(it) for it in inters] if arm is None else arm
    # re-estimation comes after the push: the offset is interpolated between both windows
    return F.observations_from_logs(inters, more_occluded=arm, offline=True, base=base_obs,
                                    occlusion=occlusion)


def _arm_mask(it):
    """The pixels a robot log's arm hides from the camera, from its joint path ``[T, H, W]``
    (None for a log without an arm)."""
    if not np.asarray(it.robot_joints).size:
        return None
    return robots.arm_masks(it.robot_joints[1:], it.cameras["observation"].to_camera())


class _PlaceholderFits(NamedTuple):
    """What :func:`_log_models` reads of a fit, for compiling the filter before the fit ends."""
    beta: np.ndarray  # [B, 5]
    translation: np.ndarray  # [B, 3]
    yaw: np.ndarray  # [B]


def _placeholder_fits(n: int) -> _PlaceholderFits:
    box = np.array([0.05, 0.05, 0.05, 1.0, 1.0], np.float32)  # a 10 cm cube at the origin
    return _PlaceholderFits(np.tile(box, (n, 1)), np.zeros((n, 3), np.float32),
                            np.zeros(n, np.float32))


def _check_cloud(cloud, path: str) -> list[str]:
    """Schema checks of a log's cloud (InputError naming the file and the field) and its
    non-fatal warnings."""
    name = f"{path}: /initial_views/cloud"
    validate_cloud(cloud, name=name)
    msg = unit_warning(cloud, name=name)
    return [msg] if msg else []


def _check_log(it, path: str, warn: Callable[[str], None], key=None):
    """The checks of a read log (:func:`_read_checked`) that need this process: the robot
    models of a robot log, and a realistic log's cloud, replaced by the segmentation of its
    raw views (``key``: the segmentation's PRNG key, default ``PRNGKey(0)``), a robot log's
    after its self-filter (:func:`vtcm_jax.sim.robots.realistic_cloud`), then checked.
    InputError names the file and the field."""
    robot = np.asarray(it.robot_joints).size > 0
    if robot:
        try:
            robots.asset_dir()  # the robot models mask the arm (here and in build_inputs)
        except InputError as e:
            raise InputError(f"{path}: /steps/robot_joints: {e}") from None
    if it.perception == "realistic":
        cams = [it.cameras[n].to_camera() for n in ("view0", "view1", "view2")]
        key = jax.random.PRNGKey(0) if key is None else key
        if robot:  # the arms are in the views: the robot's self-filter first
            cloud = robots.realistic_cloud(it.view_depth, it.robot_joints[0], cams, key,
                                           n_points=CLOUD_POINTS)
        else:
            cloud = object_cloud(cams, it.view_depth, key, n_points=CLOUD_POINTS)
        it = it._replace(cloud=cloud)
        for msg in _check_cloud(it.cloud, path):
            warn(msg)
    return it


def reestimate(
    paths: Iterable[str],
    *,
    prior: Prior,
    out: str | None = None,
    chunk: int = 32,
    seed: int = 0,
    params: F.FilterParams | None = None,
    options: F.FilterOptions = F.FilterOptions(),
    force: bool = False,
    on_start: Callable[[int, int], None] | None = None,
    progress: Callable[[int], None] | None = None,
    on_error: Callable[[str, str], None] | None = None,
    on_warning: Callable[[str], None] | None = None,
    read_workers: int | None = None,
    timings: dict | None = None,
) -> dict:
    """Re-estimate every log in ``paths``; results keyed by stable id (:func:`stable_ids`).

    The document (written to ``out`` atomically after every chunk) is
    ``{"settings": run_settings(...), "root": folder the ids are relative to,
    "results": {id: record}, "errors": {id: message}}``. Resumable: ids already in ``out`` are
    skipped, if ``out`` was made with the same settings (otherwise InputError before any work,
    unless ``force``: then its results are discarded). Every log gets its own PRNG key
    (:func:`log_key`), so a result does not depend on batch mates or chunking.

    A file that cannot be read, fails the schema's physical checks, or on which the filter
    diverges is reported once through ``on_error(path, message)`` and recorded under
    ``"errors"``; so is a file whose id another file already has. The batch goes on, and the
    results of the other files are kept. ``on_start(total, done)`` is called once the checks
    have passed (``done``: logs already in ``out``), ``progress(n)`` after each chunk with its
    number of logs. ``on_warning(msg)`` gets non-fatal notes (a repeated file, an odd cloud
    extent, an unhealthy filter run).

    The next chunk's logs are read in ``read_workers`` processes (None: one per CPU, up to 16,
    when there is more than one chunk or 128+ logs; 0: all in this process) while this chunk
    runs, and each chunk's results are written while the next one runs.

    ``timings``: if given, a dict into which the seconds this process spends on each stage are
    summed (``open``, ``wait_read``, ``check``, ``fit``, ``pack``, ``wait_compile``, ``filter``,
    ``record``, ``wait_write``; a stage's time elsewhere, such as reading ahead, is not in it).
    """
    clock = _Clock(timings)
    clock.start("open")  # the settings, ids and results file; the readers and the filter started
    params = F.default_params() if params is None else params
    warn = on_warning or (lambda msg: None)
    settings = run_settings(prior, seed=seed, options=options, params=params)
    doc = open_results(out, settings, force=force)
    paths = list(paths)
    root, items, collisions, repeats = stable_ids(paths, root=doc["root"])
    if doc["results"] and doc["root"] not in (None, root):
        if not force:
            raise InputError(f"--out: {out} holds results for logs under {doc['root']}, and "
                             "these inputs are not all under it; pass --force to discard its "
                             "results, or choose another --out")
        doc.update(results={}, errors={})
    doc["root"] = root

    def fail(key, path, msg):
        msg = msg if msg.startswith(path) else f"{path}: {msg}"
        doc["errors"][key] = msg
        if on_error:
            on_error(path, msg)

    for p in repeats:
        warn(f"{p}: given more than once; estimated once")
    for key, p, rid, first in collisions:
        fail(key, p, f"{p}: id {rid!r} is also the id of {first}; rename one of them")
    todo = [(rid, p) for rid, p in items if rid not in doc["results"]]
    if on_start:
        on_start(len(items), len(items) - len(todo))
    chunks = [todo[c0 : c0 + chunk] for c0 in range(0, len(todo), chunk)]
    memo: dict = {}  # each record's JSON text, encoded once (records never change once in)
    with _Reader(read_workers, len(chunks), len(todo)) as reader, \
            ThreadPoolExecutor(1) as writer:
        # the first chunk is queued first, then the next ones (two ahead, so the readers never
        # wait for the filter), which read while the first is estimated
        first = reader.first(chunks[0]) if chunks else None
        pending = [reader.submit(c) for c in chunks[1:1 + _AHEAD]]
        if chunks:  # the group of the first log: padded to the chunk in a run of several
            _filter_ahead(chunks[0][0], chunk if len(chunks) > 1 else len(chunks[0]), prior,
                          params, options, chunk, seed)
        clock.stop()
        with clock("wait_read"):
            loaded = first.result() if chunks else []
        written = None
        for i in range(len(chunks)):
            if i > 0:
                with clock("wait_read"):
                    loaded = pending.pop(0).result()
                pending += [reader.submit(c) for c in chunks[i + _AHEAD : i + _AHEAD + 1]]
            clock.start("check")
            batch = []
            for (rid, p), (it, obs, notes, err) in zip(chunks[i], loaded, strict=True):
                doc["errors"].pop(rid, None)  # retried now
                try:
                    if err is not None:
                        raise InputError(err)
                    for msg in notes:
                        warn(msg)
                    # the segmentation's key (a device call: only for the logs that need it)
                    k_seg = (jax.random.fold_in(log_key(seed, rid), 1)
                             if it.perception == "realistic" else None)
                    batch.append((rid, p, _check_log(it, p, warn, k_seg), obs))
                except InputError as e:
                    fail(rid, p, str(e))
            clock.stop()
            groups: dict = {}
            for b in batch:  # same step count and image size share one program
                cam = b[2].cameras["observation"]
                groups.setdefault((b[3].vision.shape, cam.height, cam.width), []).append(b)
            for group in groups.values():
                _run_group(group, prior, params, options, chunk, seed, doc, fail, warn,
                           whole=len(chunks) > 1, clock=clock)
            if out:  # written while the next chunk runs; results are never changed once in
                if written is not None:
                    with clock("wait_write"):
                        written.result()
                snap = {**doc, "results": dict(doc["results"]), "errors": dict(doc["errors"])}
                written = writer.submit(write_json_atomic, out, snap, memo)
            if progress:
                progress(len(chunks[i]))
        if written is not None:
            with clock("wait_write"):
                written.result()
    return doc


class _Clock:
    """Sums the seconds of named stages into ``timings`` (a dict; None: times nothing).
    ``with clock(name):`` times a block; ``start(name)`` ends the stage running and starts
    ``name``; ``stop()`` ends it."""

    def __init__(self, timings: dict | None):
        self.timings, self.name, self.t0 = timings, None, 0.0

    def start(self, name: str | None):
        if self.timings is None:
            return
        now = time.perf_counter()
        if self.name is not None:
            self.timings[self.name] = self.timings.get(self.name, 0.0) + now - self.t0
        self.name, self.t0 = name, now

    def stop(self):
        self.start(None)

    @contextlib.contextmanager
    def __call__(self, name: str):
        self.start(name)
        try:
            yield
        finally:
            self.stop()


def _read_checked(path: str):
    """One log read and checked (in a reader process or here, NumPy only): ``(interaction
    without its images, its unmasked host observations with the offline tare, warnings, None)``,
    or ``(None, None, [], error message)``. The observations are what the filter reads of the
    images, so the images are not sent twice; the checks that need this process follow in
    :func:`_check_log`."""
    try:
        it = read_interaction(path)
        try:
            obs = F.unmasked_observations(it, offline=True)
        except InputError as e:
            raise InputError(f"{path}: {e}") from None
        if it.perception == "realistic":  # segmented and checked in this process
            return it._replace(images=None), obs, [], None
        # only a realistic log's raw views are needed beyond this point
        return it._replace(images=None, view_depth=None), obs, _check_cloud(it.cloud, path), None
    except InputError as e:
        return None, None, [], str(e)


def _read_into(path: str, slab, slot: int):
    """:func:`_read_checked` in a reader process, with the log's observation images written to
    row ``slot`` of the chunk's ``slab`` (:mod:`vtcm_jax.io.slab`) and replaced by ``slot``
    in what is returned, so they do not pass through the pipe; a log whose images do not fit
    the row returns them itself."""
    it, obs, notes, err = _read_checked(path)
    if obs is not None and slab is not None and io_slab.write_slab_row(slab, slot, obs.vision):
        obs = obs._replace(vision=slot)
    return it, obs, notes, err


def _vision_shape(path: str):
    """``(T, H W)`` of a log's observation images (what a slab row holds), or None (also for
    a declared size the reader would refuse: no slab is reserved for it)."""
    try:
        with h5py.File(path, "r") as f:
            T, H, W = f["/steps/images"].shape
        return (T, H * W) if T * H * W * 4 <= MAX_DATASET_BYTES else None
    except Exception:  # noqa: BLE001 - any unreadable log: no slab, _read_checked reports it
        return None


def _exit_with_parent(parent: int, period: float = 0.5) -> None:
    """Worker initializer: end this reader process when its parent is gone (a killed ``vtcm
    estimate`` would otherwise leave its workers waiting on their task queue for ever: each
    holds both ends of the queue's pipe, so it never sees end-of-file)."""
    import signal
    import threading
    import time

    # Ctrl-C reaches the whole process group: the parent stops the work and the pool, and a
    # worker that took it too would only print a traceback of its own
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch():
        while os.getppid() == parent:
            time.sleep(period)
        os._exit(0)

    threading.Thread(target=watch, daemon=True).start()


_POOLS: dict[int, ProcessPoolExecutor] = {}  # reader pools by size (shut down at exit)
_AHEAD = 2  # chunks read ahead of the one being estimated
_MANY = 128  # logs worth reader processes: more take longer to read here than workers to start


class _Reader:
    """Reads the logs of a chunk, ahead of the filter, in worker processes (h5py holds one
    global lock, so threads would not read in parallel). A small first chunk is read in this
    process while the workers start, unless they are running already (a pool kept from an
    earlier call); a small batch reads everything here. ``workers``: None = one per CPU (at
    most 16), 0 = no worker processes."""

    def __init__(self, workers: int | None, n_chunks: int, n_logs: int):
        if workers is None:
            workers = min(os.cpu_count() or 1, 16) if (n_chunks > 1 or n_logs >= _MANY) else 0
        self.workers = workers
        self.pool = None
        self.warm = workers in _POOLS and not getattr(_POOLS[workers], "_broken", False)
        self.shape = None  # a slab row's shape, from the first log read by the workers
        self.slabs: list = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for slab in self.slabs:  # those of chunks not read back (a failed run)
            io_slab.remove_slab(slab)
        if self.pool is not None and exc[0] is not None:  # a failed run: start afresh next time
            _POOLS.pop(self.workers, None)
            self.pool.shutdown(wait=True, cancel_futures=True)

    def _pool(self):
        """The process's reader pool of this size, kept between calls: a spawned worker imports
        the package (seconds), which a warm re-estimation should not pay again."""
        if self.pool is None:
            pool = _POOLS.get(self.workers)
            if pool is None or getattr(pool, "_broken", False):
                import multiprocessing

                pool = ProcessPoolExecutor(self.workers,
                                           mp_context=multiprocessing.get_context("spawn"),
                                           initializer=_exit_with_parent,
                                           initargs=(os.getpid(),))
                _POOLS[self.workers] = pool
            self.pool = pool
        return self.pool

    def submit(self, items):
        """A future of the chunk's ``_read_checked`` results, in order."""
        if not self.workers:
            fut: Future = Future()
            fut.set_result(self.read_here(items, local=True))
            return fut
        paths = [p for _, p in items]
        size = max(1, len(paths) // (4 * self.workers))
        if self.shape is None:  # (a log that cannot tell: the next chunk's first asks again)
            self.shape = _vision_shape(paths[0])
        slab = io_slab.create_slab((len(paths), *self.shape)) if self.shape else None
        if slab is not None:
            self.slabs.append(slab)
        return _Gather(self._pool().map(_read_into, paths, [slab] * len(paths),
                                        range(len(paths)), chunksize=size), slab)

    def first(self, items):
        """A future-like of the first chunk's ``_read_checked`` results: queued to the workers
        if they are running or the chunk is large, else read in this process when its
        ``result()`` is asked for (after the next chunks are queued, so the workers start
        meanwhile)."""
        if self.workers and (self.warm or len(items) >= _MANY):
            return self.submit(items)
        return _Here(items)

    def read_here(self, items, local: bool = False):
        """The chunk's ``_read_checked`` results, now: by the workers if they are running or
        the chunk is large, else in this process."""
        return (self.first(items) if not local else _Here(items)).result()


class _Here:
    """A chunk read in this process when its ``result()`` is asked for."""

    def __init__(self, items):
        self.items = items

    def result(self):
        return [_read_checked(p) for _, p in self.items]


class _Gather:
    """``result()`` of a ``ProcessPoolExecutor.map`` iterator of :func:`_read_into`, as a list
    of :func:`_read_checked` results (the images taken from the ``slab``)."""

    def __init__(self, it, slab=None):
        self.it, self.slab = it, slab

    def result(self):
        out = list(self.it)
        if self.slab is None:
            return out
        rows = io_slab.read_slab(self.slab)
        return [(it, obs._replace(vision=rows[obs.vision])
                 if obs is not None and isinstance(obs.vision, int) else obs, notes, err)
                for it, obs, notes, err in out]


COLLAPSED_ESS = 1.1
"""A run whose smallest effective sample size falls below this put (nearly) all its weight on
one sigma point at some step: reported as unhealthy. Healthy runs of the CLI's tests and of
simulated logs keep ESS >= 1.7 at C = 16 and >= 5 at C = 100; a 50 kg box under the 0.5 kg
prior gave 1.00."""


def _health(res, i: int) -> dict:
    """Per-log health record: the smallest effective sample size, the count of non-finite
    values in the filter's outputs, and every field of the filter's own health record when it
    has one (counts summed over steps, ESS-like fields minimised)."""
    h = {"min_ess": float(np.min(np.asarray(res.ess[i]))),
         "nonfinite": int(sum(np.size(a) - np.isfinite(a).sum()
                              for a in (np.asarray(x[i]) for x in
                                        (res.means, res.covs, res.ess, res.loglik))))}
    extra = getattr(res, "health", None)
    for name, v in (extra._asdict().items() if hasattr(extra, "_asdict") else ()):
        a = np.asarray(v[i])
        if "ess" in name:
            h[name] = float(a.min())
        elif a.dtype.kind in "biu":
            h[name] = int(a.sum())
        else:
            h[name] = float(a.sum())
    return h


_FITTER = ThreadPoolExecutor(1, thread_name_prefix="vtcm-fit")  # drives the shape fits


def _filter_runner(obs, keys, params, options, chunk):
    """``run(priors, models)``: the filter on a group's observations ``obs`` and PRNG
    ``keys``, each padded to ``chunk`` rows (one compiled program per chunk size), split over
    the devices when there are several."""
    keys = pad_leading(keys, chunk)

    def fn(pri, obs, models, keys, params):  # the compiled entry point, options fixed
        return estimate_batch(pri, obs, models, params, keys=keys, options=options)

    def run(pri, models):
        args = (pad_leading(jax.tree.map(jnp.asarray, pri), chunk), pad_leading(obs, chunk),
                pad_leading(models, chunk), keys)
        if jax.device_count() > 1:  # split the chunk over every device (and host)
            return sharding.map_sharded(fn, args, (params,))
        return fn(*args, params)

    return run


def _compile_filter_ahead(run, inters, obs, ids, prior, options, chunk, seed):
    """The filter of a group (``run``: :func:`_filter_runner`) compiled in the background
    (:mod:`vtcm_jax.util.ahead`) on placeholder fits of its logs ``inters``: the future to wait
    for before the real call (the one already queued for these shapes, if any), or None."""
    if jax.device_count() > 1:
        return None
    key = ("estimate_batch", chunk, jax.tree.map(np.shape, obs), options)
    return ahead.compile_ahead(key, lambda: run(*_log_models(
        inters, _placeholder_fits(len(inters)), prior, n_points=CLOUD_POINTS, seed=seed,
        pusher_radius=None, ids=ids)[:2]))


_EARLY: set = set()  # (chunk, options) of the calls whose filter _filter_ahead started


def _filter_ahead(item, rows, prior, params, options, chunk, seed) -> None:
    """Start compiling the first chunk's filter from its first log ``item`` ``(id, path)``
    alone, read here, copied to the group's ``rows``, while the reader processes start: a
    cold process then compiles it seconds earlier, beside the reading. Does nothing where
    compiling ahead is off, and after the first call at this chunk size in this process (a
    warm call does not read the log twice); a log that fails here is left to the chunk's own
    checks."""
    if not ahead.ahead_enabled() or jax.device_count() > 1 or (chunk, options) in _EARLY:
        return
    _EARLY.add((chunk, options))
    rid, path = item
    it, base, _, err = _read_checked(path)
    if err is not None:
        return
    try:
        inters, ids, bases = [it] * rows, [rid] * rows, [base] * rows
        # the filter compiles from the observations' shapes: the occlusion (a program of its
        # own, 7-9 s to compile on an H100 host) leaves the validity per pixel
        obs = _log_observations(inters, bases, arm=[None] * rows, occlusion=False)
        obs = jax.tree.map(jnp.asarray, obs._replace(
            vision_valid=np.broadcast_to(obs.vision_valid[:, :, None], obs.vision.shape)))
        run = _filter_runner(obs, log_keys(seed, ids), params, options, chunk)
        _compile_filter_ahead(run, inters, obs, ids, prior, options, chunk, seed)
        # the chunk's packing (its occlusion program) in the background too: this thread then
        # waits for the first chunk and starts its fit seconds earlier
        ahead.compile_ahead(_observations_key(inters), lambda: _log_observations(
            inters, bases, arm=[_arm_mask(it)] * rows).vision_valid)
    except Exception:  # noqa: BLE001 - the real chunk reads, checks and reports this log
        return


def _observations_key(inters) -> tuple:
    """The :func:`util.ahead` key of packing ``inters``' observations (their programs' shapes:
    rows, the first log's images, whether it has an arm)."""
    it = inters[0]
    return ("observations", len(inters), np.shape(it.images), np.asarray(it.robot_joints).size > 0)


def _run_group(items, prior, params, options, chunk, seed, doc, fail, warn, whole=False,
               clock=None):
    """Fit, pack and filter one group of a chunk and record its results in ``doc``.
    ``whole``: a run of several chunks, where the fit and the packing of a smaller group (the
    last chunk) are padded to the chunk size with copies of its first log, so that they reuse
    the programs of the full chunks instead of compiling their own (at most a chunk of extra
    work per group); otherwise only the group's real clouds are fitted. ``clock``: a
    :class:`_Clock` its stages are timed on."""
    clock = _Clock(None) if clock is None else clock
    clock.start("pack")
    n = len(items)
    padded = items + [items[0]] * (chunk - n if whole else 0)
    inters = [it for _, _, it, _ in padded]
    ids = [rid for rid, _, _, _ in padded]
    pts, mask = pad_clouds([it.cloud for it in inters])
    # the fit (device rounds driven from a thread that mostly waits) runs while the host packs
    # the observations; the schema puts the table at z = 0 and every logged object rests on it
    fitting = _FITTER.submit(fit_superquadrics, pts, mask, table=True)
    ahead.wait_for(_observations_key(inters))  # its programs, if _filter_ahead compiles them
    obs = jax.tree.map(jnp.asarray, _log_observations(inters, [o for *_, o in padded]))
    run = _filter_runner(obs, log_keys(seed, ids), params, options, chunk)
    # the filter compiles while the shapes are fitted (util.ahead), unless it started already
    # (_filter_ahead: from the first log, while the readers started)
    warm = _compile_filter_ahead(run, inters, obs, ids, prior, options, chunk, seed)
    clock.start("fit")
    fits = fitting.result()
    clock.start("pack")
    pri, models, betas = _log_models(inters, fits, prior, n_points=CLOUD_POINTS, seed=seed,
                                     pusher_radius=None, ids=ids)
    clock.start("wait_compile")  # the filter compiling beside the fit (a first chunk)
    ahead.wait_ahead(warm)
    clock.start("filter")
    res = run(pri, models)
    res = jax.tree.map(np.asarray, res)
    clock.start("record")
    means = res.means[:n, :, 3]
    var = res.covs[:n, :, 3, 3]
    for i, (rid, p, it, _) in enumerate(items):
        health = _health(res, i)
        if not (np.all(np.isfinite(means[i])) and np.all(np.isfinite(var[i]))):
            fail(rid, p, f"{p}: the filter diverged (non-finite belief; {health['nonfinite']} "
                 "non-finite values)")
            continue
        counts = {k: v for k, v in health.items()
                  if k not in ("min_ess", "nonfinite") and isinstance(v, int) and v > 0}
        if health["min_ess"] < COLLAPSED_ESS:
            counts["weights_collapsed"] = 1
        if health["nonfinite"] or counts:
            warn(f"{p}: unhealthy filter run ("
                 + ", ".join(f"{k} {v}" for k, v in {"nonfinite": health["nonfinite"],
                                                     **counts}.items() if v)
                 + (f"; min ESS {health['min_ess']:.2f} of {options.n_sigma}: every weight on "
                    "one sigma point, so the std is too small: is the mass or the friction far "
                    "outside the prior?" if "weights_collapsed" in counts else "") + ")")
        rec = {
            "id": rid,
            "file": p,
            "mass_mean": float(means[i, -1]),
            "mass_std": float(np.sqrt(var[i, -1])),
            "mass_trajectory": means[i].tolist(),
            "mass_std_trajectory": np.sqrt(var[i]).tolist(),
            "prior_mean": float(means[i, 0]),
            "prior_std": float(np.sqrt(var[i, 0])),
            "shape": [float(v) for v in betas[i]],
            "health": health,
        }
        if np.isfinite(it.mass):  # NaN: unknown (the schema refuses a mass <= 0)
            rec["gt_mass"] = float(it.mass)
        doc["results"][rid] = rec
    clock.stop()
