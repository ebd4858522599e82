"""vtcm_jax.sim.dataset's guarded approach: where a push chosen on a fitted shape starts."""

from __future__ import annotations

import numpy as np

from vtcm_jax.sim import dataset
from vtcm_jax.sim.objects import box, cylinder, footprint_polygon

# an 8 x 6 cm box at (0.01, -0.02), turned 30 degrees; push lines aimed at its centre from the
# +x side
BOX = box("b", (0.04, 0.03, 0.02), 0.3)
POSE = np.array([0.01, -0.02, np.pi / 6])
R = np.array([[np.cos(POSE[2]), -np.sin(POSE[2])], [np.sin(POSE[2]), np.cos(POSE[2])]])
D = -(R @ [1.0, 0.0])  # along the box's -x axis, through the centre (into the box)
FACE = POSE[:2] + R @ [0.04, 0.0]  # where the line meets the +x face


def test_touch_point_is_where_the_line_enters_the_true_footprint():
    poly = footprint_polygon(BOX)
    # a chosen contact 4 mm or 4 cm (the box's centre) inside the face (a misfit boundary)
    # backs off to the face, one 1 cm short of it closes in
    for chosen in (FACE + 0.004 * D, FACE + 0.04 * D, FACE - 0.01 * D):
        np.testing.assert_allclose(dataset.touch_point(poly, POSE, chosen, D), FACE, atol=1e-9)
    # a line that misses the object keeps the chosen contact
    miss = FACE + R @ [0.0, 0.1]
    np.testing.assert_allclose(dataset.touch_point(poly, POSE, miss, D), miss)


def test_guarded_pushes_start_each_object_on_its_own_footprint():
    # objects 2 and 0 of a set: the box above and a 3 cm cylinder at the origin, pushed along
    # -y from 2 cm inside its surface
    specs = [BOX, box("unused", (0.05, 0.05, 0.05), 1.0), cylinder("c", 0.03, 0.04, 0.2)]
    poses = np.array([[0.0, 0.0, 0.3], POSE])
    contacts = np.array([[0.0, 0.01], FACE + 0.004 * D])
    dirs = np.array([[0.0, -1.0], D])
    pushes = dataset.guarded_pushes(specs, [2, 0], 1, poses, contacts, dirs)
    assert [(p.obj, p.k) for p in pushes] == [(2, 1), (0, 1)]
    # the cylinder's 96-gon footprint: its surface at y = 0.03 to within the chord's sag
    sag = 0.03 * (1 - np.cos(np.pi / 96))
    np.testing.assert_allclose(pushes[0].contact, [0.0, 0.03], atol=sag + 1e-9)
    np.testing.assert_allclose(pushes[1].contact, FACE, atol=1e-9)
    for p, pose, d in zip(pushes, poses, dirs, strict=True):
        np.testing.assert_array_equal(p.pose0, pose)
        np.testing.assert_array_equal(p.direction, d)
