"""Does the cross-modal prior pay? The lifelong loop's figures over object sets and seeds.

For every set and seed, the scene is prepared once (``pipelines.demo.prepare``: MJX pushes with
ray-cast images, the demo's defaults) and cached; then every arm filters the same observations
with the same Monte-Carlo draws (common random numbers):

* ``cm``: the CM-GP prior of the lifelong loop (surprise rule ``form``/``alpha``);
* ``flat``: the paper's flat prior N(0.5, 0.25^2);
* ``set``: a constant prior at the set's own mean and variance of the true masses.

Reported per run: each arm's mass MSE curve and its mean over the first 1 s and over the push,
mean time to 10 %, final error; the surprise GP's and the all-points GP's MSE after 15 objects;
the data used; the calibration mean z^2 (``report.calibration``).

``--sweep-seeds`` runs a grid of surprise forms and thresholds on seeds that are NOT reported, and
picks the default by a rule fixed in advance (:func:`choose`); ``--seeds`` are then reported
with the chosen (or the library's default) rule.

    python benchmarks/cross_modal.py --sets paper30,household --seeds 0,1,2,3,4 \
        --sweep-seeds 100,101 --out /tmp/vtcm-bench/cross_modal

Writes ``cross_modal.json`` and ``cross_modal.md`` to ``--out`` (outside the tree by default)
after every reported run, so a run cut short keeps what it measured. ``--cm-gp`` picks the loop's
CM-GP; ``--cache DIR`` lets runs of several models share the prepared scenes
(``benchmarks/run_gpu.sh cross`` runs the density average and the default on the same scenes).
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from vtcm_jax import cmgp
from vtcm_jax import filter as F
from vtcm_jax.loop import surprise as S
from vtcm_jax.pipelines import demo as X
from vtcm_jax.pipelines import report
from vtcm_jax.sim.sets import load_objects

AT = 15  # objects after which the GP's MSE is compared (the figure)
# thresholds per form on its own scale: Mahalanobis is chi^2_1 under a calibrated prior; the KL
# of a sharp posterior from a prior k times wider is about ln k - 1/2 nats; the NLL is shifted by
# 1/2 ln(2 pi sigma_0^2), about -1 to -2 for priors of 0.05-0.3 kg
GRID = {"mahalanobis": (0.125, 0.25, 0.5, 1.0), "bayesian": (2.0, 3.0, 4.0)}
# the issue's bound on the surprise GP's data use, per set: it bounds household's (paper30's
# target has none); a sweep without a bounded set bounds every set by DEFAULT_MAX_DATA
MAX_DATA = {"household": 0.6}
DEFAULT_MAX_DATA = 0.6


def set_label(set_name: str) -> str:
    """A built-in set's name, or a spec file's stem (its cache files and table rows)."""
    return os.path.splitext(os.path.basename(set_name))[0]


def prepared(set_name, seed, cache_dir):
    """The scene of set ``set_name`` (a built-in name or a JSON spec path) and ``seed``,
    prepared as ``vtcm demo`` does, cached in ``cache_dir``."""
    path = os.path.join(cache_dir, f"prep-{set_label(set_name)}-{seed}.pkl")
    if os.path.exists(path):
        with open(path, "rb") as f:
            prep = pickle.load(f)
        # scenes cached before the filter's paths started touching (F.touch_start, idempotent)
        model = F.touch_start(prep.data.model, prep.data.pose0)
        return prep._replace(data=prep.data._replace(model=model))
    prep = X.prepare(load_objects(set_name), seed=seed)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        pickle.dump(prep, f)
    os.replace(tmp, path)
    return prep


def run_one(prep, seed, *, form, alpha, cm_gp=cmgp.DEFAULT_MODEL, options=F.FilterOptions(),
            baselines=None, contact_gain=None):
    """All arms on one prepared scene; returns a flat dict of figures. ``cm_gp`` names the
    loop's CM-GP (``cmgp.MODELS``); ``contact_gain`` (if given) replaces the filter's
    push-model gain (the literal settings use 0)."""
    data, dt = prep.data, prep.dt
    if contact_gain is not None:
        push = data.model.push
        cg = jnp.full_like(push.contact_gain, contact_gain)
        data = data._replace(model=data.model._replace(push=push._replace(contact_gain=cg)))
    n = data.beta.shape[0]
    gt = np.asarray(data.gt_mass, np.float64)
    params = F.default_params()
    k_filter = jax.random.split(jax.random.PRNGKey(seed))[0]  # as vtcm demo
    if baselines is None:
        flat = X.flat_baseline(data, k_filter, params, options=options)
        cset = X.constant_baseline(data, k_filter, params, gt.mean(), gt.var(), options=options)
        baselines = (np.asarray(flat.means[:, :, 3]), np.asarray(cset.means[:, :, 3]))
    cap = max(8, 1 << int(np.ceil(np.log2(n))))
    hist, _, _ = X.run_loop(data, jnp.arange(n), k_filter, params, alpha=alpha, options=options,
                            capacity=cap, form=form, cm_gp=cm_gp)
    order = np.asarray(hist.order)
    arms = {"cm": np.asarray(hist.mass_mean), "flat": baselines[0][order],
            "set": baselines[1][order]}
    out = {a: report.arm_metrics(m, gt[order], dt) for a, m in arms.items()}
    early = report.early_mask(arms["cm"].shape[1], dt)
    for a, m in arms.items():  # per object in visiting order: where the prior pays (positions)
        out[a]["mse_early_objects"] = [
            float(v) for v in np.mean((m[:, early] - gt[order][:, None]) ** 2, 1)]
    j = min(AT, n) - 1
    out.update(
        gp_mse_surprise=float(hist.gp_mse_surprise[j]), gp_mse_all=float(hist.gp_mse_all[j]),
        data_used_at=float(hist.data_used[j]), data_used_final=float(hist.data_used[-1]),
        flat_prior_mse=float(np.mean((gt - 0.5) ** 2)), **report.calibration(hist, gt))
    return out, baselines


def choose(rows):
    """The rule, fixed before the sweep ran: among (form, alpha) whose surprise GP used at most
    :data:`MAX_DATA` of the objects by the end on each bounded set (mean over its sweep runs;
    every set at :data:`DEFAULT_MAX_DATA` when none is bounded), the lowest mean ratio, over
    all runs, of the surprise GP's MSE after 15 objects to the all-points GP's; ties go to less
    data. Each run names its ``set`` (:func:`set_label`)."""
    sets = {r["set"] for runs in rows.values() for r in runs}
    bounds = {s: b for s, b in MAX_DATA.items() if s in sets} or dict.fromkeys(
        sets, DEFAULT_MAX_DATA)
    best = None
    for (form, alpha), runs in rows.items():
        ok = all(np.mean([r["data_used_final"] for r in runs if r["set"] == s]) <= b
                 for s, b in bounds.items())
        used = np.mean([r["data_used_final"] for r in runs])
        ratio = np.mean([r["gp_mse_surprise"] / r["gp_mse_all"] for r in runs])
        if ok and (best is None or (ratio, used) < best[0]):
            best = ((ratio, used), form, alpha)
    return (best[1], best[2]) if best else (S.FORM, S.ALPHA)


def sweep_table(rows) -> str:
    """Per (form, alpha) of the sweep: the means :func:`choose` ranks by, over all its runs."""
    lines = ["| form, alpha | surprise / all-points GP MSE | data used | early CM / flat |",
             "|" + "---|" * 4]
    for (form, alpha), runs in rows.items():
        lines.append(
            f"| {form} {alpha:g} | "
            f"{np.mean([r['gp_mse_surprise'] / r['gp_mse_all'] for r in runs]):.2f} | "
            f"{100 * np.mean([r['data_used_final'] for r in runs]):.0f} % | "
            f"{np.mean([r['cm']['mse_early'] / r['flat']['mse_early'] for r in runs]):.2f} |")
    return "\n".join(lines)


def _mean(rows, f):
    return float(np.mean([f(r) for r in rows]))


POSITIONS = ((1, 1), (2, 4), (5, 12), (13, 10**6))  # visiting positions, 1-based, inclusive


def by_position(res) -> str:
    """Early MSE per arm over blocks of visiting positions (means over objects and seeds), from
    the runs that hold ``mse_early_objects``: what the prior gives before and after the GP has
    seen a few objects."""
    lines = ["| set | positions | early MSE cm / flat / set (kg^2) | cm/flat, cm/set |",
             "|" + "---|" * 4]
    for set_name, rows in res.items():
        if not all("mse_early_objects" in r["cm"] for r in rows):
            continue  # older runs hold no per-object figures: no block over fewer seeds
        n = len(rows[0]["cm"]["mse_early_objects"])
        for a, b in POSITIONS:
            if a > n:
                break
            e = {arm: float(np.mean([r[arm]["mse_early_objects"][a - 1:b] for r in rows]))
                 for arm in ("cm", "flat", "set")}
            span = f"{a}" if min(b, n) == a else f"{a}-{min(b, n)}"
            lines.append(f"| {set_name} | {span} | {e['cm']:.4g} / {e['flat']:.4g} / "
                         f"{e['set']:.4g} | {e['cm'] / e['flat']:.2f}, {e['cm'] / e['set']:.2f} |")
    return "\n".join(lines) if len(lines) > 2 else ""


def table(res) -> str:
    lines = ["| set | seeds | early MSE cm / flat / set (kg^2) | cm/flat, cm/set | worst step "
             "cm/flat | t10 cm / flat / set (s) | GP MSE@15 surprise / all | data used | "
             "z^2 (filter / true) |", "|" + "---|" * 9]
    for set_name, rows in res.items():
        e = {a: _mean(rows, lambda r, a=a: r[a]["mse_early"]) for a in ("cm", "flat", "set")}
        t = {a: _mean(rows, lambda r, a=a: r[a]["mean_t_converge"]) for a in ("cm", "flat", "set")}
        worst = max(np.max(np.asarray(r["cm"]["mass_mse"]) / np.asarray(r["flat"]["mass_mse"]))
                    for r in rows)
        gs, ga = _mean(rows, lambda r: r["gp_mse_surprise"]), _mean(rows, lambda r: r["gp_mse_all"])
        lines.append(
            f"| {set_name} | {len(rows)} | {e['cm']:.4g} / {e['flat']:.4g} / {e['set']:.4g} | "
            f"{e['cm'] / e['flat']:.2f}, {e['cm'] / e['set']:.2f} | {worst:.2f} | "
            f"{t['cm']:.2f} / {t['flat']:.2f} / {t['set']:.2f} | {gs:.4g} / {ga:.4g} "
            f"({gs / ga:.2f}x) | {100 * _mean(rows, lambda r: r['data_used_final']):.0f} % | "
            f"{_mean(rows, lambda r: r['gp_calibration_z2']):.2f} / "
            f"{_mean(rows, lambda r: r['gp_calibration_z2_true']):.2f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default="paper30,household",
                    help="comma-separated built-in set names or JSON spec paths (--objects)")
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--sweep-seeds", default="", help="seeds of the surprise sweep (not reported)")
    ap.add_argument("--out", default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "vtcm-bench",
                                                  "cross_modal"))
    ap.add_argument("--form", default=None, help="report with this form (default: sweep/library)")
    ap.add_argument("--alpha", type=float, default=None)
    ap.add_argument("--literal", action="store_true",
                    help="every arm with the paper's literal settings (pipelines.study.LITERAL: "
                         "joint weights, plain 1/C draws, Liu-West h^2 V, contact_gain 0, the "
                         "printed surprise at --alpha, default the library's)")
    ap.add_argument("--cm-gp", default=cmgp.DEFAULT_MODEL,
                    choices=cmgp.LOOP_MODELS,
                    help="the loop's CM-GP model (vtcm demo --cm-gp)")
    ap.add_argument("--cache", default=None,
                    help="folder of the prepared scenes (default --out): runs of other models "
                         "on the same scenes share it")
    ap.add_argument("--merge", nargs="+", metavar="JSON", default=None,
                    help="no runs: join these cross_modal.json files of one model, form and "
                         "alpha (e.g. seeds run in separate calls) into --out's table")
    args = ap.parse_args(argv)
    if args.merge:
        return merge(args)
    os.makedirs(args.out, exist_ok=True)
    cache = args.cache or args.out
    os.makedirs(cache, exist_ok=True)
    gp_kw = dict(cm_gp=args.cm_gp)
    from vtcm_jax.cli import avoid_cpu_wedge
    from vtcm_jax.util import compile_cache

    avoid_cpu_wedge()  # before the first computation: XLA's CPU pool can wedge (cli.main)
    compile_cache.enable()  # each (form, set size) compiles once per machine
    sets = args.sets.split(",")
    seeds = [int(s) for s in args.seeds.split(",") if s]
    sweep_seeds = [int(s) for s in args.sweep_seeds.split(",") if s]
    t0 = time.time()
    dev = jax.devices()[0]
    doc = dict(machine=f"{platform.node()} ({os.cpu_count()} CPUs), {dev} ({dev.device_kind})",
               jax=jax.__version__, date=time.strftime("%Y-%m-%d"), sets=sets, seeds=seeds,
               sweep_seeds=sweep_seeds, cm_gp=args.cm_gp)
    form, alpha = args.form or S.FORM, S.ALPHA if args.alpha is None else args.alpha
    if sweep_seeds:
        rows = {}
        for set_name in sets:
            for seed in sweep_seeds:
                prep = prepared(set_name, seed, cache)
                base = None
                for f, alphas in GRID.items():
                    for a in alphas:
                        r, base = run_one(prep, seed, form=f, alpha=a, baselines=base,
                                          **gp_kw)
                        r["set"] = set_label(set_name)
                        rows.setdefault((f, a), []).append(r)
                        print(f"sweep {set_name} seed {seed} {f} alpha {a:g}: GP@15 "
                              f"{r['gp_mse_surprise']:.4g}/{r['gp_mse_all']:.4g}, data "
                              f"{100 * r['data_used_final']:.0f} %, early cm/flat "
                              f"{r['cm']['mse_early'] / r['flat']['mse_early']:.2f}, steps "
                              f"cm/flat {r['cm']['mse_steps'] / r['flat']['mse_steps']:.2f}, "
                              f"z2 {r['gp_calibration_z2']:.2f}",
                              file=sys.stderr, flush=True)
        if args.form is None:
            form, alpha = choose(rows)
        doc["sweep"] = [dict(form=f, alpha=a, runs=rs) for (f, a), rs in rows.items()]
        print(sweep_table(rows) + f"\nchosen: {form} alpha {alpha:g}", file=sys.stderr, flush=True)
    lit = {}
    if args.literal:
        from vtcm_jax.pipelines.study import LITERAL

        lit = dict(options=LITERAL["options"], contact_gain=LITERAL["contact_gain"])
        form = LITERAL["form"]
        doc["literal"] = dict(filter_options=LITERAL["options"]._asdict(),
                              contact_gain=LITERAL["contact_gain"])
    doc.update(form=form, alpha=alpha)
    res = {}
    md = write(args, doc, res, form, alpha, t0)  # the sweep's, if no seeds are reported
    for set_name in sets:
        for seed in seeds:
            prep = prepared(set_name, seed, cache)
            r, _ = run_one(prep, seed, form=form, alpha=alpha, **lit, **gp_kw)
            r["seed"] = seed
            res.setdefault(set_label(set_name), []).append(r)
            print(f"{set_name} seed {seed}: early cm/flat {r['cm']['mse_early']:.4g}/"
                  f"{r['flat']['mse_early']:.4g}, GP@15 {r['gp_mse_surprise']:.4g}/"
                  f"{r['gp_mse_all']:.4g}, z2 {r['gp_calibration_z2']:.2f}", file=sys.stderr,
                  flush=True)
            md = write(args, doc, res, form, alpha, t0)  # after every run: a cut run keeps it
    print(md)
    return 0


def _merge_error(msg: str):
    """Bad ``--merge`` input: one line on stderr, exit status 2."""
    print(f"cross_modal.py --merge: {msg}", file=sys.stderr)
    raise SystemExit(2)


def merge(args) -> int:
    """Join runs of one CM-GP, form and alpha from several JSONs (one row per set and seed;
    a seed met twice is an error) and write them as one cross_modal.json / .md."""
    docs = []
    for path in args.merge:
        try:
            with open(path) as f:
                docs.append(json.load(f))
        except (OSError, ValueError) as e:
            _merge_error(f"cannot read {path}: {e}")
        if not isinstance(docs[-1], dict) or "results" not in docs[-1]:
            _merge_error(f"{path} is not a cross_modal.json")
    same = ("cm_gp", "form", "alpha", "literal", "machine", "jax")
    keys = {tuple(json.dumps(d.get(k)) for k in same) for d in docs}
    if len(keys) != 1:
        _merge_error(f"the files differ in {', '.join(same)}: {sorted(keys)}")
    res = {}
    for d in docs:
        for set_name, rows in d["results"].items():
            for r in rows:
                if r["seed"] in {q["seed"] for q in res.get(set_name, [])}:
                    _merge_error(f"{set_name} seed {r['seed']} twice")
                res.setdefault(set_name, []).append(r)
    for rows in res.values():
        rows.sort(key=lambda r: r["seed"])
    first = docs[0]
    doc = {k: first[k] for k in same + ("sweep_seeds",) if k in first}
    dates = sorted({d["date"] for d in docs})
    doc.update(date=dates[0] if len(dates) == 1 else f"{dates[0]} to {dates[-1]}",
               sets=sorted(res), seeds=sorted({r["seed"] for rs in res.values() for r in rs}),
               merged=list(args.merge), seconds_each=[d["seconds"] for d in docs])
    args.cm_gp, args.literal = first["cm_gp"], bool(first.get("literal"))
    os.makedirs(args.out, exist_ok=True)
    print(write(args, doc, res, first["form"], first["alpha"], time.time()
                - sum(d["seconds"] for d in docs)))
    return 0


def write(args, doc, res, form, alpha, t0) -> str:
    """Write cross_modal.json and .md (atomically) with the runs so far; returns the table."""
    doc["results"] = res
    doc["seconds"] = time.time() - t0
    md = (f"Cross-modal figures{', literal settings' if args.literal else ''}, CM-GP "
          f"{args.cm_gp}, surprise "
          f"{form} alpha {alpha:g}; {doc['machine']}, jax "
          f"{doc['jax']}, {doc['date']}, {doc['seconds']:.0f} s (with the preparation of "
          "scenes not in the cache).\n\n"
          + table(res) + "\n")
    if pos := by_position(res):
        md += "\nBy visiting position:\n\n" + pos + "\n"
    for name, text in (("cross_modal.json", json.dumps(doc, indent=1)), ("cross_modal.md", md)):
        tmp = os.path.join(args.out, name + ".tmp")
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, os.path.join(args.out, name))
    return md


if __name__ == "__main__":
    raise SystemExit(main())
