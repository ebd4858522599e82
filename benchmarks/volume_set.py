"""The issue-12 reproduction set: 15 printed objects whose mass follows their volume.

Five shape families (cylinders, elliptic cylinders, hexagonal, square and rectangular prisms),
three heights each (6, 11, 16 cm), sized so that the masses span the issue's (up to
about 0.7 kg). Each mass is 350 kg/m^3 (printed PLA at about 28 % infill,
as the issue describes its objects) x the simulated geometry's volume x a factor drawn
uniformly from [0.85, 1.15] (the issue's "15 % random factor") with seed 4242. The set was
fixed from the issue's text before anything was measured on it; it is a check of the
cross-modal loop where shape predicts mass, not a tuned example.

    python benchmarks/volume_set.py --out /tmp/printed15.json [--check-gp]
    python benchmarks/cross_modal.py --sets /tmp/printed15.json --seeds 0,1,2,3,4

``--check-gp``: the default CM-GP fitted offline to the true shapes and masses of a few
objects, and how it predicts the others (no filter, no scene).
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from vtcm_jax import cmgp
from vtcm_jax.io.files import write_json_atomic
from vtcm_jax.sim import objects as O
from vtcm_jax.sim.household import shape_volume

DENSITY = 350.0  # kg/m^3
SPREAD = 0.15  # the mass factor's half-width
SEED = 4242
HALF_HEIGHTS = (0.03, 0.055, 0.08)  # m


def shapes():
    """(name, JSON shape, ObjectSpec maker) for the 15 objects."""
    for h in HALF_HEIGHTS:
        tag = f"{round(200 * h)}cm"  # the full height
        yield (f"cylinder_{tag}", {"type": "cylinder", "radius": 0.055, "half_height": h},
               lambda m, h=h: O.cylinder("c", 0.055, h, m))
        # eps1 = 0.1: flat top and bottom; eps2 = 1: an elliptic cross-section
        yield (f"elliptic_cylinder_{tag}",
               {"type": "superquadric", "eps1": 0.1, "eps2": 1.0, "semi_axes": [0.07, 0.045, h]},
               lambda m, h=h: O.superquadric("e", 0.1, 1.0, (0.07, 0.045, h), m))
        yield (f"hexagonal_prism_{tag}",
               {"type": "prism", "sides": 6, "radius": 0.06, "half_height": h},
               lambda m, h=h: O.prism("p", 6, 0.06, h, m))
        yield (f"square_prism_{tag}", {"type": "box", "half_extents": [0.05, 0.05, h]},
               lambda m, h=h: O.box("s", (0.05, 0.05, h), m))
        yield (f"rectangular_prism_{tag}", {"type": "box", "half_extents": [0.07, 0.045, h]},
               lambda m, h=h: O.box("r", (0.07, 0.045, h), m))


def spec() -> dict:
    """The set as a ``vtcm demo --objects`` JSON document."""
    rng = np.random.default_rng(SEED)
    out = []
    for name, shape, make in shapes():
        volume = shape_volume(make(1.0))
        mass = DENSITY * volume * rng.uniform(1 - SPREAD, 1 + SPREAD)
        out.append({"name": name, "shape": shape, "mass": round(float(mass), 4)})
    return {"objects": out}


def gp_check(doc, model=None, subsets=((0, 1, 2, 3), (0, 4, 8, 12), tuple(range(8)))):
    """Per subset of objects: the CM-GP ``model`` (``cmgp.MODELS``; default the CLI's) fitted
    to their true shapes and masses; RMS error, mean predictive std and mean z^2 on the other
    objects, beside the RMS error of the subset's geometric-mean density x each other object's
    volume."""
    import jax.numpy as jnp

    from vtcm_jax.geometry.superquadric import canonical
    from vtcm_jax.sim.objects import parse_spec

    specs = parse_spec(doc)
    B = canonical(jnp.asarray([s.beta for s in specs], jnp.float32))
    m = np.array([s.mass for s in specs])
    vol = np.array([shape_volume(sp) for sp in specs])
    for idx in subsets:
        g = cmgp.empty(16, **cmgp.MODELS[model or cmgp.DEFAULT_MODEL])
        for i in idx:
            g = cmgp.add(g, B[i], float(m[i]))
        mu, var = (np.asarray(v, np.float64) for v in cmgp.predict(cmgp.refit(g), B))
        rest = np.setdiff1d(np.arange(len(m)), idx)
        err = mu[rest] - m[rest]
        rms, sd = np.sqrt(np.mean(err ** 2)), np.mean(np.sqrt(var[rest]))
        rho = np.exp(np.mean(np.log(m[list(idx)] / vol[list(idx)])))
        ref = np.sqrt(np.mean((rho * vol[rest] - m[rest]) ** 2))
        print(f"  fitted on {list(idx)}: the others' RMS error {rms:.3f} kg, mean std "
              f"{sd:.3f} kg, mean z^2 {np.mean(err ** 2 / var[rest]):.2f}; density x volume: "
              f"{ref:.3f} kg")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=os.path.join(os.environ.get("TMPDIR", "/tmp"),
                                                  "printed15.json"))
    ap.add_argument("--check-gp", action="store_true", help="gp_check on the set")
    ap.add_argument("--model", default=None, choices=tuple(cmgp.MODELS),
                    help="the CM-GP of --check-gp (default the CLI's)")
    a = ap.parse_args(argv)
    doc = spec()
    write_json_atomic(a.out, doc)
    m = np.array([o["mass"] for o in doc["objects"]])
    print(f"{len(m)} objects, mass {m.min():.3f}-{m.max():.3f} kg, mean {m.mean():.3f}, "
          f"std {m.std():.3f} (flat prior N(0.5, 0.25^2)) -> {a.out}")
    for o in doc["objects"]:
        print(f"  {o['name']}: {o['mass']:.3f} kg")
    if a.check_gp:
        gp_check(doc, a.model)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
