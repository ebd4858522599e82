"""``vtcm demo``: the whole framework on the built-in object set, with the paper's figures."""

from __future__ import annotations

import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from vtcm_jax import cmgp
from vtcm_jax import filter as F
from vtcm_jax.cli.common import (
    MAX_FORCE_NOISE,
    MAX_ORDERS,
    MAX_PUSHES,
    MAX_SIGMA_POINTS,
    add_command,
    check_alpha,
    progress_bar,
)
from vtcm_jax.errors import InputError, check_range, check_seed
from vtcm_jax.io.files import check_output_dir, write_json_atomic
from vtcm_jax.io.priors import save_gp_dataset
from vtcm_jax.loop import surprise as S
from vtcm_jax.loop.lifelong import LoopConfig
from vtcm_jax.pipelines import demo as X
from vtcm_jax.pipelines import report
from vtcm_jax.pipelines import sequential as Q
from vtcm_jax.sim.sets import load_objects
from vtcm_jax.util.padding import capacity

_HELP = """\
Run predictive cross-modal exploration end to end (the paper's Fig. 2): for every object of the
set, in MuJoCo MJX on this machine, take three initial views of the whole scene (a ZED 2i-like
stereo model; --perception oracle: the object's pixels only), cut the object out (RANSAC table
plane, voxel cluster), fit a superquadric (EMS, the cluster's stray points as its outliers),
predict a mass prior with the CM-GP, choose a push on the fitted boundary (25 mm/s for 5 s),
push, infer pose and mass with the dual filter (C = 100 sigma points, 64x64 depth images + 2-D
forces every 0.1 s), compute the surprise and add the point to the GP's dataset when surprise >=
alpha; and three baselines: the flat prior N(0.5, 0.25^2) kg, a constant prior at the set's own
mean and variance of the true masses (evaluation only), and a GP trained on every point.

Writes to --out: summary.json (per object in visiting order: name, gt_mass, prior_mean,
prior_std, final_mass_cm, final_mass_flat, t_converge_cm, t_converge_flat [s until the estimate
stays within 10 % of the truth, null if never], surprise, added; overall: mse_final_cm,
mse_final_flat [kg^2], mass_mse_cm / _flat / _set [T+1, kg^2: the Fig. 5 curves, mean over
objects at every step], mse_early_* [their mean over the first 1 s], gp_calibration_z2 [mean
(mu_H - mu_0)^2 / (sigma_0^2 + sigma_H^2) over the objects after the first; 1 when the prior is
calibrated], gp_calibration_z2_true [the same with the true mass], gp_mse_surprise, gp_mse_all
[one per interaction], data_used_fraction, seconds), cmgp.json (the surprise GP's dataset, used
by `vtcm estimate --prior cm`), and fig5_mass_mse.png, fig6_cmgp.png (6a-c),
fig7_cmgp_scale.png. Per object also robot_time_s and pushes (the CM arm; _flat: the flat arm):
the robot time of its pushes in s (each push's 0.3 s approach and contact, 2 s of repositioning
before every push after the first) and their count.
--orders K also runs K random object orders as one batched computation and reports the spread
of the CM-GP MSE after 15 interactions and of the data used (the paper's open question).
Units: m, kg, N, s.
"""


def register(subparsers) -> None:
    """Add the ``vtcm demo`` parser to ``sub`` (argparse subparsers) with ``func = run``."""
    p = add_command(subparsers, "demo", "run the framework end to end on an object set (MJX, CPU)",
                    _HELP)
    p.add_argument(
        "--out", default="vtcm_demo", metavar="DIR", help="output folder (default vtcm_demo)"
    )
    p.add_argument("--objects", default="paper30", metavar="paper30|household|SPEC.json",
                   help="object set: a built-in one or a JSON spec (below; default paper30)")
    p.add_argument(
        "--seed", type=int, default=0, help="seed of poses, pushes and noise (default 0)"
    )
    p.add_argument(
        "--orders",
        type=int,
        default=0,
        metavar="K",
        help="also run K random object orders at once (default 0: off; not with --max-pushes "
             "or --stop-std)",
    )
    p.add_argument("--sigma-points", type=int, default=100,
                   help="C, the Monte-Carlo sigma points of the dual filter (default 100)")
    p.add_argument("--surprise", default=None,
                   choices=("mahalanobis", "bayesian", "nll", "literal"),
                   help="surprise form (A20; default: the documented sweep's choice)")
    p.add_argument("--alpha", type=float, default=None,
                   help="surprise threshold, in the form's units: Mahalanobis "
                        f"dimensionless, NLL and Bayesian nats, literal kg^4 (default "
                        f"{S.ALPHA:g}, the documented sweep's choice)")
    p.add_argument("--cm-gp", default=cmgp.DEFAULT_MODEL,
                   choices=tuple(cmgp.MODELS),
                   help="CM-GP model: robust-mean (default: mass in kg, the flat prior as the "
                        "GP's prior, hyperpriors, and from 4 objects on the set's mean mass "
                        "fitted under a heavy-tailed prior, so sets far from 0.5 kg are "
                        "learned), calibrated (the same with the mean fixed at 0.5 kg), "
                        "learned-mean (the mean integrated under a Gaussian prior), "
                        "density (the calibrated GP averaged with a GP of "
                        "ln density, kg/m^3, by their evidence), volume-mean (robust-mean "
                        "whose mean is b + rho x volume, rho in kg/L), volume-average "
                        "(robust-mean and volume-mean averaged by their evidence: for sets "
                        "where mass follows volume) or plain (the A8 model)")
    p.add_argument("--mass-update", default="conjugate", choices=("conjugate", "liu-west"),
                   help="filter mass update: conjugate (Rao-Blackwellised, default) or liu-west")
    p.add_argument(
        "--force-noise",
        type=float,
        default=0.0,
        metavar="N",
        help="std of extra white force noise on top of the sensor model, N per 0.1 s reading "
             "(default 0: the sensor's own noise only)",
    )
    p.add_argument("--force-sensor", default="ft300", choices=X.FORCE_SENSORS,
                   help="ft300: the Robotiq FT 300-S model (datasheet noise, untared offset, "
                        "drift, low-pass, 0.01 N steps) after a 0.3 s zero-load approach, tared "
                        "by the filter (default); ideal: the servo force plus --force-noise "
                        "(the old model: --force-sensor ideal --force-noise 0.3)")
    p.add_argument("--perception", default="realistic", choices=X.PERCEPTION,
                   help="realistic: whole-scene ZED 2i stereo views (table, pad, holes, flying "
                        "pixels) segmented for EMS (default); oracle: the object's pixels only "
                        "(the ablation)")
    p.add_argument("--push-choice", default="stable", choices=X.PUSH_CHOICES,
                   help="stable: one of the 4 most stable boundary pushes at random (default); "
                        "info: of the 16 most stable, the one whose 5 s of forces are expected to "
                        "tell most about the mass (nats, closed form over the pose belief), "
                        "from the belief before each push")
    p.add_argument("--max-pushes", type=int, default=1, metavar="P",
                   help="most pushes per object, 5 s each (default 1, as the paper); each "
                        "after the first is chosen from the belief the last one left, on the "
                        "object where it left it")
    p.add_argument("--stop-std", type=float, default=None, metavar="S",
                   help="stop pushing an object once its mass posterior's relative std "
                        "sigma/mu is <= S (a fraction, e.g. 0.03; default: never stop early)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``vtcm demo`` with parsed ``args``; returns the exit code."""

    check_seed(args.seed)  # before any folder is made
    check_range("--orders", args.orders, 0, MAX_ORDERS)
    check_range("--sigma-points", args.sigma_points, 8, MAX_SIGMA_POINTS)
    if args.alpha is not None:
        check_alpha(args.alpha, args.surprise or S.FORM)
    check_range("--force-noise", args.force_noise, 0, MAX_FORCE_NOISE, "N")
    check_range("--max-pushes", args.max_pushes, 1, MAX_PUSHES)
    if args.stop_std is not None and not 0 < args.stop_std < 1:
        raise InputError(f"--stop-std: must be a fraction in (0, 1), got {args.stop_std}")
    sequential = args.max_pushes > 1 or args.stop_std is not None
    if sequential and args.orders:
        raise InputError("--orders: not with --max-pushes > 1 or --stop-std (the pushes of a "
                         "sequence depend on the order's priors)")
    check_output_dir(args.out, "--out")

    specs = load_objects(args.objects)
    if len(specs) < 2:
        raise InputError("--objects: the loop needs at least 2 objects")
    os.makedirs(args.out, exist_ok=True)
    t0 = time.time()
    n = len(specs)
    cap = capacity(n, minimum=8)
    say = lambda msg: tqdm.write(msg, file=sys.stderr)
    params = F.default_params()
    opts = F.FilterOptions(n_sigma=args.sigma_points, mass_update=args.mass_update)
    form = args.surprise or S.FORM
    alpha = S.ALPHA if args.alpha is None else args.alpha
    loop_kw = dict(options=opts, capacity=cap, form=form, cm_gp=args.cm_gp)
    key = jax.random.PRNGKey(args.seed)
    # the same filter key for both arms: common random numbers (pipelines.demo.run_loop)
    k_filter, k_orders = jax.random.split(key)
    gt = np.asarray([s.mass for s in specs], np.float64)
    if sequential:
        arms = _sequences(args, specs, k_filter, params, alpha, loop_kw, say, t0)
    else:
        arms = _single_push(args, specs, k_filter, params, alpha, loop_kw, say, t0)
    prep, hist, gp_s, gp_all, flat_m, flat_v, set_m, dt, robot = arms
    spread = None
    if args.orders:
        rng = np.random.default_rng(args.seed)
        orders = jnp.asarray(np.stack([rng.permutation(n) for _ in range(args.orders)]))
        with progress_bar(total=1, desc=f"{args.orders} orders (batched)") as bar:
            hk, _, _ = X.run_orders(prep.data, orders, jax.random.split(k_orders, args.orders),
                                         params, alpha=alpha, **loop_kw)
            jax.block_until_ready(hk)
            bar.update()
        spread = report.order_spread(hk)
    seconds = time.time() - t0
    names = [sp.name for sp in specs]
    doc = report.summary(names, gt, hist, flat_m, flat_v, dt, seconds, orders=spread,
                         set_means=set_m, alpha=alpha, form=form, robot=robot)
    write_json_atomic(os.path.join(args.out, "summary.json"), doc)
    keep = np.asarray(gp_s.mask)
    save_gp_dataset(
        os.path.join(args.out, "cmgp.json"),
        np.asarray(gp_s.X)[keep],
        np.asarray(gp_s.y)[keep],
        extra={"note": "surprise CM-GP dataset from vtcm demo", "model": args.cm_gp},
    )
    figs = report.figures(args.out, gt, hist, flat_m, dt, gp_s, gp_all, alpha=alpha)
    print(
        f"{n} objects in {seconds:.0f} s -> {args.out}/summary.json, "
        + ", ".join(os.path.basename(f) for f in figs)
    )
    print(
        f"mass MSE over the first 1 s: with CM {doc['mse_early_cm']:.4g} kg^2, flat "
        f"{doc['mse_early_flat']:.4g}, set prior {doc['mse_early_set']:.4g}; CM-GP calibration "
        f"mean z^2 {doc['gp_calibration_z2']:.2f} (true mass: {doc['gp_calibration_z2_true']:.2f})"
    )
    print(
        f"final mass MSE: with CM {doc['mse_final_cm']:.4g} kg^2, "
        f"flat {doc['mse_final_flat']:.4g} kg^2; "
        f"mean time to 10 %: with CM {doc['mean_t_converge_cm']:.2f} s, flat "
        f"{doc['mean_t_converge_flat']:.2f} s"
    )
    pushes = lambda arm: np.mean([o["pushes" + arm] for o in doc["objects"]])
    print(f"robot time per object: with CM {doc['mean_robot_time_s_cm']:.1f} s "
          f"({pushes(''):.2f} pushes), flat {doc['mean_robot_time_s_flat']:.1f} s "
          f"({pushes('_flat'):.2f} pushes)")
    j = min(15, n) - 1
    print(
        f"CM-GP MSE after {j + 1} interactions: surprise {doc['gp_mse_surprise'][j]:.4g}, "
        f"all points {doc['gp_mse_all'][j]:.4g}; data used {100 * doc['data_used_fraction']:.0f} %"
    )
    if spread:
        g = spread["gp_mse_surprise"]
        print(
            f"{spread['K']} orders: CM-GP MSE after {spread['after_interactions']} interactions "
            f"{g['mean']:.4g} +- {g['std']:.4g} (min {g['min']:.4g}, max {g['max']:.4g}); "
            "data used "
            f"{100 * spread['data_used_fraction']['mean']:.0f} +- "
            f"{100 * spread['data_used_fraction']['std']:.0f} %"
        )
    return 0


def _single_push(args, specs, k_filter, params, alpha, loop_kw, say, t0):
    """One push per object (the paper's): every push simulated first, then the loop as one
    compiled scan and the constant-prior arms as batches."""
    n = len(specs)
    with progress_bar(total=n, desc="look, fit, push (MJX)", unit="obj") as bar:
        prep = X.prepare(specs, seed=args.seed, sigma_force=args.force_noise,
                         perception=args.perception, force_sensor=args.force_sensor,
                         push_choice=args.push_choice, progress=bar.update,
                         status=bar.set_postfix_str)
    say(f"scene done in {time.time() - t0:.0f} s")
    gt = np.asarray(prep.data.gt_mass, np.float64)
    opts = loop_kw["options"]
    with progress_bar(total=3, desc="filter + lifelong CM-GP", unit="stage") as bar:
        flat = X.flat_baseline(prep.data, k_filter, params, options=opts)
        jax.block_until_ready(flat)
        bar.update()
        # what a user who knew the set's mass distribution would use (evaluation baseline)
        set_arm = X.constant_baseline(prep.data, k_filter, params, gt.mean(), gt.var(),
                                      options=opts)
        jax.block_until_ready(set_arm)
        bar.update()
        hist, gp_s, gp_all = X.run_loop(prep.data, jnp.arange(n), k_filter, params,
                                        alpha=alpha, **loop_kw)
        jax.block_until_ready(hist)
        bar.update()
    pushes = np.ones(n, int)
    one = (Q.robot_time(np.full(n, X.PUSH_S), pushes,
                        Q.approach_time(args.force_sensor, prep.dt)), pushes)
    return (prep, hist, gp_s, gp_all, flat.means[:, :, 3], flat.covs[:, :, 3, 3],
            set_arm.means[:, :, 3], prep.dt, dict(cm=one, flat=one))


def _sequences(args, specs, k_filter, params, alpha, loop_kw, say, t0):
    """Pushes chosen from the belief, object by object in the loop (its priors come from the
    GP so far) and batched over objects for the constant-prior arms
    (:mod:`vtcm_jax.pipelines.sequential`)."""
    n = len(specs)
    gt = np.asarray([s.mass for s in specs], np.float64)
    seen = X.look(specs, seed=args.seed, perception=args.perception)
    say(f"views and shape fits done in {time.time() - t0:.0f} s")
    kw = dict(params=params, max_pushes=args.max_pushes, stop_std=args.stop_std,
              push_choice=args.push_choice, sigma_force=args.force_noise,
              force_sensor=args.force_sensor)
    const = lambda m, v: Q.run_sequences(specs, seen, np.full(n, m), np.full(n, v),
                                         key=k_filter, options=loop_kw["options"], **kw)
    with progress_bar(total=2, desc="flat and set priors (MJX pushes, batched)",
                      unit="arm") as bar:
        flat = const(cmgp.PRIOR_MEAN, cmgp.PRIOR_VAR)
        bar.update()
        set_arm = const(gt.mean(), gt.var())
        bar.update()
    config = LoopConfig(**loop_kw)
    with progress_bar(total=n, desc="lifelong CM-GP (MJX pushes per object)",
                      unit="obj") as bar:
        hist, gp_s, gp_all, cm = Q.lifelong_sequences(specs, seen, k_filter, alpha=alpha,
                                                      config=config, progress=bar.update, **kw)
    robot = dict(cm=(cm.robot_time_s, cm.pushes), flat=(flat.robot_time_s, flat.pushes))
    return (None, hist, gp_s, gp_all, flat.mass_mean, flat.mass_var, set_arm.mass_mean,
            flat.dt, robot)
