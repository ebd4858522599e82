"""Point clouds for shape recovery: loading, depth back-projection, multi-view fusion, table
removal, validation and padding. Host-side (NumPy) except the back-projection.

Coordinates are metres in the world frame (table z = 0, z up). Every bad input raises
:class:`vtcm_jax.errors.InputError` with a one-line message naming the problem and the file.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from vtcm_jax.errors import InputError
from vtcm_jax.geometry.camera import backproject_depth
from vtcm_jax.util.padding import capacity as default_capacity

MIN_POINTS = 10
CLOUD_SUFFIXES = (".npy", ".ply", ".xyz", ".txt", ".pts", ".csv", ".obj", ".stl", ".off", ".glb",
                  ".gltf", ".pcd")


# ----------------------------------------------------------------------------- validation
def validate_cloud(points, *, name: str = "points", min_points: int = MIN_POINTS) -> np.ndarray:
    """Check a cloud and return it as float32 ``[N, 3]``.

    Rows with NaN/inf are dropped with a warning when at least ``min_points`` valid rows remain.
    Raises :class:`InputError` for a non-numeric or wrongly shaped array, an empty cloud, fewer
    than ``min_points`` valid points, or points that all lie on a line or a plane (rank test on
    the singular values of the centred cloud).
    """
    try:
        a = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: not a numeric array ({e})") from None
    if a.ndim != 2 or a.shape[1] != 3:
        raise InputError(f"{name}: expected an N x 3 array of points, got shape {a.shape}")
    if a.shape[0] == 0:
        raise InputError(f"{name}: empty point cloud")
    finite = np.all(np.isfinite(a), axis=1)
    if not finite.all():
        n_ok = int(finite.sum())
        if n_ok < min_points:
            raise InputError(f"{name}: only {n_ok} of {a.shape[0]} points have finite coordinates "
                             f"(need >= {min_points})")
        warnings.warn(f"{name}: dropped {a.shape[0] - n_ok} points with NaN or infinite "
                      "coordinates", stacklevel=2)
        a = a[finite]
    if a.shape[0] < min_points:
        raise InputError(f"{name}: {a.shape[0]} points, need at least {min_points}")
    c = a - a.mean(0)
    sv = np.linalg.svd(c, compute_uv=False)
    if sv[0] <= 0:
        raise InputError(f"{name}: all points coincide")
    rel = sv / sv[0]
    if rel[1] < 1e-6:
        raise InputError(f"{name}: all points lie on a line")
    if rel[2] < 1e-6:
        raise InputError(f"{name}: all points lie on a plane")
    return a.astype(np.float32)


# ----------------------------------------------------------------------------- loading
def load_cloud(path: str) -> np.ndarray:
    """Load a point cloud file as validated float32 ``[N, 3]`` (m).

    ``.npy`` (N x 3 array), ``.xyz``/``.txt``/``.pts``/``.csv`` (whitespace or comma separated,
    first three columns), and anything :func:`trimesh.load` reads (``.ply``, ``.obj``, ``.stl``,
    ...): a point cloud gives its points, a mesh :data:`MESH_SAMPLES` points drawn uniformly
    on its surface (seeded: the same file gives the same cloud)."""
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    ext = os.path.splitext(path)[1].lower()
    try:
        if ext == ".npy":
            with open(path, "rb") as f:
                magic = f.read(6)
            if magic != b"\x93NUMPY":
                raise InputError(f"{path}: not a NumPy .npy file (no NPY header; save the "
                                 "cloud with numpy.save, or name a text file .xyz)")
            try:
                a = np.load(path, allow_pickle=False)
            except ValueError:  # an object array: Python objects, not numbers
                raise InputError(f"{path}: holds Python objects, not a numeric N x 3 "
                                 "array") from None
        elif ext in (".xyz", ".txt", ".pts", ".csv"):
            a = _load_text(path)
        else:
            a = _load_trimesh(path)
    except InputError:
        raise
    except Exception as e:  # any parser failure is a bad file, reported by name
        msg = f"{path}: not a point cloud ({type(e).__name__}: {e})".splitlines()[0]
        raise InputError(msg) from None
    if a.ndim == 2 and a.shape[1] > 3 and ext != ".npy":
        a = a[:, :3]
    pts = validate_cloud(a, name=path)
    msg = unit_warning(pts, name=path)
    if msg:
        warnings.warn(msg, stacklevel=2)
    return pts


MESH_SAMPLES = 2000  # points drawn on a mesh file's surface (a view's cloud has about as many)
EXTENT_RANGE = (0.005, 2.0)  # m: the objects a tabletop push handles
_UNITS = (("mm", 1e-3), ("cm", 1e-2), ("um", 1e-6), ("km", 1e3))


def unit_warning(points, *, name: str = "points") -> str | None:
    """A one-line warning when the cloud's extent (largest side of its bounding box) is outside
    5 mm .. 2 m, naming the likely unit of the coordinates; None when it is plausible metres."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or len(p) == 0:
        return None
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        return None
    ext = float(np.max(p.max(0) - p.min(0)))
    lo, hi = EXTENT_RANGE
    if lo <= ext <= hi:
        return None
    guess = next((u for u, s in _UNITS if lo <= ext * s <= hi), None)
    hint = (f"the coordinates look like {guess}: multiply by {dict(_UNITS)[guess]:g} to get "
            "metres" if guess else "no common unit explains it")
    return (f"{name}: extent {ext:.3g} m is outside {lo * 1e3:g} mm .. {hi:g} m; {hint} "
            "(coordinates are read as metres)")


def _load_text(path: str) -> np.ndarray:
    with open(path, encoding="utf-8", errors="strict") as f:
        text = f.read()
    rows = []
    for ln, line in enumerate(text.splitlines(), 1):  # host-side file parsing, not hot code
        s = line.strip()
        if not s or s.startswith(("#", "//")):
            continue
        parts = s.replace(",", " ").split()
        try:
            vals = [float(v) for v in parts[:3]]
        except ValueError:
            raise InputError(f"{path}: line {ln} is not numeric: {s[:40]!r}") from None
        if len(vals) < 3:
            raise InputError(f"{path}: line {ln} has {len(vals)} columns, need 3")
        rows.append(vals)
    if not rows:
        raise InputError(f"{path}: empty point cloud")
    return np.asarray(rows, dtype=np.float64)


def _load_trimesh(path: str) -> np.ndarray:
    import trimesh  # 0.8 s of import: loaded only for mesh formats, not for .npy/.xyz clouds

    try:
        geom = trimesh.load(path)
    except Exception as e:
        raise InputError(f"{path}: not a point cloud or mesh trimesh can read "
                         f"({type(e).__name__})") from None
    geoms = (list(geom.dump()) if hasattr(geom, "dump") else list(geom.geometry.values())) \
        if isinstance(geom, trimesh.Scene) else [geom]
    meshes = [g for g in geoms if isinstance(g, trimesh.Trimesh) and len(g.faces)]
    if meshes:  # a surface: points on it, not its vertices (a box mesh has only 8)
        m = trimesh.util.concatenate(meshes)
        if m.area > 0:
            return np.asarray(trimesh.sample.sample_surface(m, MESH_SAMPLES, seed=0)[0],
                              dtype=np.float64)
    verts = [np.asarray(g.vertices) for g in geoms if hasattr(g, "vertices")]
    if not verts:
        raise InputError(f"{path}: no points in the file ({type(geom).__name__})")
    return np.concatenate(verts).astype(np.float64)


def is_cloud_file(path: str) -> bool:
    """True for a file whose suffix :func:`load_cloud` knows."""
    return os.path.isfile(path) and os.path.splitext(path)[1].lower() in CLOUD_SUFFIXES


# ----------------------------------------------------------------------------- from cameras
def depth_to_points(camera, depth):
    """World points of one depth image ``[H, W]`` (m): ``(points [H*W, 3], valid [H*W])``.

    A thin wrapper of :func:`vtcm_jax.geometry.camera.backproject_depth` (jittable, vmappable).
    """
    return backproject_depth(camera, depth)


def fuse_views(cameras, depths) -> np.ndarray:
    """Fuse depth images from several views into one world-frame cloud ``[M, 3]`` (valid only).

    ``cameras`` is a sequence of :class:`vtcm_jax.geometry.camera.Camera`, ``depths`` the matching
    depth
    images (camera-frame Z, m; non-finite or <= 0 means no return).
    """
    if len(cameras) != len(depths) or not cameras:
        raise InputError(f"fuse_views: {len(cameras)} cameras for {len(depths)} depth images")
    out = []
    for cam, d in zip(cameras, depths, strict=True):  # a handful of views, host side
        d = np.asarray(d, dtype=np.float32)
        if d.shape != (cam.height, cam.width):
            raise InputError(f"fuse_views: depth image of shape {d.shape}, camera is "
                             f"{cam.height} x {cam.width}")
        p, v = depth_to_points(cam, d)
        out.append(np.asarray(p)[np.asarray(v)])
    return np.concatenate(out).astype(np.float32)


# ----------------------------------------------------------------------------- table removal
def remove_table(points, *, threshold: float = 0.002, method: str = "height",
                 iterations: int = 200, key=None) -> np.ndarray:
    """Drop the table's points from a world-frame cloud ``[N, 3]``.

    ``method="height"``: keep ``z > threshold`` (the table is z = 0 in the world frame).
    ``method="ransac"``: fit the dominant plane by RANSAC (``iterations`` hypotheses from
    ``key``, a ``numpy.random.Generator`` or int seed, required) and drop points within
    ``threshold`` of it, then points on the far side of the plane from the cloud's majority.
    """
    p = np.asarray(points, dtype=np.float64)
    if method == "height":
        return p[p[:, 2] > threshold].astype(np.float32)
    if method != "ransac":
        raise InputError(f"remove_table: method must be 'height' or 'ransac', got {method!r}")
    if key is None:
        raise InputError("remove_table: method='ransac' needs an explicit key (seed)")
    rng = np.random.default_rng(key)
    n = p.shape[0]
    if n < 3:
        raise InputError(f"remove_table: {n} points, need at least 3")
    idx = rng.integers(0, n, size=(iterations, 3))
    a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
    nrm = np.cross(b - a, c - a)
    ln = np.linalg.norm(nrm, axis=1)
    ok = ln > 1e-12
    nrm = nrm[ok] / ln[ok, None]
    off = -np.sum(nrm * a[ok], axis=1)
    dist = np.abs(p @ nrm.T + off)  # [N, hypotheses]
    best = int(np.argmax((dist < threshold).sum(0)))
    sd = p @ nrm[best] + off[best]
    keep = np.abs(sd) >= threshold
    side = np.sign(np.median(sd[keep])) if keep.any() else 1.0
    keep &= np.sign(sd) == side
    return p[keep].astype(np.float32)


# ----------------------------------------------------------------------------- padding
def pad_clouds(clouds, capacity: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Stack clouds of different sizes into ``(points [B, C, 3], mask [B, C])``.

    ``capacity`` defaults to :func:`vtcm_jax.util.padding.capacity` of the largest cloud (next
    power of
    two, >= 64), so that a new cloud size in the same bucket reuses the compiled fit.
    """
    clouds = [np.asarray(c, dtype=np.float32) for c in clouds]
    if not clouds:
        raise InputError("pad_clouds: no clouds")
    n_max = max(c.shape[0] for c in clouds)
    cap = default_capacity(n_max) if capacity is None else int(capacity)
    if cap < n_max:
        raise InputError(f"pad_clouds: capacity {cap} < largest cloud ({n_max} points)")
    pts = np.zeros((len(clouds), cap, 3), np.float32)
    mask = np.zeros((len(clouds), cap), bool)
    for i, c in enumerate(clouds):  # host-side copy per cloud
        pts[i, : c.shape[0]] = c
        mask[i, : c.shape[0]] = True
    return pts, mask


# ----------------------------------------------------------------------------- subsampling
SUBSAMPLE_SEED = 0


def subsample_keys(n: int) -> np.ndarray:
    """Random keys ``[n]`` of point slots 0..n-1 (fixed seed; a prefix of a longer key array)."""
    return np.random.default_rng(SUBSAMPLE_SEED).random(n)


def subsample(points, mask, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Random subsample of at most ``n`` valid points per cloud: ``(points [B, min(N, n), 3],
    mask)``.

    Deterministic: the k-th valid point of a cloud carries the fixed random key
    ``subsample_keys(N)[k]`` and the cloud keeps its ``n`` valid points of smallest key, in index
    order; a cloud with at most ``n`` valid points keeps them all. The choice depends only on the
    cloud's valid points in order, not on its padding or its batch (a cloud fits the same alone
    or in a batch). Uniformly random, it keeps the cloud's outlier fraction, which a voxel grid
    would raise (outliers are sparse: each keeps its voxel). Host side, vectorised over clouds.
    """
    pts = np.asarray(points, np.float32)
    msk = np.asarray(mask, bool)
    if pts.shape[1] <= n:
        return pts, msk
    rank = np.maximum(np.cumsum(msk, axis=1) - 1, 0)
    keys = np.where(msk, subsample_keys(pts.shape[1])[rank], np.inf)
    idx = np.sort(np.argpartition(keys, n - 1, axis=1)[:, :n], axis=1)
    return (np.take_along_axis(pts, idx[..., None], axis=1),
            np.take_along_axis(msk, idx, axis=1))
