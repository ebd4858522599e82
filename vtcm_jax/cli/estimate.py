"""``vtcm estimate``: batch re-estimation of logged interactions."""

from __future__ import annotations

import glob
import os
import sys

import jax
import numpy as np
from tqdm import tqdm

from vtcm_jax import filter as F
from vtcm_jax.cli.common import MAX_SIGMA_POINTS, add_command, progress_bar
from vtcm_jax.errors import InputError, check_range, check_seed
from vtcm_jax.io.files import check_output_file
from vtcm_jax.io.priors import load_prior
from vtcm_jax.pipelines.reestimate import LOG_SUFFIXES, reestimate

_HELP = """\
Re-estimate the mass (kg) of logged pushes (HDF5 files written by `vtcm simulate` or a robot,
schema vtcm_jax.io.logs) with the dual filter, all files of a chunk in one batched, jitted call
(on the GPU when JAX sees one; sharded over all local devices when there are several).

For each log: the initial cloud is fitted with EMS (superquadric, m), the push model uses the
logged frictions, the renderer the logged observation camera, and the filter the logged 64x64
depth images and 2-D forces (N, world frame, pusher on object) at the logged dt (s). A log whose
initial views are the raw whole-scene images (/initial_views.perception = realistic, what
`vtcm simulate` writes by default) is segmented again here (RANSAC table plane, the object's
voxel cluster; its stray points are EMS's outliers); an oracle log's cloud is used as it is.
Forces are tared by the log's zero-load readings: the offset is interpolated between the mean
of the approach before contact (/steps/approach_forces) and that of the retreat after the push
(/steps/retreat_forces), or is the mean of whichever the log has (a log made before schema
version 6 has no retreat).

--prior: flat   the paper's N(0.5 kg, (0.25 kg)^2)
         cm     the CM-GP dataset written by `vtcm demo` (DEMO_OUT/cmgp.json, see --gp)
         FILE   a JSON file: {"mass_mean": kg, "mass_std": kg}, or a CM-GP dataset
                {"X": [[eps1, eps2, ax, ay, az], ...], "y": [kg, ...], "model": M}, fitted
                with the CM-GP model M (robust-mean, calibrated (if absent), learned-mean,
                density or plain: the `vtcm demo --cm-gp` that wrote it)
Output (--out, JSON, written atomically after each chunk):
  {"settings": {prior, seed, sigma_points, filter_options, noise, cloud_points, version},
   "root": folder the ids are relative to,
   "results": {id: {id, file, mass_mean, mass_std, mass_trajectory [T+1], gt_mass?,
                    health: {min_ess, nonfinite, ...}, ...}},
   "errors": {id: message}}
An id is the log's path relative to the common folder of the inputs, without .h5 (a/x-0 and
b/x-0 stay apart); two files with one id are reported. Each log's random numbers come from its
file name (without .h5) and --seed, so a result does not depend on the other files, on --chunk
or on how the command line names its folder (a/x-0 and b/x-0 get the same numbers).
Rerunning with the same --out resumes: finished ids are skipped. A resume with other settings
(--prior, --seed, --sigma-points, ...) is refused unless --force, which discards the old results.
Every log is checked (schema and physics: finite values, friction in (0, 3], pusher speed in
(0, 2] m/s, dt in (0, 1] s and matching the time stamps, images in [0, 1], |direction| = 1,
>= 1 step, masses > 0); a bad, truncated or diverging file gets one line on stderr and a record
under "errors", and the batch goes on. A --prior FILE's masses must lie in [0.001, 100] kg.
Exit code 0 if every file was estimated, 1 if some failed, 2 on bad arguments (checked, --out
included, before any work).
"""


def register(subparsers) -> None:
    """Add the ``vtcm estimate`` parser to ``sub`` (argparse subparsers) with ``func = run``."""
    p = add_command(subparsers, "estimate", "batch re-estimation of logged interactions", _HELP)
    p.add_argument("logs", nargs="+", metavar="LOG_OR_DIR", help=".h5 files or folders of them")
    p.add_argument("--prior", default="flat", metavar="flat|cm|FILE",
                   help="mass prior: flat (N(0.5, 0.25^2) kg, default), cm (the CM-GP of --gp) "
                        "or a priors JSON file (above)")
    p.add_argument(
        "--gp",
        default=os.path.join("vtcm_demo", "cmgp.json"),
        help="CM-GP dataset used by --prior cm (default vtcm_demo/cmgp.json)",
    )
    p.add_argument("--out", default="results.json", help="results file (default results.json)")
    p.add_argument(
        "--chunk",
        type=int,
        default=None,
        help="interactions per batched call (default 32 on CPU, 1024 on GPU)",
    )
    p.add_argument("--sigma-points", type=int, default=100,
                   help="C, the Monte-Carlo sigma points of the dual filter (default 100)")
    p.add_argument("--seed", type=int, default=0, help="seed (integer >= 0, default 0)")
    p.add_argument("--force", action="store_true",
                   help="discard the results in --out if they were made with other settings")
    p.add_argument("--timings", action="store_true",
                   help="print to stderr the seconds of each stage of this process (start-up, "
                        "opening the results and the readers, waiting for the readers, checks, "
                        "EMS fit, packing, waiting for the filter's compilation, filter, "
                        "records, waiting for the JSON writer)")
    p.set_defaults(func=run)


def _since_process_start() -> float | None:
    """Seconds since this process started (Linux /proc; None elsewhere)."""
    try:
        with open("/proc/self/stat") as f:
            start = int(f.read().rsplit(")", 1)[1].split()[19])  # field 22: ticks after boot
        with open("/proc/uptime") as f:
            up = float(f.read().split()[0])
        return up - start / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _timings_line(t: dict, setup: float | None, total: float | None) -> str:
    parts = ([f"setup {setup:.2f}"] if setup is not None else []) + [
        f"{k} {v:.2f}" for k, v in t.items()]
    return "vtcm: timings (s): " + ", ".join(parts) + (
        f"; process total {total:.2f}" if total is not None else "")


def _collect(items) -> list[str]:

    paths = []
    for it in items:
        if os.path.isdir(it):
            paths += sorted(p for p in glob.glob(os.path.join(it, "*"))
                            if p.lower().endswith(LOG_SUFFIXES) and not os.path.isdir(p))
            # (a FIFO named like a log is listed: the reader names it as not a regular file)
        elif os.path.exists(it) or os.path.islink(it):  # a bad link: the reader names it
            paths.append(it)
        else:
            raise InputError(f"{it}: no such file or folder")
    if not paths:
        raise InputError("no .h5 logs found in " + ", ".join(items)
                         + " (a folder's subfolders are not searched: name them too)")
    return paths


def run(args) -> int:
    """Run ``vtcm estimate`` with parsed ``args``; returns the exit code."""
    check_seed(args.seed)
    if args.chunk is not None and args.chunk < 1:
        raise InputError("--chunk: must be >= 1")
    check_range("--sigma-points", args.sigma_points, 8, MAX_SIGMA_POINTS)
    check_output_file(args.out, "--out")
    paths = _collect(args.logs)


    prior = load_prior(args.prior, default_gp=args.gp)
    chunk = args.chunk or (1024 if jax.default_backend() == "gpu" else 32)
    chunk = min(chunk, len(paths))
    failed = []

    def on_error(path, msg):
        failed.append(path)
        tqdm.write(f"vtcm: error: {msg}", file=sys.stderr)

    def on_warning(msg):
        tqdm.write(f"vtcm: warning: {msg}", file=sys.stderr)

    bars = []

    kept = []

    def on_start(total, done):  # after the checks: a bad --out never shows a bar
        kept.append(done)
        desc = "estimate (the first chunk compiles)" if total > done else "estimate"
        bars.append(progress_bar(total=total, initial=done, desc=desc, unit="log"))

    def progress(n):
        bars[0].update(n)
        bars[0].set_description("estimate")

    timings = {} if args.timings else None
    setup = _since_process_start() if args.timings else None
    try:
        doc = reestimate(
            paths,
            prior=prior,
            out=args.out,
            chunk=chunk,
            seed=args.seed,
            options=F.FilterOptions(n_sigma=args.sigma_points),
            force=args.force,
            on_start=on_start,
            progress=progress,
            on_error=on_error,
            on_warning=on_warning,
            timings=timings,
        )
    finally:
        for b in bars:
            b.close()
    if timings is not None:
        print(_timings_line(timings, setup, _since_process_start()), file=sys.stderr)
    res = doc["results"]
    again = f" ({kept[0]} kept from the earlier run in it)" if kept and kept[0] else ""
    print(f"{len(res)} interactions estimated, {len(failed)} failed -> {args.out}{again}")
    gts = [(r["mass_mean"], r["gt_mass"]) for r in res.values() if "gt_mass" in r]
    if gts:

        m, g = np.array(gts).T
        print(
            f"mass error vs ground truth: median {np.median(np.abs(m - g) / g) * 100:.1f} %, "
            f"MSE {np.mean((m - g) ** 2):.4g} kg^2"
        )
    return 1 if failed else 0  # only this run's files count
