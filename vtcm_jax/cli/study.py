"""``vtcm study``: when does the cross-modal prior pay? (vtcm_jax.pipelines.study)"""

from __future__ import annotations

import argparse
import os

from vtcm_jax.cli.common import (
    MAX_ORDERS,
    MAX_SEEDS,
    MAX_SIGMA_POINTS,
    MAX_STUDY_OBJECTS,
    MAX_STUDY_STEPS,
    check_alpha,
    progress_bar,
)
from vtcm_jax.cmgp import DEFAULT_MODEL, LOOP_MODELS
from vtcm_jax.errors import InputError, check_range, check_seed
from vtcm_jax.io.files import check_output_dir

_HELP = """\
Sweep shape-mass predictability against force-sensor noise and measure what the cross-modal
prior buys (vtcm_jax.pipelines.study). Each cell: SEEDS sets of OBJECTS analytic pushes (random
superquadrics; mass = volume x a density with ln density ~ N(ln 400 kg/m^3, s^2)), each set
visited in ORDERS random orders by the lifelong loop, beside the flat prior N(0.5, 0.25^2 kg^2)
and a constant prior at the set's own mean and spread of masses. One compiled program serves
every cell (vmapped over seeds and orders).

--predictability: comma-separated s, the std of ln density across a set (0: mass follows
                  volume exactly; 1: a factor e either way)
--force-noise:    comma-separated force-sensor noise, N per component (the filter is told it)
Output (--out DIR): study.json (settings; per cell the per-seed metrics, their means and 95 %
bootstrap intervals over seeds: early_ratio_flat / early_ratio_set = CM arm's mean mass MSE
(kg^2) over the first 1 s over the flat / set arm's; dt10_flat = flat minus CM mean time to
within 10 %, s; gp_ratio = surprise GP's MSE over the all-points GP's after the last object;
data_used = fraction of objects in the surprise GP) and study.png. On the 2-core CPU the
default 4 x 4 grid takes tens of minutes; it runs outside CI.
"""


def _floats(flag: str, text: str, lo: float, hi: float) -> list[float]:
    try:
        vals = [float(v) for v in text.split(",")]  # an empty item is a typo: refused
    except ValueError:
        raise InputError(f"{flag}: expected comma-separated numbers, got {text!r}") from None
    if not vals or not all(lo <= v <= hi for v in vals):
        raise InputError(f"{flag}: every value must be in [{lo:g}, {hi:g}], got {text!r}")
    return vals


def register(subparsers) -> None:
    """Add ``vtcm study`` to the CLI's subparsers."""
    p = subparsers.add_parser("study", help="when does the cross-modal prior pay? (a sweep)",
                              description=_HELP,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="vtcm_study", metavar="DIR",
                   help="output folder (default vtcm_study)")
    p.add_argument("--predictability", default=None, metavar="S,...",
                   help="std of ln density across a set, each in [0, 3] (default 0,0.33,0.67,1)")
    p.add_argument("--force-noise", default=None, metavar="N,...",
                   help="force noise, N, each in [0.001, 20] (default 0.1,0.5,1,2)")
    p.add_argument("--seeds", type=int, default=5,
                   help=f"sets per cell, 2 to {MAX_SEEDS} (default 5)")
    p.add_argument("--orders", type=int, default=3, help="visiting orders per set (default 3)")
    p.add_argument("--objects", type=int, default=15, help="objects per set (default 15)")
    p.add_argument("--steps", type=int, default=50,
                   help=f"push steps of 0.1 s, 2 to {MAX_STUDY_STEPS} (default 50)")
    p.add_argument("--sigma-points", type=int, default=100,
                   help="C, the Monte-Carlo sigma points of the dual filter (default 100)")
    p.add_argument("--surprise", choices=("mahalanobis", "literal", "nll", "bayesian"),
                   default=None,
                   help="surprise form (default: the library's, vtcm_jax.loop.surprise)")
    p.add_argument("--alpha", type=float, default=None,
                   help="surprise threshold, in the form's units (as vtcm demo; default 0.5)")
    p.add_argument("--literal", action="store_true",
                   help="the paper's literal settings (vtcm_jax.pipelines.study.LITERAL): joint "
                        "vision + touch weights, plain 1/C draws, contact_gain 0, the printed "
                        "surprise")
    p.add_argument("--cm-gp", default=DEFAULT_MODEL, choices=LOOP_MODELS,
                   help=f"the loop's CM-GP model, as vtcm demo --cm-gp (default {DEFAULT_MODEL})")
    p.add_argument("--seed", type=int, default=0, help="seed (integer >= 0, default 0)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run the sweep, write study.json and study.png; exit code 0."""
    check_seed(args.seed)
    from vtcm_jax.pipelines import study

    pred = (list(study.PREDICTABILITY) if args.predictability is None
            else _floats("--predictability", args.predictability, 0.0, 3.0))
    noise = (list(study.FORCE_NOISE) if args.force_noise is None
             else _floats("--force-noise", args.force_noise, 1e-3, 20.0))
    for flag, v, lo, hi in (("--seeds", args.seeds, 2, MAX_SEEDS),
                            ("--orders", args.orders, 1, MAX_ORDERS),
                            ("--objects", args.objects, 3, MAX_STUDY_OBJECTS),
                            ("--steps", args.steps, 2, MAX_STUDY_STEPS)):
        check_range(flag, v, lo, hi)
    check_range("--sigma-points", args.sigma_points, 8, MAX_SIGMA_POINTS)
    if args.alpha is not None:
        check_alpha(args.alpha, args.surprise or "mahalanobis")
    check_output_dir(args.out, "--out")
    import time

    from vtcm_jax import filter as F
    from vtcm_jax.io.files import write_json_atomic

    t0 = time.time()
    with progress_bar(total=len(pred) * len(noise), desc="study (the first cell compiles)",
                      unit="cell") as bar:
        def step(n):
            bar.set_description("study")
            bar.update(n)

        kw = dict(study.LITERAL) if args.literal else dict(options=F.FilterOptions())
        kw["options"] = kw["options"]._replace(n_sigma=args.sigma_points)
        kw["form"] = args.surprise or kw.get("form")
        doc = study.run_study(predictability=pred, force_noise=noise, seeds=args.seeds,
                              orders=args.orders, n_objects=args.objects, steps=args.steps,
                              seed=args.seed, alpha=args.alpha, cm_gp=args.cm_gp,
                              progress=step, **kw)
    doc["wall_s"] = time.time() - t0  # on this machine, compile included
    os.makedirs(args.out, exist_ok=True)
    write_json_atomic(os.path.join(args.out, "study.json"), doc)
    study.figure(doc, os.path.join(args.out, "study.png"))
    print(f"{len(doc['cells'])} cells in {doc['wall_s']:.0f} s -> "
          f"{os.path.join(args.out, 'study.json')}, study.png")
    return 0
