"""``vtcm simulate``: push objects in MuJoCo MJX and log one HDF5 file per interaction."""

from __future__ import annotations

import json
import os

import jax

from vtcm_jax.cli.common import (
    MAX_BATCH,
    MAX_DEPTH_NOISE,
    MAX_FORCE_NOISE,
    MAX_SIM_PUSHES,
    add_command,
    progress_bar,
)
from vtcm_jax.errors import InputError, check_range, check_seed
from vtcm_jax.io.files import check_output_dir
from vtcm_jax.io.logs import read_settings, write_interaction
from vtcm_jax.pipelines.reestimate import settings_diff
from vtcm_jax.sim import robots, rollout, sensors
from vtcm_jax.sim.dataset import run_pushes, sample_pushes
from vtcm_jax.sim.rollout import spec_key
from vtcm_jax.sim.sets import load_objects

_HELP = """\
Simulate quasi-static pushes in MuJoCo MJX (table, object on support spheres, finger pad with a
force reading, ray-cast depth images) and write one HDF5 file per interaction,
DIR/<object>-<k>.h5 (schema: vtcm_jax.io.logs; read back with vtcm_jax.io.logs.read_interaction).

--objects: 'paper30' (the built-in 30-object set), 'household' (36 everyday objects whose
masses follow from cited material densities, vtcm_jax.sim.household) or a JSON spec:
  {"objects": [{"name": "box1", "shape": {"type": "box", "half_extents": [0.03, 0.02, 0.02]},
                "mass": 0.3, "friction": 0.3}, ...]}
  shape types: box (half_extents), cylinder (radius, half_height), ellipsoid (semi_axes),
  superquadric (eps1, eps2, semi_axes), prism (sides, radius, half_height), mesh (path to an
  STL/OBJ, optional scale). Lengths in m, mass in kg.

Perception (default realistic): the three initial views are the whole scene (table, object, the
finger pad parked where its approach starts) read by a ZED 2i-like stereo model (depth noise
growing with Z^2, holes, flying pixels; vtcm_jax.sim.sensors); the log's /initial_views/depth
holds these raw images and /initial_views/cloud their segmentation (vtcm estimate segments the
raw views again). --perception oracle logs the object's pixels only. Forces (default ft300): a
Robotiq FT 300-S model read after a 0.3 s zero-load approach and before a 0.3 s zero-load
retreat, logged untared with the readings of both windows in /steps/approach_forces and
/steps/retreat_forces (vtcm estimate interpolates the offset between their means).

Pushes: the object starts at the table centre with a seeded random yaw; each push starts on the
footprint boundary and is aimed at (or within 15 deg of) the centre; speed 0.025 m/s, 5 s, force
and images every 0.1 s. Objects of one type share a compiled program; the first batch of each
type compiles (minutes on a CPU).

--robot ur5e-panda: the same pushes by a UR5e with a Robotiq 2F-85 gripper (Cartesian
controller, finger pad contact force) and a Panda holding the observation camera; realistic
initial views then see the arms too, and the robot's self-filter (its model ray cast at the
logged joints) removes them before the segmentation. --engine mjx
(default): one batched MJX program, controller and images on the device
(vtcm_jax.sim.robot_mjx; the first batch compiles, minutes on a CPU); --engine mujoco: CPU
MuJoCo, one push at a time (nothing to compile, vtcm_jax.sim.robots). Needs the robot models of
robosuite: pip install robosuite (the robots extra, pip install '.[robots]' in a clone).

Logs are written one by one as they are made (atomically: an interrupted run leaves no partial
file). Run the same command again to resume: logs already in DIR that were made with the same
settings (objects, seed, pushes, duration, batch, engine, robot, sensors, noise) are kept and
skipped; a log in DIR made with other settings stops the run (exit 2) before anything is
simulated.
"""


def register(subparsers) -> None:
    """Add the ``vtcm simulate`` parser to ``sub`` (argparse subparsers) with ``func = run``."""
    p = add_command(subparsers, "simulate", "simulate pushes in MJX and log them (HDF5)", _HELP)
    p.add_argument("--objects", required=True, metavar="paper30|household|SPEC.json")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the push choice and the noise (integer >= 0, default 0)")
    p.add_argument("--pushes", type=int, default=1, metavar="K",
                   help=f"pushes per object, 1 to {MAX_SIM_PUSHES} (default 1)")
    p.add_argument("--duration", type=float, default=5.0,
                   help="push duration, s: a multiple of the 0.1 s control step in [0.1, 60] "
                        "(default 5)")
    p.add_argument("--batch", type=int, default=32,
                   help=f"pushes per MJX batch, 1 to {MAX_BATCH} (default 32)")
    p.add_argument("--force-noise", type=float, default=0.0, metavar="N",
                   help="std of extra white force noise on top of the sensor model, N per "
                        "reading (default 0)")
    p.add_argument("--force-sensor", default="ft300", choices=("ft300", "ideal"),
                   help="ft300: the Robotiq FT 300-S model between a 0.3 s zero-load approach "
                        "and a 0.3 s zero-load retreat (logged in /steps/approach_forces and "
                        "/steps/retreat_forces, the tare windows; default); ideal: the servo "
                        "force plus --force-noise")
    p.add_argument("--depth-noise", type=float, default=0.0, metavar="M",
                   help="std of Gaussian depth noise of the push images (and of the oracle "
                        "views), m (default 0)")
    p.add_argument("--perception", default="realistic", choices=("realistic", "oracle"),
                   help="realistic (default): log the raw whole-scene stereo views (ZED 2i "
                        "model; the pad parked where its approach starts; with --robot the "
                        "arms too, removed by a self-filter before segmentation) and their "
                        "segmented cloud; oracle: the object's pixels only (the ablation)")
    p.add_argument("--robot", choices=("none", "ur5e-panda"), default="none",
                   help="none: the MJX finger-pad scene (default); ur5e-panda: robot arms "
                        "from robosuite's models")
    p.add_argument("--engine", choices=("mjx", "mujoco"), default="mjx",
                   help="mjx: batched MJX programs (default); mujoco: CPU MuJoCo, one push at "
                        "a time (--robot ur5e-panda only)")
    p.set_defaults(func=run)


def run(args) -> int:
    """Run ``vtcm simulate`` with parsed ``args``; returns the exit code."""
    check_seed(args.seed)
    check_range("--pushes", args.pushes, 1, MAX_SIM_PUSHES)
    check_range("--batch", args.batch, 1, MAX_BATCH)
    steps = args.duration / rollout.DT
    if not rollout.DT <= args.duration <= 60 or abs(steps - round(steps)) > 1e-6:
        raise InputError(f"--duration: must be a multiple of the {rollout.DT:g} s control step "
                         f"in [{rollout.DT:g}, 60] s, got {args.duration:g}")
    check_range("--force-noise", args.force_noise, 0, MAX_FORCE_NOISE, "N")
    check_range("--depth-noise", args.depth_noise, 0, MAX_DEPTH_NOISE, "m")
    check_output_dir(args.out, "--out")

    robot = getattr(args, "robot", "none")
    engine = getattr(args, "engine", "mjx")
    if engine == "mujoco" and robot == "none":
        raise InputError("--engine mujoco: the finger-pad scene runs in MJX only; use it with "
                         "--robot ur5e-panda")
    if robot == "ur5e-panda":
        robots.asset_dir()  # InputError with the install hint when the models are absent

    perception = getattr(args, "perception", None) or "realistic"
    specs = load_objects(args.objects)
    pushes = sample_pushes(specs, args.pushes, seed=args.seed)
    batch = min(args.batch, len(pushes))
    force_sensor = getattr(args, "force_sensor", "ft300")
    settings = json.dumps(dict(
        objects=[list(map(str, spec_key(s))) for s in specs], seed=args.seed,
        pushes=args.pushes, duration=args.duration, batch=batch, engine=engine, robot=robot,
        force_sensor=force_sensor, force_noise=args.force_noise, depth_noise=args.depth_noise,
        perception=perception), sort_keys=True)
    path = lambda p: os.path.join(args.out, f"{specs[p.obj].name}-{p.k}.h5")
    done = _logged(pushes, path, settings)
    if robot == "ur5e-panda" and engine == "mujoco":
        run = robots.run_pushes  # one push at a time (batch is ignored)
        pushes_run = [p for p in pushes if (p.obj, p.k) not in done]
        extra = {}
    else:
        run, pushes_run, extra = run_pushes, pushes, dict(robot=robot, skip=done)
    sensor = sensors.ft300() if force_sensor == "ft300" else None
    os.makedirs(args.out, exist_ok=True)
    n = 0
    with progress_bar(total=len(pushes), initial=len(done), unit="push",
                      desc="simulate") as bar:
        for p, inter in run(specs, pushes_run, duration=args.duration, batch=batch,
                            key=jax.random.key(args.seed), sigma_force=args.force_noise,
                            sigma_depth=args.depth_noise, status=bar.set_postfix_str,
                            force_sensor=sensor, perception=perception, **extra):
            write_interaction(path(p), inter._replace(settings=settings))
            n += 1
            bar.update()
    kept = f" (kept {len(done)} logged before)" if done else ""
    print(f"wrote {n} interactions to {args.out}{kept}")
    return 0


def _logged(pushes, path, settings: str) -> set:
    """``(obj, k)`` of the pushes whose log in the output folder was made with ``settings``
    (logs are written atomically, so one that opens is complete); raises InputError (before any
    work) for a log made with other settings or an unreadable one (the user decides what
    happens to it: nothing is overwritten)."""
    done = set()
    for p in pushes:
        f = path(p)
        if not os.path.exists(f):
            continue
        try:
            theirs = read_settings(f)
        except InputError as e:
            raise InputError(f"{e}; move it away to simulate again") from None
        if theirs != settings:
            raise InputError(f"{f} was made with other settings ({_changed(theirs, settings)}); "
                             f"use another --out, or move it away to simulate again")
        done.add((p.obj, p.k))
    return done


def _changed(theirs: str, ours: str) -> str:
    """What differs between two settings documents (JSON text), e.g. ``seed 0 -> 1``."""
    try:
        a = json.loads(theirs)
    except (TypeError, ValueError):
        a = None
    return settings_diff(a, json.loads(ours)) if isinstance(a, dict) else "or by another program"
