"""``vtcm fit-shape``: fit a superquadric (EMS) to a point cloud file, or to every cloud in a folder
in one batched call."""

from __future__ import annotations

import json
import os
import sys
import warnings

import jax
import numpy as np
from tqdm import tqdm

from vtcm_jax import shape
from vtcm_jax.cli.common import add_command, progress_bar
from vtcm_jax.errors import InputError
from vtcm_jax.io import clouds as pointcloud
from vtcm_jax.io.clouds import load_cloud
from vtcm_jax.util.padding import capacity

_HELP = """\
Fit a superquadric to a point cloud by EMS (Liu et al. 2022).

Input: a cloud file in metres, world frame (table plane z = 0, z up): .npy (N x 3), .xyz/.txt/
.pts/.csv (first three columns; header lines start with #), .pcd (PCL, ascii or binary: its x,
y, z fields), or anything trimesh reads (.ply, .obj, .stl, ...): a point cloud as it is, a mesh
as 2,000 points drawn on its surface. Rows with NaN/inf are dropped with a warning; fewer than 10
points, a flat or linear cloud, or a file that is not a point cloud is an error (exit 2).

Output fields: eps1, eps2 (exponents), scale [ax, ay, az] (semi-axes, m, canonical ax >= ay),
rotation (3 x 3, row-major), translation [x, y, z] (centre, m), sigma2 (inlier noise variance,
m^2), inlier_fraction, iterations, switches. Convention:
    world point = rotation @ canonical point + translation.

A cloud whose extent is outside 5 mm .. 2 m gets a warning naming the likely unit (mm, cm, ...).

--batch DIR fits every cloud file in DIR with one compiled, batched program (in equal chunks,
with a progress bar) and prints one entry per file; a bad file is reported once on stderr (and
in its JSON entry as "error"), and the others are still fitted. Exit code 0 if every file was
fitted, 1 if some failed, 2 on bad arguments.
"""
BATCH = 32  # clouds per batched call (fit-shape --batch splits a folder into equal chunks)


def register(subparsers) -> None:
    """Add the ``vtcm fit-shape`` parser to ``sub`` (argparse subparsers) with ``func = run``."""
    p = add_command(subparsers, "fit-shape", "fit a superquadric to a point cloud (m)", _HELP)
    p.add_argument("file", nargs="?", help="point cloud file (m, world frame)")
    p.add_argument("--batch", metavar="DIR", help="fit every cloud file in DIR in one call")
    p.add_argument("--outlier-ratio", type=float, default=0.1, metavar="W",
                   help="prior outlier probability w0 in (0, 1) (default 0.1)")
    p.add_argument("--pose", choices=("yaw", "6dof"), default="yaw",
                   help="pose model: yaw + translation with a vertical z-axis (default), or 6-DoF")
    p.add_argument("--table", choices=("auto", "on", "off"), default="auto",
                   help="tie the centre height to az above the table z = 0: per cloud when it "
                        "rests on the table (auto, default), always, or never")
    p.add_argument("--json", action="store_true", help="print JSON instead of a summary")
    p.set_defaults(func=run)


def _summary(name: str, d: dict) -> str:
    a, t = d["scale"], d["translation"]
    return (f"{name}: eps1={d['eps1']:.3f} eps2={d['eps2']:.3f} "
            f"scale=[{a[0]:.4f}, {a[1]:.4f}, {a[2]:.4f}] m "
            f"centre=[{t[0]:.4f}, {t[1]:.4f}, {t[2]:.4f}] m "
            f"inliers={100 * d['inlier_fraction']:.1f}% iterations={d['iterations']} "
            f"switches={d['switches']}")


def _nonfinite(d: dict) -> str | None:
    """An error line for a fit with a NaN or infinite parameter (None when all are finite):
    never printed as a result."""
    bad = [k for k, v in d.items() if isinstance(v, float | int | list)
           and not np.all(np.isfinite(np.asarray(v, float)))]
    return f"the fit did not converge (non-finite {', '.join(bad)})" if bad else None


def _load(path: str):

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pts = load_cloud(path)
    for w in caught:  # one line per warning, not Python's two-line format
        sys.stderr.write(f"vtcm: warning: {w.message}\n")
    return pts


def run(args) -> int:
    """Run ``vtcm fit-shape`` with parsed ``args``; returns the exit code."""
    if (args.file is None) == (args.batch is None):
        raise InputError("fit-shape: give exactly one of FILE or --batch DIR")
    kw = dict(outlier_ratio=args.outlier_ratio, pose=args.pose,
              table={"auto": "auto", "on": True, "off": False}[args.table])

    shape.check_options(args.outlier_ratio, args.pose, kw["table"],  # fail before loading
                        names={"outlier_ratio": "--outlier-ratio", "pose": "--pose",
                               "table": "--table"})
    if args.file is not None:
        if os.path.isdir(args.file):
            raise InputError(f"{args.file}: is a folder, not a cloud file; fit every cloud in "
                             f"it with --batch {args.file}")
        pts = _load(args.file)
        d = shape.fit_to_dict(shape.fit_superquadric(pts, **kw))
        why = _nonfinite(d)
        if why:
            raise InputError(f"{args.file}: {why}")
        print(json.dumps({"file": args.file, **d}) if args.json else _summary(args.file, d))
        return 0
    return _run_batch(args.batch, kw, args.json)


def _run_batch(folder: str, kw: dict, as_json: bool) -> int:


    if not os.path.isdir(folder):
        raise InputError(f"{folder}: not a directory")
    names = sorted(n for n in os.listdir(folder) if not n.startswith(".")
                   and pointcloud.has_cloud_suffix(os.path.join(folder, n)))
    if not names:
        raise InputError(f"{folder}: no point cloud files ({', '.join(pointcloud.CLOUD_SUFFIXES)})")
    entries, clouds, slots = [], [], []
    for n in progress_bar(names, desc="loading clouds", unit="file"):
        path = os.path.join(folder, n)
        try:
            clouds.append(_load(path))
            slots.append(len(entries))
            entries.append({"file": path})
        except InputError as e:
            msg = str(e).splitlines()[0]
            tqdm.write(f"vtcm: error: {msg}", file=sys.stderr)  # keeps the bar intact
            entries.append({"file": path, "error": msg})
    if clouds:
        # one capacity and one chunk size for the whole folder: one compiled program
        cap = capacity(max(len(c) for c in clouds))
        n_chunks = -(-len(clouds) // BATCH)
        size = -(-len(clouds) // n_chunks)
        fits = []
        with progress_bar(total=len(clouds), desc="fit (the first chunk compiles)",
                          unit="cloud") as bar:
            for c0 in range(0, len(clouds), size):
                part = clouds[c0:c0 + size]
                # float64: the fit centres each cloud before its float32 programs
                pts, mask = pointcloud.pad_clouds(part + [part[-1]] * (size - len(part)),
                                                  capacity=cap, dtype=np.float64)
                fit = jax.tree.map(np.asarray, shape.fit_superquadrics(pts, mask, **kw))
                fits += [jax.tree.map(lambda a, k=k: a[k], fit) for k in range(len(part))]
                bar.update(len(part))
                bar.set_description("fit")
        for i, f in zip(slots, fits, strict=True):
            d = shape.fit_to_dict(f)
            why = _nonfinite(d)
            if why:
                tqdm.write(f"vtcm: error: {entries[i]['file']}: {why}", file=sys.stderr)
                d = {"error": f"{entries[i]['file']}: {why}"}
            entries[i].update(d)
    if as_json:
        print(json.dumps(entries, indent=1))
    else:  # failures were named on stderr already
        for e in entries:
            if "error" not in e:
                print(_summary(e["file"], e))
    n_bad = sum("error" in e for e in entries)
    if n_bad:
        sys.stderr.write(f"vtcm: {n_bad} of {len(entries)} files failed\n")
    return 1 if n_bad else 0
