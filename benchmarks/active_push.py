"""Choosing pushes by information gain, pushing again when unsure, stopping when sure.

Three arms per set and seed, each from the flat prior N(0.5, 0.25^2) kg (no CM-GP, so only the
pushes differ), in the MJX scene with the demo's sensing (realistic views, FT 300-S forces):

* ``stable``: today's choice, one of the 4 most stable boundary pushes at random, one 5 s push;
* ``stable_stop``: the same choice, pushes from the belief so far (of a length in
  :data:`SEGMENTS`, each with its most pushes), stopped by the stopping rule;
* ``info_stop``: the information-gain choice (``affordance.info_pushes``) with the same pushes
  and stopping rule.

The push length and the stopping threshold (relative posterior std) are chosen on
``--tune-seeds`` (not reported) by the rule of :func:`choose`; the rounds are pushed once and
every threshold is applied to them afterwards (``sequential.apply_stop``: exactly what stopping
online gives).

    python benchmarks/active_push.py --sets paper30,household --seeds 0,1,2,3,4 \
        --tune-seeds 100,101 --out /tmp/vtcm-bench/active_push

Writes ``active_push.json``, ``active_push.md``, ``active_push.png`` (time to 10 % and robot
time per arm), ``active_push_tradeoff.png`` (error against robot time over every push length and
threshold, on the reported seeds) and ``active_push_choices_SET.png`` (the chosen pushes on
fitted footprints) to ``--out``.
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
import numpy as np

from vtcm_jax import cmgp
from vtcm_jax import filter as F
from vtcm_jax.io.files import atomic_write, write_json_atomic
from vtcm_jax.pipelines import demo as X
from vtcm_jax.pipelines import report
from vtcm_jax.pipelines import sequential as Q
from vtcm_jax.sim.sets import load_objects
from vtcm_jax.util.cpu_flags import avoid_cpu_wedge

GRID = (0.01, 0.015, 0.02, 0.025, 0.03, 0.04, 0.05, 0.07, 0.1)  # relative std thresholds
SEGMENTS = {2.0: 3, 5.0: 2}  # push length (s) -> most pushes per object
ARMS = ("stable", "stable_stop", "info_stop")


def cached(path, make):
    if os.path.exists(path):
        with open(path, "rb") as f:
            return pickle.load(f)
    out = make()
    with open(path + ".tmp", "wb") as f:
        pickle.dump(out, f)
    os.replace(path + ".tmp", path)
    return out


def rounds_of(set_name, seed, segment, cache, only=None):
    """Every arm's rounds on one scene (cached) with pushes of ``segment`` s:
    ``{"stable": Rounds, "stable_seq": Rounds, "info_seq": Rounds}`` (or the keys ``only``),
    gt masses, the scene as seen."""
    rounds = SEGMENTS[segment]
    specs = load_objects(set_name)
    seen = cached(os.path.join(cache, f"seen-{set_name}-{seed}.pkl"),
                  lambda: X.look(specs, seed=seed))
    n = len(specs)
    prior = (np.full(n, cmgp.PRIOR_MEAN), np.full(n, cmgp.PRIOR_VAR))
    key = jax.random.fold_in(jax.random.PRNGKey(seed), 18)
    params = F.default_params()
    tag = str(rounds) if segment == 2.0 else f"{rounds}x{segment:g}s"

    def go(choice, r, seg):
        t = time.time()
        out = Q.run_rounds(specs, seen, *prior, key=key, params=params, push_choice=choice,
                           rounds=r, segment_s=seg)
        print(f"  {set_name} seed {seed} {choice} x{r}: {time.time() - t:.0f} s", flush=True)
        return out

    made = {  # arm -> (cache file, what makes it)
        "stable": ("stable", lambda: go("stable", 1, X.PUSH_S)),
        "stable_seq": (f"stable{tag}", lambda: go("stable", rounds, segment)),
        "info_seq": (f"info{tag}", lambda: go("info", rounds, segment)),
    }
    arms = {arm: cached(os.path.join(cache, f"r-{set_name}-{seed}-{name}.pkl"), make)
            for arm, (name, make) in made.items() if only is None or arm in only}
    return arms, np.array([s.mass for s in specs]), seen


def metrics(seq: Q.Sequence, gt) -> dict:
    err = np.abs(seq.mass_mean[:, -1] - gt) / gt
    t10 = report.converge_time(seq.mass_mean, gt, seq.dt)
    full = (seq.mass_mean.shape[1] - 1) * seq.dt
    return dict(median_rel_err=float(np.median(err)), p90_rel_err=float(np.quantile(err, 0.9)),
                robot_time_s=float(np.mean(seq.robot_time_s)),
                contact_s=float(np.mean(seq.contact_s)), pushes=float(np.mean(seq.pushes)),
                stopped=float(np.mean(seq.stopped)),
                t10_s=float(np.mean(np.where(np.isfinite(t10), t10, full))),
                converged=float(np.mean(np.isfinite(t10))))


def stop_bound(rounds: Q.Rounds, gt, slack: float = 1.1) -> dict:
    """What stopping could save on one push at best, knowing the truth; robot times (s) are
    means over objects, beside the full push's. The estimate is held from the stop on, so an
    object's final error is its error at the stop.

    * ``first``: each object stops at the first filter step at which its error is within
      ``slack`` x its own error after the full push: a lower bound for any rule that keeps
      every object within that factor of what the full push gives it (the oracle stops at
      lucky crossings, which no rule can see);
    * ``good``: the same, but at the first step from which the error stays within for good;
    * ``median``: a lower bound for any rule whose median final error is within ``slack`` x the
      full push's median (the issue's criterion): only ceil(n/2) objects need to be within
      that bar, so the ones that get there soonest are pushed, the rest not at all (objects
      within it at the prior cost nothing)."""
    seq = Q.apply_stop(rounds)
    err = np.abs(seq.mass_mean - gt[:, None]) / gt[:, None]  # [n, T+1], index k: k dt of contact
    n, T1 = err.shape
    e_full = float(np.median(err[:, -1]))

    def first_step(ok):  # [n, T+1] bool -> first True step (the last step if none)
        return np.where(ok.any(1), np.argmax(ok, 1), T1 - 1)

    own = err <= slack * err[:, -1:]
    stays = np.flip(np.logical_and.accumulate(np.flip(own, 1), 1), 1)  # within from k on
    cost = lambda k: Q.robot_time(k * seq.dt, 1, rounds.approach_s)
    full = float(np.mean(seq.robot_time_s))
    first = float(np.mean(cost(first_step(own))))
    good = float(np.mean(cost(first_step(stays))))
    bar = err <= slack * e_full
    c = np.where(bar[:, 0], 0.0, cost(first_step(bar)))
    c = np.where(bar.any(1), c, np.inf)  # never within the bar: never one of the half
    median = float(np.sum(np.sort(c)[: (n + 1) // 2]) / n)
    return dict(median_rel_err_full=e_full, bar=slack * e_full, robot_time_full_s=full,
                first_robot_time_s=first, first_ratio=first / full,
                good_robot_time_s=good, good_ratio=good / full,
                median_bound_robot_time_s=median, median_bound_ratio=median / full)


def evaluate(arms, gt, stop_std) -> dict:
    return {"stable": metrics(Q.apply_stop(arms["stable"]), gt),
            "stable_stop": metrics(Q.apply_stop(arms["stable_seq"], stop_std), gt),
            "info_stop": metrics(Q.apply_stop(arms["info_seq"], stop_std), gt)}


def choose(tune) -> tuple[float, float]:
    """The rule: of the push lengths :data:`SEGMENTS` and thresholds :data:`GRID` at which the
    information-gain arm's median final error, averaged over the tuning runs ``tune``
    (``{segment: [(rounds, gt), ...]}``), is at most the stable single push's (the issue asks
    for within 1.1x; 1.0 leaves room for seed noise), the one of least mean robot time; the
    longest push and the smallest threshold if none is. Returns ``(segment s, threshold)``."""
    best = None
    for seg, runs in tune.items():
        for s in GRID:
            ev = [evaluate(a, g, s) for a, g in runs]
            err = np.mean([e["info_stop"]["median_rel_err"] for e in ev])
            ref = np.mean([e["stable"]["median_rel_err"] for e in ev])
            t = np.mean([e["info_stop"]["robot_time_s"] for e in ev])
            if err <= ref and (best is None or t < best[0]):
                best = (t, seg, s)
    return (best[1], best[2]) if best else (max(SEGMENTS), min(GRID))


def averaged(runs) -> dict:
    return {arm: {k: float(np.mean([r[arm][k] for r in runs])) for k in runs[0][arm]}
            for arm in ARMS}


def table(res) -> str:
    lines = ["| set | arm | median err | p90 err | robot time (s) | contact (s) | pushes | "
             "stopped | t10 contact (s) | robot time / stable |", "|" + "---|" * 10]
    for set_name, r in res.items():
        a = r["mean"]
        for arm in ARMS:
            m = a[arm]
            lines.append(
                f"| {set_name} | {arm} | {100 * m['median_rel_err']:.2f} % | "
                f"{100 * m['p90_rel_err']:.1f} % | {m['robot_time_s']:.2f} | "
                f"{m['contact_s']:.2f} | {m['pushes']:.2f} | {100 * m['stopped']:.0f} % | "
                f"{m['t10_s']:.2f} | {m['robot_time_s'] / a['stable']['robot_time_s']:.2f} |")
    return "\n".join(lines)


def figure(res, path):
    """Per set: time to within 10 % for good (contact time) and robot time per object, each
    arm's mean over seeds (bars) and every seed (dots), the median final error above."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, len(res), figsize=(4.8 * len(res), 6.5), squeeze=False)
    colors = ("tab:gray", "tab:blue", "tab:red")
    for j, (set_name, r) in enumerate(res.items()):
        for row, (key, label) in enumerate((("t10_s", "time to within 10 % for good (s)"),
                                            ("robot_time_s", "robot time per object (s)"))):
            ax = axes[row, j]
            for x, (arm, c) in enumerate(zip(ARMS, colors, strict=True)):
                ys = [run[arm][key] for run in r["runs"]]
                ax.bar(x, np.mean(ys), color=c, alpha=0.6)
                ax.scatter(np.full(len(ys), x), ys, color="k", s=8, zorder=3)
                if row == 1:
                    err = 100 * np.mean([run[arm]["median_rel_err"] for run in r["runs"]])
                    ax.text(x, np.mean(ys), f"{err:.2f} %", ha="center", va="bottom",
                            fontsize=8)
            ax.set_xticks(range(len(ARMS)), ARMS, fontsize=8)
            ax.set_ylabel(label, fontsize=8)
            ax.grid(alpha=0.3, axis="y")
        axes[0, j].set_title(f"{set_name}: {r['segment_s']:g} s pushes, stop at sigma/mu <= "
                             f"{r['stop_std']:g}\n(above the bars: median final error)",
                             fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def tradeoff(set_name, seeds, cache) -> dict:
    """Mean robot time and median final error over ``seeds`` for every push length and
    threshold: ``{segment: {arm: [[threshold, robot time s, median error], ...]}}``."""
    out = {}
    for seg in SEGMENTS:
        runs = [rounds_of(set_name, seed, seg, cache)[:2] for seed in seeds]
        rows = {arm: [] for arm in ARMS[1:]}
        for s in GRID:
            ev = [evaluate(a, g, s) for a, g in runs]
            for arm in rows:
                rows[arm].append([s, float(np.mean([e[arm]["robot_time_s"] for e in ev])),
                                  float(np.mean([e[arm]["median_rel_err"] for e in ev]))])
        base = [evaluate(a, g, None)["stable"] for a, g in runs]
        out[seg] = dict(rows, stable=[[None, float(np.mean([b["robot_time_s"] for b in base])),
                                       float(np.mean([b["median_rel_err"] for b in base]))]])
    return out


def tradeoff_figure(curves, path):
    """Median final error against robot time, every threshold of :data:`GRID` a point."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(curves), figsize=(5.2 * len(curves), 4), squeeze=False)
    for ax, (set_name, by_seg) in zip(axes[0], curves.items(), strict=True):
        for seg, rows in by_seg.items():
            for arm, c in (("stable_stop", "tab:blue"), ("info_stop", "tab:red")):
                xy = np.array([r[1:] for r in rows[arm]])
                ax.plot(xy[:, 0], 100 * xy[:, 1], "o-" if seg == max(SEGMENTS) else "s--",
                        color=c, ms=3, label=f"{arm}, {seg:g} s pushes")
        b = next(iter(by_seg.values()))["stable"][0]
        ax.scatter(b[1], 100 * b[2], color="k", marker="*", s=120, zorder=4,
                   label="stable, one 5 s push")
        ax.axhline(110 * b[2], color="k", lw=0.6, ls=":")
        ax.axvline(0.6 * b[1], color="k", lw=0.6, ls=":")
        ax.set(title=f"{set_name}: error vs robot time over the thresholds",
               xlabel="robot time per object (s)", ylabel="median final mass error (%)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def choices_figure(seen, rounds: Q.Rounds, seq: Q.Sequence, idx, path):
    """The chosen pushes (arrows, numbered) on the fitted footprint at the pose estimate each
    was chosen at (push k's outline in its arrow's colour)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(idx), figsize=(3.2 * len(idx), 3.4), squeeze=False)
    phi = np.linspace(0, 2 * np.pi, 361)
    c, s = np.cos(phi), np.sin(phi)
    for ax, i in zip(axes[0], idx, strict=True):
        e2, a1, a2 = seen.beta[i, 1], seen.beta[i, 2], seen.beta[i, 3]
        local = np.stack([a1 * np.sign(c) * np.abs(c) ** e2, a2 * np.sign(s) * np.abs(s) ** e2])
        for k in range(int(seq.pushes[i])):
            x0, y0, yaw = rounds.est_pose[i, k]
            R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
            pts = (R @ local).T + [x0, y0]
            ax.plot(pts[:, 0], pts[:, 1], "-", color=f"C{k}", lw=1)
            p, d = rounds.contacts[i, k], rounds.directions[i, k]
            ax.annotate("", p, p - 0.03 * d, arrowprops=dict(arrowstyle="->", color=f"C{k}"))
            ax.text(*(p - 0.036 * d), str(k + 1), color=f"C{k}", fontsize=8, ha="center",
                    va="center")
        ax.set_aspect("equal", adjustable="datalim")
        ax.margins(0.15)
        ax.set_title(f"{seen.names[i]}: {int(seq.pushes[i])} push(es)", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    avoid_cpu_wedge()
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default="paper30,household")
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--tune-seeds", default="100,101", help="seeds of the threshold choice")
    ap.add_argument("--stop-std", type=float, default=None,
                    help="use this threshold (and --segment) instead of choosing them on "
                         "--tune-seeds")
    ap.add_argument("--segment", type=float, default=Q.SEGMENT_S, choices=tuple(SEGMENTS),
                    help="push length (s) with --stop-std")
    ap.add_argument("--out", default=os.path.join(os.environ.get("TMPDIR", "/tmp"), "vtcm-bench",
                                                  "active_push"))
    ap.add_argument("--bound", action="store_true",
                    help="only the stable single push on --seeds and what stopping could save "
                         "on it knowing the truth (stop_bound): active_push_bound.{json,md}")
    a = ap.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    cache = os.path.join(a.out, "cache")
    os.makedirs(cache, exist_ok=True)
    ints = lambda s: [int(x) for x in s.split(",") if x]
    sets = a.sets.split(",")
    t0 = time.time()
    if a.bound:
        return bound_main(a, sets, ints(a.seeds), cache, t0)
    stop_std, segment = a.stop_std, a.segment
    if stop_std is None:
        tune = {seg: [rounds_of(s, seed, seg, cache)[:2] for s in sets
                      for seed in ints(a.tune_seeds)] for seg in SEGMENTS}
        segment, stop_std = choose(tune)
        print(f"chosen on seeds {a.tune_seeds}: {segment:g} s pushes, stop at {stop_std}",
              flush=True)
    res = {}
    for s in sets:
        runs = []
        for seed in ints(a.seeds):
            arms, gt, seen = rounds_of(s, seed, segment, cache)
            runs.append(evaluate(arms, gt, stop_std))
            if seed == ints(a.seeds)[0]:
                choices_figure(seen, arms["info_seq"], Q.apply_stop(arms["info_seq"], stop_std),
                               [0, 5, 10, 15][:len(gt)],
                               os.path.join(a.out, f"active_push_choices_{s}.png"))
        res[s] = dict(runs=runs, mean=averaged(runs), stop_std=stop_std, segment_s=segment,
                      seeds=ints(a.seeds))
    curves = {s: tradeoff(s, ints(a.seeds), cache) for s in sets}
    tradeoff_figure(curves, os.path.join(a.out, "active_push_tradeoff.png"))
    doc = dict(results=res, tradeoff={s: {str(k): v for k, v in c.items()}
                                      for s, c in curves.items()},
               stop_std=stop_std, segment_s=segment, rounds=SEGMENTS[segment],
               tune_seeds=ints(a.tune_seeds), reposition_s=Q.REPOSITION_S, grid=list(GRID),
               segments={str(k): v for k, v in SEGMENTS.items()},
               seconds=time.time() - t0, machine=platform.node(), cpu_count=os.cpu_count(),
               backend=jax.default_backend(), jax=jax.__version__,
               date=time.strftime("%Y-%m-%d %H:%M"))
    with open(os.path.join(a.out, "active_push.json"), "w") as f:
        json.dump(doc, f, indent=1)
    md = table(res)
    with open(os.path.join(a.out, "active_push.md"), "w") as f:
        f.write(md + "\n")
    figure(res, os.path.join(a.out, "active_push.png"))
    print(md)
    print(f"{time.time() - t0:.0f} s -> {a.out}")
    return 0


def bound_main(a, sets, seeds, cache, t0) -> int:
    """``--bound``: :func:`stop_bound` per set and seed, means over seeds."""
    res = {}
    for s in sets:
        runs = []
        for seed in seeds:
            arms, gt, _ = rounds_of(s, seed, X.PUSH_S, cache, only=("stable",))
            runs.append(dict(stop_bound(arms["stable"], gt), seed=seed))
        res[s] = dict(runs=runs, mean={k: float(np.mean([r[k] for r in runs]))
                                       for k in runs[0] if k != "seed"})
    lines = ["| set | seeds | median error, one 5 s push | robot time (s) | each object within "
             "1.1x its own: first crossing (s), / full | for good (s), / full | median within "
             "1.1x (bar) | median bound (s), / full |", "|" + "---|" * 8]
    for s, r in res.items():
        m = r["mean"]
        lines.append(
            f"| {s} | {len(r['runs'])} | {100 * m['median_rel_err_full']:.2f} % | "
            f"{m['robot_time_full_s']:.2f} | {m['first_robot_time_s']:.2f}, "
            f"{m['first_ratio']:.2f} | {m['good_robot_time_s']:.2f}, {m['good_ratio']:.2f} | "
            f"{100 * m['bar']:.2f} % | {m['median_bound_robot_time_s']:.2f}, "
            f"{m['median_bound_ratio']:.2f} |")
    md = "\n".join(lines)
    doc = dict(results=res, seconds=time.time() - t0, machine=platform.node(),
               cpu_count=os.cpu_count(), backend=jax.default_backend(), jax=jax.__version__,
               date=time.strftime("%Y-%m-%d %H:%M"))
    write_json_atomic(os.path.join(a.out, "active_push_bound.json"), doc)
    def write_md(tmp):
        with open(tmp, "w") as f:
            f.write(md + "\n")

    atomic_write(os.path.join(a.out, "active_push_bound.md"), write_md)
    print(md)
    print(f"{time.time() - t0:.0f} s -> {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
