"""Superquadric geometry: pure JAX functions written for one point (or one shape), vmap to batch.

Shape parameters ``beta = (eps1, eps2, ax, ay, az)``: exponents (dimensionless, convex for
``0 < eps <= 2``) and semi-axes in metres. The object frame has its origin at the superquadric
centre (taken as the centre of mass), x along ``ax`` and z up. Implicit function (METHOD.md Sec. 1,
ambiguity A1: absolute values, surface at F = 1)::

    F(x) = (|x/ax|^(2/eps2) + |y/ay|^(2/eps2))^(eps2/eps1) + |z/az|^(2/eps1)

F is evaluated in log space, ``log F = logaddexp((eps2/eps1) log(A + B), (2/eps1) log|z/az|)``,
so that small exponents neither overflow nor underflow in float32, and ``log|u|`` is taken as
``0.5 log(max(u^2, tiny))`` so that values and gradients stay finite at ``u = 0`` (the
double-``where`` habit of optax's ``safe_norm``).

The "footprint" is the horizontal cross-section through the centre (object z = 0): a
superellipse with exponent ``eps2`` and semi-axes ``(ax, ay)`` (METHOD.md A14). The push model
uses its boundary for contact and its area for the friction moment.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax.scipy.special import gammaln

EPS_MIN = 0.1  # smaller exponents overflow in float32 even in log space (METHOD.md Sec. 1)
EPS_MAX = 2.0
_TINY = 1e-30  # floor under u^2 inside logs: keeps log|u| and its gradient finite at u = 0


def clamp_eps(eps):
    """Clamp exponents to the convex range [EPS_MIN, EPS_MAX]."""
    return jnp.clip(eps, EPS_MIN, EPS_MAX)


def _log_abs(u):
    """log|u| with a floor, finite value and gradient everywhere (gradient 0 at u = 0)."""
    return 0.5 * jnp.log(jnp.maximum(u * u, _TINY))


_TRIG_ZERO = 1e-6  # float32 cos(pi/2) is -4e-8, and (4e-8)^0.1 = 0.18: snap such values to 0


def signed_pow(u, p):
    """Signed power ``sgn(u) |u|^p`` of a sine or cosine value, finite (and 0) at u = 0 for p > 0.

    ``|u| < 1e-6`` counts as 0, since float32 trigonometry leaves that much error at the zeros and a
    small exponent would magnify it (METHOD.md Sec. 1).
    """
    zero = jnp.abs(u) < _TRIG_ZERO
    safe = jnp.where(zero, 1.0, u)
    return jnp.where(zero, 0.0, jnp.sign(safe) * jnp.abs(safe) ** p)


# ----------------------------------------------------------------------------- 3-D implicit
def log_implicit(x, beta):
    """log F(x) for one point ``x [3]`` in the object frame. Shape ``[]``."""
    e1, e2 = clamp_eps(beta[0]), clamp_eps(beta[1])
    a = beta[2:5]
    la = _log_abs(x / a)
    lxy = jnp.logaddexp(2.0 / e2 * la[0], 2.0 / e2 * la[1])
    return jnp.logaddexp(e2 / e1 * lxy, 2.0 / e1 * la[2])


def implicit(x, beta):
    """Inside-outside function F(x) (< 1 inside, 1 on the surface) for one point ``x [3]``."""
    return jnp.exp(log_implicit(x, beta))


def radial_distance(x, beta):
    """Radial distance (Gross & Boult 1988) from ``x [3]`` to the surface along the centre ray, m.

    ``d = ||x|| |1 - F(x)^(-eps1/2)|``; equals the true distance for spheres, an upper bound of it
    otherwise. At the centre itself it is the distance to the surface along +x (``ax``).
    """
    e1 = clamp_eps(beta[0])
    r2 = jnp.sum(x * x)
    at_centre = r2 < _TINY
    xs = jnp.where(at_centre, jnp.array([1.0, 0.0, 0.0], x.dtype) * beta[2], x)
    r = jnp.sqrt(jnp.where(at_centre, 1.0, r2))
    lf = log_implicit(xs, beta)
    d = r * jnp.abs(1.0 - jnp.exp(-0.5 * e1 * lf))
    return jnp.where(at_centre, beta[2], d)


def normal(x, beta):
    """Outward unit normal ``[3]`` of the level set of F through ``x [3]`` (gradient of log F)."""
    g = jax.grad(log_implicit)(x, beta)
    return g / jnp.maximum(jnp.linalg.norm(g), 1e-12)


# ----------------------------------------------------------------------------- parametric
def surface_point(eta, omega, beta):
    """Parametric surface point ``[3]``; eta in [-pi/2, pi/2], omega in [-pi, pi)."""
    e1, e2 = clamp_eps(beta[0]), clamp_eps(beta[1])
    ce, se = signed_pow(jnp.cos(eta), e1), signed_pow(jnp.sin(eta), e1)
    cw, sw = signed_pow(jnp.cos(omega), e2), signed_pow(jnp.sin(omega), e2)
    return jnp.stack([beta[2] * ce * cw, beta[3] * ce * sw, beta[4] * se])


def _grid(n_eta: int, n_omega: int):
    eta = jnp.linspace(-jnp.pi / 2, jnp.pi / 2, n_eta)
    omega = jnp.linspace(-jnp.pi, jnp.pi, n_omega, endpoint=False)
    return jnp.meshgrid(eta, omega, indexing="ij")


def surface_grid(beta, n_eta: int = 64, n_omega: int = 128):
    """Surface points on the parametric (eta, omega) grid, ``[n_eta, n_omega, 3]``."""
    ee, ww = _grid(n_eta, n_omega)
    f = jax.vmap(jax.vmap(surface_point, (0, 0, None)), (0, 0, None))
    return f(ee, ww, beta)


# ----------------------------------------------------------------------------- duality
def dual_scale(eps2):
    """Scale factor ``k(eps2)`` of the duality (Liu et al. 2022): the superellipse ``(eps2, a, a)``
    turned by 45 degrees is approximately ``(2 - eps2, k a, k a)``; exact at eps2 in {0, 1, 2}."""
    s2 = float(np.sqrt(2.0))
    return jnp.where(eps2 <= 1.0, (1.0 - s2) * eps2 + s2, (s2 / 2 - 1.0) * eps2 + 2.0 - s2 / 2)


def canonical(beta, tol: float = 0.05):
    """One representative of shapes that differ only by the duality: ``beta [..., 5]`` with
    ``eps2 > 1`` and ``ax, ay`` within ``tol`` of each other maps to its dual (``eps2 <= 1``),
    e.g. a square fitted as a diamond (``eps2 = 2``) back to the square. Use it where the
    representation must not matter (the CM-GP's inputs); the pose is not returned."""
    beta = jnp.asarray(beta)
    e2, ax, ay = beta[..., 1], beta[..., 2], beta[..., 3]
    flip = (e2 > 1.0) & (jnp.abs(ax - ay) <= tol * jnp.maximum(ax, ay))
    s = dual_scale(e2) * jnp.minimum(ax, ay)
    dual = jnp.stack([beta[..., 0], jnp.maximum(2.0 - e2, EPS_MIN), s, s, beta[..., 4]], -1)
    return jnp.where(flip[..., None], dual, beta)


# ----------------------------------------------------------------------------- measures
def _beta_fn(a, b):
    return jnp.exp(gammaln(a) + gammaln(b) - gammaln(a + b))


def volume(beta):
    """Volume, m^3: ``2 ax ay az e1 e2 B(e1/2 + 1, e1) B(e2/2, e2/2)`` (Jaklic et al. 2000)."""
    e1, e2 = clamp_eps(beta[0]), clamp_eps(beta[1])
    return (
        2.0
        * beta[2]
        * beta[3]
        * beta[4]
        * e1
        * e2
        * _beta_fn(e1 / 2 + 1.0, e1)
        * _beta_fn(e2 / 2, e2 / 2)
    )


def surface_area(beta, n_eta: int = 129, n_omega: int = 256):
    """Surface area, m^2, as the area of a fine triangulation of the parametric grid.

    Relative error is below 1e-3 for eps >= 0.2 at the default resolution (tested against
    closed forms and trimesh).
    """
    p = surface_grid(beta, n_eta, n_omega)
    q = jnp.roll(p, -1, axis=1)  # omega wraps around
    a, b, c, d = p[:-1], q[:-1], p[1:], q[1:]
    t1 = jnp.linalg.norm(jnp.cross(b - a, c - a), axis=-1)
    t2 = jnp.linalg.norm(jnp.cross(d - b, c - b), axis=-1)
    return 0.5 * jnp.sum(t1 + t2)


def area_ems(beta):
    """Surface-area approximation used by EMS (Liu et al. 2022): bilinear in (eps1/2, eps2/2)
    between the box, rhombic prism, double pyramid and octahedron closed forms (METHOD.md 2)."""
    e1, e2 = clamp_eps(beta[0]), clamp_eps(beta[1])
    ax, ay, az = beta[2], beta[3], beta[4]
    box = 8.0 * (ax * ay + ay * az + ax * az)
    prism = 8.0 * az * jnp.sqrt(ax**2 + ay**2) + 4.0 * ax * ay
    pyramid = 4.0 * (ax * jnp.sqrt(ay**2 + az**2) + ay * jnp.sqrt(ax**2 + az**2))
    s1, s2, s3 = jnp.sqrt(ax**2 + ay**2), jnp.sqrt(ay**2 + az**2), jnp.sqrt(ax**2 + az**2)
    s = 0.5 * (s1 + s2 + s3)
    heron = jnp.sqrt(jnp.maximum(s * (s - s1) * (s - s2) * (s - s3), 0.0))
    octa = 8.0 * heron
    u, v = e1 / 2, e2 / 2
    return (1 - u) * (1 - v) * box + (1 - u) * v * prism + u * (1 - v) * pyramid + u * v * octa


# ----------------------------------------------------------------------------- footprint (2-D)
def cross_section(beta, z=0.0):
    """Horizontal cross-section at object height ``z``: ``(eps2, ax', ay')`` of a superellipse.

    ``k = (1 - |z/az|^(2/eps1))^(eps1/2)`` scales both semi-axes; ``z = 0`` is the footprint.
    """
    e1 = clamp_eps(beta[0])
    t = jnp.clip(1.0 - jnp.exp(2.0 / e1 * _log_abs(z / beta[4])), 0.0, 1.0)
    k = t ** (e1 / 2)
    return clamp_eps(beta[1]), beta[2] * k, beta[3] * k


def footprint_log_implicit(r, eps2, ax, ay):
    """log G(r) of the superellipse ``G = |rx/ax|^(2/eps2) + |ry/ay|^(2/eps2)``, ``r [2]``."""
    e2 = clamp_eps(eps2)
    return jnp.logaddexp(2.0 / e2 * _log_abs(r[0] / ax), 2.0 / e2 * _log_abs(r[1] / ay))


def footprint_implicit(r, eps2, ax, ay):
    """G(r) for ``r [2]`` in the object frame (< 1 inside the footprint, 1 on its boundary)."""
    return jnp.exp(footprint_log_implicit(r, eps2, ax, ay))


def footprint_project(r, eps2, ax, ay):
    """Radial projection of ``r [2]`` onto the footprint boundary: ``r G(r)^(-eps2/2)``."""
    e2 = clamp_eps(eps2)
    r_safe = jnp.where(jnp.sum(r * r) < _TINY, jnp.array([1.0, 0.0], r.dtype), r)
    return r_safe * jnp.exp(-0.5 * e2 * footprint_log_implicit(r_safe, e2, ax, ay))


def footprint_normal(r, eps2, ax, ay):
    """Outward unit normal ``[2]`` of the superellipse level set through ``r [2]`` (closed form).

    ``grad G`` is proportional to ``sgn(r_i) |r_i/a_i|^(2/eps2 - 1) / a_i``; it is evaluated in log
    space, scaled by its largest entry, with a double ``where`` at ``r_i = 0``, so that the value
    and its Jacobian stay finite on the axes (autodiff of ``grad log G`` gives NaN there).
    """
    tiny = 1e-12
    a = jnp.stack([ax, ay])
    q = r / a
    nz = jnp.abs(q) > tiny
    lq = jnp.log(jnp.abs(jnp.where(nz, q, 1.0)))
    l = jnp.where(nz, (2.0 / clamp_eps(eps2) - 1.0) * lq - jnp.log(a), -jnp.inf)
    w = jnp.where(nz, jnp.sign(q) * jnp.exp(l - jnp.max(l)), 0.0)
    n2 = jnp.sum(w * w)  # >= 1 where any entry is nonzero (the largest is 1)
    return w / jnp.sqrt(jnp.where(n2 > tiny, n2, 1.0))


def footprint_radius(phi, eps2, ax, ay):
    """Boundary radius rho(phi) of the footprint in polar angle ``phi``, m."""
    e2 = clamp_eps(eps2)
    u = jnp.stack([jnp.cos(phi), jnp.sin(phi)])
    return jnp.exp(-0.5 * e2 * footprint_log_implicit(u, e2, ax, ay))


def friction_moment_ratio(eps2, ax, ay, n: int = 720):
    """``c = tau_max / f_max`` for uniform pressure over the footprint, m (METHOD.md Sec. 4).

    ``c = (2/3) int rho^3 dphi / int rho^2 dphi`` (mean distance from the centre over the
    footprint), by the periodic trapezoid rule on ``n`` angles.
    """
    phi = jnp.linspace(0.0, 2 * jnp.pi, n, endpoint=False)
    rho = jax.vmap(footprint_radius, (0, None, None, None))(phi, eps2, ax, ay)
    return (2.0 / 3.0) * jnp.sum(rho**3) / jnp.sum(rho**2)


def sample_footprint_boundary(eps2, ax, ay, n: int, *, n_dense: int = 2048):
    """``n`` points equally spaced in arc length on the footprint boundary, and their normals.

    Returns ``(points [n, 2], outward normals [n, 2])`` in the object frame, starting at +x and
    running counter-clockwise. Equal arc length comes from inverting the cumulative chord length
    of a dense polar sampling (a fixed-shape stand-in for Pilu & Fisher's stepping).
    """
    phi = jnp.linspace(0.0, 2 * jnp.pi, n_dense + 1)
    rho = jax.vmap(footprint_radius, (0, None, None, None))(phi, eps2, ax, ay)
    pts = rho[:, None] * jnp.stack([jnp.cos(phi), jnp.sin(phi)], -1)
    seg = jnp.linalg.norm(jnp.diff(pts, axis=0), axis=-1)
    s = jnp.concatenate([jnp.zeros(1, pts.dtype), jnp.cumsum(seg)])
    target = jnp.arange(n) * (s[-1] / n)
    phi_t = jnp.interp(target, s, phi)
    rho_t = jax.vmap(footprint_radius, (0, None, None, None))(phi_t, eps2, ax, ay)
    p = rho_t[:, None] * jnp.stack([jnp.cos(phi_t), jnp.sin(phi_t)], -1)
    nrm = jax.vmap(footprint_normal, (0, None, None, None))(p, eps2, ax, ay)
    return p, nrm


def sample_surface(beta, n_eta: int = 32, n_omega_max: int = 64):
    """Near equal-distance surface samples (Pilu & Fisher 1995, spherical product), fixed shape.

    The meridian is split into ``n_eta`` rings equally spaced in arc length; ring ``i`` carries
    ``k_i <= n_omega_max`` points equally spaced in arc length, with ``k_i`` proportional to its
    perimeter so that the spacing is about the same on every ring. Returns
    ``(points [n_eta, n_omega_max, 3], mask [n_eta, n_omega_max])``.
    """
    e1 = clamp_eps(beta[0])
    dense = 1024
    # meridian profile (r, z) with r scale (ax + ay)/2; equal arc length in eta
    eta_d = jnp.linspace(-jnp.pi / 2, jnp.pi / 2, dense)
    rm = 0.5 * (beta[2] + beta[3])
    prof = jnp.stack(
        [rm * signed_pow(jnp.cos(eta_d), e1), beta[4] * signed_pow(jnp.sin(eta_d), e1)], -1
    )
    s = jnp.concatenate(
        [jnp.zeros(1), jnp.cumsum(jnp.linalg.norm(jnp.diff(prof, axis=0), axis=-1))]
    )
    # rings at the centres of n_eta equal arc-length bins (poles are single points)
    eta = jnp.interp((jnp.arange(n_eta) + 0.5) * s[-1] / n_eta, s, eta_d)
    spacing = s[-1] / n_eta
    k = signed_pow(jnp.cos(eta), e1)  # ring scale
    _, ax2, ay2 = beta[1], beta[2] * k, beta[3] * k
    perim = jax.vmap(lambda a, b: _superellipse_perimeter(beta[1], a, b))(ax2, ay2)
    counts = jnp.clip(jnp.round(perim / spacing), 1, n_omega_max).astype(jnp.int32)

    def ring(kk, cnt):
        omega_d = jnp.linspace(-jnp.pi, jnp.pi, dense + 1)
        pts = jax.vmap(lambda w: surface_point(0.0, w, beta)[:2])(omega_d) * kk
        sr = jnp.concatenate(
            [jnp.zeros(1), jnp.cumsum(jnp.linalg.norm(jnp.diff(pts, axis=0), axis=-1))]
        )
        j = jnp.arange(n_omega_max)
        w = jnp.interp(j * sr[-1] / cnt, sr, omega_d)
        return w, j < cnt

    omegas, mask = jax.vmap(ring)(k, counts)
    pts = jax.vmap(lambda e, ws: jax.vmap(lambda w: surface_point(e, w, beta))(ws))(eta, omegas)
    return pts, mask


def _superellipse_perimeter(eps, a, b, n: int = 512):
    t = jnp.linspace(0.0, 2 * jnp.pi, n + 1)
    e = clamp_eps(eps)
    p = jnp.stack([a * signed_pow(jnp.cos(t), e), b * signed_pow(jnp.sin(t), e)], -1)
    return jnp.sum(jnp.linalg.norm(jnp.diff(p, axis=0), axis=-1))


# ----------------------------------------------------------------------------- poses and meshes
def to_mesh(beta, rotation=None, translation=None, *, n_eta: int = 48, n_omega: int = 96):
    """Export a superquadric as a watertight ``trimesh.Trimesh`` (world = R @ canonical + t).

    Host-side (NumPy) helper, not for jit. ``beta`` is ``(eps1, eps2, ax, ay, az)``.
    """
    import trimesh  # 0.8 s of import: loaded only when a mesh is made, not by every command

    beta = np.asarray(beta, dtype=np.float64)
    eta = np.linspace(-np.pi / 2, np.pi / 2, n_eta)[1:-1]
    omega = np.linspace(-np.pi, np.pi, n_omega, endpoint=False)
    ee, ww = np.meshgrid(eta, omega, indexing="ij")
    body = np.asarray(
        jax.vmap(jax.vmap(surface_point, (0, 0, None)), (0, 0, None))(
            jnp.asarray(ee), jnp.asarray(ww), jnp.asarray(beta)
        ),
        dtype=np.float64,
    ).reshape(-1, 3)
    bottom, top = np.array([[0, 0, -beta[4]]]), np.array([[0, 0, beta[4]]])
    verts = np.concatenate([body, bottom, top])
    nr, nw = ee.shape
    idx = np.arange(nr * nw).reshape(nr, nw)
    faces = []
    for i in range(nr - 1):  # host-side mesh assembly, not hot code
        a, b = idx[i], np.roll(idx[i], -1)
        c, d = idx[i + 1], np.roll(idx[i + 1], -1)
        faces += [np.stack([a, b, c], 1), np.stack([b, d, c], 1)]
    ib, it = nr * nw, nr * nw + 1
    faces.append(np.stack([np.full(nw, ib), np.roll(idx[0], -1), idx[0]], 1))
    faces.append(np.stack([np.full(nw, it), idx[-1], np.roll(idx[-1], -1)], 1))
    mesh = trimesh.Trimesh(verts, np.concatenate(faces), process=True)
    if rotation is not None or translation is not None:
        T = np.eye(4)
        if rotation is not None:
            T[:3, :3] = np.asarray(rotation, dtype=np.float64)
        if translation is not None:
            T[:3, 3] = np.asarray(translation, dtype=np.float64)
        mesh.apply_transform(T)
    if mesh.volume < 0:
        mesh.invert()
    return mesh
