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
from vtcm_jax.io.files import file_problem
from vtcm_jax.util.padding import capacity as default_capacity

MIN_POINTS = 10
CLOUD_SUFFIXES = (".npy", ".ply", ".xyz", ".txt", ".pts", ".csv", ".obj", ".stl", ".off", ".glb",
                  ".gltf", ".pcd")


# ----------------------------------------------------------------------------- validation
# m: 1,000 km. Georeferenced clouds (UTM northings up to 1e7 m) fit; beyond it a fit would
# lose the object's millimetres to float rounding and overflow float32's squares
MAX_COORD = 1e9


def validate_cloud(points, *, name: str = "points", min_points: int = MIN_POINTS,
                   dtype=np.float32) -> np.ndarray:
    """Check a cloud and return it as ``[N, 3]`` of ``dtype`` (float32; float64 keeps the
    coordinates of a cloud far from the origin exact).

    Rows with NaN/inf are dropped with a warning when at least ``min_points`` valid rows remain;
    a coordinate beyond :data:`MAX_COORD` is refused.
    Raises :class:`InputError` for a non-numeric or wrongly shaped array (bool, complex, string
    or structured dtypes are not coordinates), an empty cloud, fewer than ``min_points`` valid
    points, or points that all lie on a line or a plane (rank test on the singular values of the
    centred cloud).
    """
    try:
        raw = np.asarray(points)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: not a numeric array ({e})") from None
    if raw.dtype.kind not in "iufO":  # object: tried below (numbers convert, others raise)
        raise InputError(f"{name}: dtype {raw.dtype} is not coordinates (need an integer or "
                         "float array)")
    try:
        a = raw.astype(np.float64)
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
    far = float(np.abs(a).max())
    if far > MAX_COORD:
        raise InputError(f"{name}: a coordinate of {far:.3g} m, beyond the {MAX_COORD:.0e} m "
                         "of any scene in metres (another unit, or garbage?)")
    code = int(rank_codes(np.linalg.svd(a - a.mean(0), compute_uv=False), np.linalg.norm(a)))
    if code:
        raise InputError(f"{name}: {RANK_PROBLEMS[code]}" + ("" if code == 1 else
                                                             _stray_note(a)))
    return a.astype(dtype)


RANK_PROBLEMS = ("", "all points coincide", "all points lie on a line", "all points lie on a plane")


def rank_codes(sv, norm=0.0) -> np.ndarray:
    """For clouds whose centred coordinates have singular values ``sv [..., 3]`` (descending):
    0 for a solid cloud, else the index of its problem in :data:`RANK_PROBLEMS` (``[...]``).
    ``norm [...]``: the norm of each cloud's raw coordinates, m; a spread below 1e-13 of it is
    the rounding of the centring, so the points coincide."""
    sv = np.asarray(sv, np.float64)
    top = sv[..., 0]
    rel = sv / np.where(top > 0, top, 1.0)[..., None]
    return np.select([top <= 1e-13 * np.asarray(norm), rel[..., 1] < 1e-6, rel[..., 2] < 1e-6],
                     [1, 2, 3], 0)


def _stray_note(a: np.ndarray) -> str:
    """What to add to a rank error when a few far points (not the object) set the cloud's
    scale: one stray point 1,000 km away makes a box look like a line."""
    d = np.linalg.norm(a - np.median(a, 0), axis=1)
    typical = float(np.median(d))
    n = int(np.sum(d > 100 * typical)) if typical > 0 else 0
    return (f" at the scale set by {n} point(s) over 100x farther from the cloud's median than "
            "is typical (stray points? remove them)") if n else ""


# ----------------------------------------------------------------------------- loading
def load_cloud(path: str) -> np.ndarray:
    """Load a point cloud file as validated float64 ``[N, 3]`` (m; float64 keeps a cloud far
    from the origin exact until the fit centres it).

    ``.npy`` (N x 3 array of integers or floats), ``.xyz``/``.txt``/``.pts``/``.csv``
    (whitespace or comma separated, first three columns), ``.pcd`` (PCL, ``DATA ascii`` or
    ``binary``: its x, y, z fields), and anything :func:`trimesh.load` reads (``.ply``, ``.obj``,
    ``.stl``, ...): a point cloud gives its points, a mesh :data:`MESH_SAMPLES` points drawn
    uniformly on its surface (seeded: the same file gives the same cloud)."""
    why = file_problem(path)
    if why:
        raise InputError(f"{path}: {why}" + (", not a point cloud file" if why == "is a folder"
                                              else ""))
    ext = os.path.splitext(path)[1].lower()
    try:
        if ext == ".npy":
            a = _load_npy(path)
        elif ext in (".xyz", ".txt", ".pts", ".csv"):
            a = _load_text(path)
        elif ext == ".pcd":
            a = _load_pcd(path)
        else:
            a = _load_trimesh(path)
    except InputError:
        raise
    except Exception as e:  # any parser failure is a bad file, reported by name
        msg = f"{path}: not a point cloud ({type(e).__name__}: {e})".splitlines()[0]
        raise InputError(msg) from None
    if a.ndim == 2 and a.shape[1] > 3 and ext != ".npy":
        a = a[:, :3]
    pts = validate_cloud(a, name=path, dtype=np.float64)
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
    # the 1-99 % span: a few stray points must not pass for a unit
    core = float(np.max(np.percentile(p, 99, 0) - np.percentile(p, 1, 0))) if len(p) >= 100 \
        else ext
    if lo <= core <= hi:
        return (f"{name}: extent {ext:.3g} m is outside {lo * 1e3:g} mm .. {hi:g} m, but 98 % of "
                f"the points span {core:.3g} m: a few stray points lie far from the rest")
    guess = next((u for u, s in _UNITS if lo <= core * s <= hi), None)
    hint = (f"the coordinates look like {guess}: multiply by {dict(_UNITS)[guess]:g} to get "
            "metres" if guess else "no common unit explains it")
    return (f"{name}: extent {ext:.3g} m is outside {lo * 1e3:g} mm .. {hi:g} m; {hint} "
            "(coordinates are read as metres)")


def _load_npy(path: str) -> np.ndarray:
    with open(path, "rb") as f:
        magic = f.read(6)
    if magic != b"\x93NUMPY":
        raise InputError(f"{path}: not a NumPy .npy file (no NPY header; save the "
                         "cloud with numpy.save, or name a text file .xyz)")
    try:
        a = np.load(path, allow_pickle=False)
    except ValueError as e:
        if "allow_pickle" in str(e):  # an object array: Python objects, not numbers
            raise InputError(f"{path}: holds Python objects, not a numeric N x 3 array") from None
        # the header promises more data than the file holds
        raise InputError(f"{path}: truncated or corrupt .npy file ({e})") from None
    if a.dtype.kind not in "iuf":  # bool, complex, strings, structured: not coordinates
        raise InputError(f"{path}: dtype {a.dtype} is not coordinates (need an integer or "
                         "float N x 3 array)")
    return a


_PCD_TYPES = {("F", 4), ("F", 8), *((k, n) for k in "IU" for n in (1, 2, 4, 8))}


def _load_pcd(path: str) -> np.ndarray:
    """The x, y, z fields of a PCD v0.7 file (PCL), ``DATA ascii`` or ``binary`` (little
    endian, as PCL writes on x86 and ARM)."""
    with open(path, "rb") as f:
        raw = f.read()
    head, pos = {}, 0
    while "DATA" not in head:  # header lines up to and including DATA; the body follows
        end = raw.find(b"\n", pos)
        if end < 0:
            raise InputError(f"{path}: PCD header has no DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if line and not line.startswith("#"):
            key, *vals = line.split()
            head[key.upper()] = vals

    def ints(key, default=None):
        vals = head.get(key, default)
        try:
            out = [int(v) for v in vals]
        except (TypeError, ValueError):
            raise InputError(f"{path}: PCD header {key} is missing or not integers: "
                             f"{' '.join(vals or [])!r}") from None
        if any(v < 0 for v in out):
            raise InputError(f"{path}: PCD header {key} is negative")
        return out

    fields = head.get("FIELDS", [])
    sizes, counts = ints("SIZE"), ints("COUNT", ["1"] * len(fields))
    types = [t.upper() for t in head.get("TYPE", [])]
    if not fields or not len(fields) == len(sizes) == len(types) == len(counts):
        raise InputError(f"{path}: PCD header FIELDS, SIZE, TYPE and COUNT do not match "
                         f"({len(fields)}, {len(sizes)}, {len(types)}, {len(counts)} entries)")
    bad = [f for f, t, n in zip(fields, types, sizes, strict=True) if (t, n) not in _PCD_TYPES]
    if bad:
        raise InputError(f"{path}: PCD field {bad[0]} has an unknown TYPE/SIZE")
    missing = [c for c in "xyz" if c not in fields]
    if missing or any(counts[fields.index(c)] != 1 for c in "xyz"):
        raise InputError(f"{path}: PCD has no scalar {'/'.join(missing or 'xyz')} field "
                         f"(FIELDS {' '.join(fields)})")

    def one(key, default=None):
        vals = ints(key, default)
        if len(vals) != 1:
            raise InputError(f"{path}: PCD header {key} has {len(vals)} values, need 1")
        return vals[0]

    width, height = one("WIDTH"), one("HEIGHT", ["1"])
    n = one("POINTS", [str(width * height)])
    if n != width * height:
        raise InputError(f"{path}: PCD header POINTS {n} is not WIDTH x HEIGHT = "
                         f"{width} x {height}")
    data = " ".join(head["DATA"]).lower()
    if data == "ascii":
        cols = np.cumsum([0] + counts)  # a field's first value in a row
        rows = raw[pos:].decode("ascii", errors="replace").split("\n")
        rows = [r.split() for r in rows if r.strip()]
        if len(rows) != n or any(len(r) != cols[-1] for r in rows):
            got = {len(r) for r in rows} - {cols[-1]}
            why = (f"a row has {got.pop()} values, the header {cols[-1]}" if got else
                   f"{len(rows)} points, the header says {n}")
            raise InputError(f"{path}: PCD data do not match the header ({why})")
        idx = [cols[fields.index(c)] for c in "xyz"]
        return np.asarray([[r[i] for i in idx] for r in rows], np.float64).reshape(-1, 3)
    if data == "binary":
        # unique names: PCL pads with fields named "_"
        dt = np.dtype([(f"{i}_{f}", f"<{t.lower()}{s}", (c,) if c > 1 else ())
                       for i, (f, t, s, c) in enumerate(zip(fields, types, sizes, counts,
                                                            strict=True))])
        if len(raw) - pos != n * dt.itemsize:
            raise InputError(f"{path}: PCD has {len(raw) - pos} bytes of binary data, the header "
                             f"says {n} points of {dt.itemsize} bytes ({n * dt.itemsize})")
        rec = np.frombuffer(raw, dt, count=n, offset=pos)
        return np.stack([rec[dt.names[fields.index(c)]].astype(np.float64) for c in "xyz"], 1)
    if data == "binary_compressed":
        raise InputError(f"{path}: binary_compressed PCD is not supported; save it as ascii "
                         "or binary")
    raise InputError(f"{path}: PCD DATA {data!r} is not ascii or binary")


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

    ply = path.lower().endswith(".ply")
    try:  # a PLY unprocessed: its vertices as the file lists them, to count them
        geom = trimesh.load(path, process=not ply)
    except Exception as e:
        why = f"{type(e).__name__}: {e}".splitlines()[0][:120]
        raise InputError(f"{path}: not a point cloud or mesh trimesh can read ({why})") from None
    geoms = (list(geom.dump()) if hasattr(geom, "dump") else list(geom.geometry.values())) \
        if isinstance(geom, trimesh.Scene) else [geom]
    if ply:
        # trimesh reads a truncated ASCII PLY without complaint: the points it has
        want = _ply_vertex_count(path)
        got = sum(len(g.vertices) for g in geoms if hasattr(g, "vertices"))
        if want is not None and got != want:
            raise InputError(f"{path}: the PLY header says {want} vertices, the file holds "
                             f"{got} (truncated?)")
        for g in geoms:  # what trimesh.load does by default (merge duplicate vertices, ...)
            if isinstance(g, trimesh.Trimesh):
                g.process()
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


def _ply_vertex_count(path: str) -> int | None:
    """N of a PLY header's ``element vertex N`` line; None without one."""
    with open(path, "rb") as f:
        head = f.read(1 << 16)
    head = head[:head.find(b"end_header")] if b"end_header" in head else head
    for line in head.decode("ascii", errors="replace").splitlines():
        parts = line.split()
        if parts[:2] == ["element", "vertex"] and len(parts) == 3 and parts[2].isdigit():
            return int(parts[2])
    return None


def is_cloud_file(path: str) -> bool:
    """True for a regular file whose suffix :func:`load_cloud` knows."""
    return os.path.isfile(path) and has_cloud_suffix(path)


def has_cloud_suffix(path: str) -> bool:
    """True for anything but a folder whose suffix :func:`load_cloud` knows: a batch lists these,
    so a FIFO or device named like a cloud is reported as bad rather than skipped."""
    return not os.path.isdir(path) and os.path.splitext(path)[1].lower() in CLOUD_SUFFIXES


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
def pad_clouds(clouds, capacity: int | None = None,
               dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Stack clouds of different sizes into ``(points [B, C, 3] of dtype, mask [B, C])``.

    ``capacity`` defaults to :func:`vtcm_jax.util.padding.capacity` of the largest cloud (next
    power of two, >= 64), so that a new cloud size in the same bucket reuses the compiled fit.
    ``dtype=np.float64`` keeps clouds far from the origin exact for
    :func:`vtcm_jax.shape.fit_superquadrics`, which centres them before its float32 programs.
    """
    clouds = [np.asarray(c, dtype=dtype) for c in clouds]
    if not clouds:
        raise InputError("pad_clouds: no clouds")
    n_max = max(c.shape[0] for c in clouds)
    cap = default_capacity(n_max) if capacity is None else int(capacity)
    if cap < n_max:
        raise InputError(f"pad_clouds: capacity {cap} < largest cloud ({n_max} points)")
    pts = np.zeros((len(clouds), cap, 3), dtype)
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
