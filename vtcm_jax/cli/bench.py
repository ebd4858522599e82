"""``vtcm bench``: run the benchmark scripts of a source checkout (CPU sizes by default)."""

from __future__ import annotations

import os
import subprocess
import sys

from vtcm_jax.cli.common import add_command
from vtcm_jax.errors import InputError
from vtcm_jax.io.files import bench_results_dir, check_output_dir

_HELP = """\
Run the benchmark set in benchmarks/ (a source checkout is needed; the scripts are not part of
the installed package): shape fit (EMS vs SciPy), render + log-likelihood (vs NumPy), dual
filter (vs the NumPy loop filter), UKF pose filter (vs filterpy), batch re-estimation from logs
(vs the NumPy filter), CM-GP (vs scikit-learn), push model, MJX rollouts, the roofline (each
kernel against the measured bandwidth and scatter limits), the B / C / N sweep and the
persistent compilation cache (two fresh `vtcm fit-shape --batch` processes). Each script
times compilation and execution apart and writes NAME-BACKEND.json with the machine, device,
versions and date into a results folder outside the source tree (--out, default
$XDG_DATA_HOME/vtcm_jax/bench/DATE-TIME, printed), so the committed benchmarks/results/ tables
stay as they are; --update-tables writes into benchmarks/results/ instead (maintainers, to
refresh the committed figures). --quick runs small sizes (a few minutes on a laptop CPU);
the default runs the CPU sizes of benchmarks/README.md; --gpu the GPU sizes (for one budgeted
GPU run see benchmarks/run_gpu.sh).
"""

_SETS = {
    "quick": [
        ["bench_shape.py", "--sizes", "1,8", "--ref-clouds", "2"],
        ["bench_render.py", "--sizes", "1,10"],
        ["bench_filter.py", "--sizes", "1,10", "--ref-interactions", "1"],
        ["bench_ukf.py", "--sizes", "1,2", "--steps", "10", "--ref-steps", "1"],
        [
            "bench_reestimate.py",
            "--sizes",
            "1,2",
            "--unique",
            "2",
            "--steps",
            "10",
            "--ref-interactions",
            "1",
        ],
        ["bench_cmgp.py", "--quick"],
        ["bench_push.py"],
        ["roofline.py", "--quick"],
        ["bench_compile_cache.py", "--clouds", "8", "--no-control"],
    ],
    "cpu": [
        ["bench_shape.py", "--sizes", "1,64"],
        ["bench_render.py", "--sizes", "1,100"],
        ["bench_filter.py", "--sizes", "1,100", "--ref-interactions", "1"],
        ["bench_ukf.py", "--sizes", "1,10", "--ref-steps", "3"],
        ["bench_reestimate.py", "--sizes", "1,32", "--ref-interactions", "2"],
        ["bench_cmgp.py"],
        ["bench_push.py"],
        ["bench_sim.py", "--sizes", "1,30"],
        ["roofline.py"],
        ["sweep.py"],
        ["bench_compile_cache.py"],
    ],
    "gpu": [
        ["bench_shape.py", "--sizes", "1,64,1024"],
        ["bench_render.py", "--sizes", "1,100,1000"],
        ["bench_filter.py", "--sizes", "1,100,1000", "--ref-interactions", "1"],
        ["bench_ukf.py", "--sizes", "1,100,1000", "--ref-steps", "2"],
        ["bench_reestimate.py", "--sizes", "1,100,1000", "--ref-interactions", "2"],
        ["bench_cmgp.py"],
        ["bench_push.py"],
        ["bench_sim.py", "--sizes", "1,30,1000"],
        ["roofline.py"],
        ["sweep.py", "--gpu-sizes"],
        ["bench_compile_cache.py"],
    ],
}


def _stem(script: str) -> str:
    return script.removesuffix(".py").removeprefix("bench_")


def register(subparsers) -> None:
    """Add the ``vtcm bench`` parser to ``sub`` (argparse subparsers) with ``func = run``."""
    p = add_command(subparsers, "bench", "run the benchmark set (source checkout)", _HELP)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--quick", action="store_true", help="small sizes")
    g.add_argument("--gpu", action="store_true", help="the GPU sizes")
    p.add_argument(
        "--only", default=None, help="comma-separated script names, e.g. filter,render,roofline"
    )
    w = p.add_mutually_exclusive_group()
    w.add_argument("--out", metavar="DIR", default=None,
                   help="results folder (default $XDG_DATA_HOME/vtcm_jax/bench/DATE-TIME)")
    w.add_argument("--update-tables", action="store_true",
                   help="write into benchmarks/results/ (the committed tables)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``vtcm bench`` with parsed ``args``; returns the exit code."""
    here = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    bdir = os.path.join(here, "benchmarks")
    if not os.path.isfile(os.path.join(bdir, "harness.py")):
        raise InputError(
            "vtcm bench needs a source checkout (benchmarks/ next to vtcm_jax/); "
            "clone the repository and `pip install -e .`"
        )
    scripts = _SETS["quick" if args.quick else "gpu" if args.gpu else "cpu"]
    if args.only is not None:
        want = {_stem(w.strip()) for w in args.only.split(",") if w.strip()}
        if not want:
            raise InputError("--only: no benchmark named (e.g. --only filter,render)")
        unknown = want - {_stem(s[0]) for s in scripts}
        if unknown:
            raise InputError(f"--only: unknown benchmark(s) {', '.join(sorted(unknown))}")
        scripts = [s for s in scripts if _stem(s[0]) in want]
    env = dict(os.environ)
    if args.update_tables:
        res = os.path.join(bdir, "results")  # the committed tables
    else:
        res = os.path.abspath(args.out or bench_results_dir())  # outside the source tree
        check_output_dir(res, "--out")
    env["BENCH_RESULTS"] = res  # every script writes through harness.py into it
    print(f"results -> {res}", flush=True)
    failed = []
    for cmd in scripts:  # one process per script: separate compilation caches and memory
        print(f"=== {' '.join(cmd)}", flush=True)
        rc = subprocess.call([sys.executable, *cmd], cwd=bdir, env=env)
        if rc:
            failed.append(cmd[0])
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    print(f"results in {res}")
    return 0
