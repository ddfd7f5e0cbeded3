"""Ray casting of the synthetic scene: spheres, elliptic cylinders, boxes and a back wall.

Each primitive is intersected only for the pixels inside its projected bounding box, fully vectorised
over those pixels; a z-buffer keeps the nearest hit. Rays are parametrised as t * (x_n, y_n, 1), so the
ray parameter of a hit is its depth Z.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..types import CameraModel
from .textures import sample_bilinear



@dataclass(frozen=True)
class Lighting:
    """A directional light (unit ``direction`` towards it, camera frame) with an ambient share and an optional
    white Blinn-Phong highlight (see :class:`twistcap.synth.config.LightingConfig`)."""

    direction: np.ndarray = field(default_factory=lambda: np.array([-0.35, -0.55, -0.75]) / np.linalg.norm(
        [-0.35, -0.55, -0.75]))
    ambient: float = 0.5
    specular: float = 0.0
    shininess: float = 30.0


@dataclass(eq=False)
class Primitive:
    """One surface. ``R``, ``t``: local -> camera rotation and origin.

    kind / dims:
      sphere   (radius,), centred at the local origin
      cylinder (length, ay, az): elliptic, local x from 0 to length, semi-axes ay (local y), az (local z) at
               its middle (``taper``: scaled by 1 + taper (0.5 - x / length) along it)
      box      (hx, hy, hz) half extents, centred at the local origin
      wall     (z,) fronto-parallel plane at depth z (R, t unused)
    """

    kind: str
    R: np.ndarray
    t: np.ndarray
    dims: tuple[float, ...]
    albedo: np.ndarray | None = None  # (3,) uniform colour, 0..1
    texture: np.ndarray | None = None  # (Ht, Wt, 3) float32
    texture_period_m: float = 0.2  # box / wall planar mapping period
    relief: np.ndarray | None = None  # cylinder: (Hr, Wr) metres, rows along x, columns around
    section_twist: tuple[np.ndarray, np.ndarray] | None = None  # cylinder: (x knots (K,) metres, angles (K,)
    #   radians): the cross-section at x is turned about local x by the interpolated angle (a twist that varies
    #   along the limb); None: rigid
    taper: float = 0.0  # cylinder: the section's relative change from end to end (0.3: 15 % thicker at x = 0
    #   than at the middle, 15 % thinner at x = length), a forearm's muscle near the elbow
    name: str = ""
    static: bool = False  # never moves: taken from ``background`` when one is given


@dataclass(eq=False)
class RenderResult:
    depth: np.ndarray  # (H, W) float32 metres (inf = nothing)
    labels: np.ndarray  # (H, W) uint8 primitive index + 1 (0 = nothing)
    color: np.ndarray  # (H, W, 3) float32 shaded RGB, 0..1 before gain and noise


def _bbox(prim: Primitive, camera: CameraModel) -> tuple[int, int, int, int]:
    """Conservative pixel bounding box (u0, u1, v0, v1), end-exclusive."""
    W, H = camera.width, camera.height
    if prim.kind == "wall":
        return 0, W, 0, H
    if prim.kind == "sphere":
        r = prim.dims[0]
        lo, hi = np.full(3, -r), np.full(3, r)
    elif prim.kind == "cylinder":
        L, ay, az = prim.dims
        pad = 0.0 if prim.relief is None else float(np.abs(prim.relief).max())
        grow = 1.0 + 0.5 * abs(prim.taper)
        lo, hi = np.array([0.0, -ay * grow - pad, -az * grow - pad]), np.array([L, ay * grow + pad, az * grow + pad])
    else:
        h = np.asarray(prim.dims)
        lo, hi = -h, h
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    cam = corners @ prim.R.T + prim.t
    if np.any(cam[:, 2] <= 0.05):
        return 0, W, 0, H
    u = camera.fx * cam[:, 0] / cam[:, 2] + camera.cx
    v = camera.fy * cam[:, 1] / cam[:, 2] + camera.cy
    u0, u1 = int(np.clip(np.floor(u.min()) - 1, 0, W)), int(np.clip(np.ceil(u.max()) + 2, 0, W))
    v0, v1 = int(np.clip(np.floor(v.min()) - 1, 0, H)), int(np.clip(np.ceil(v.max()) + 2, 0, H))
    return u0, u1, v0, v1


def _local_rays(prim: Primitive, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray, ...]]:
    R = prim.R
    o = -R.T @ prim.t
    d = tuple(R[0, i] * xn + R[1, i] * yn + R[2, i] for i in range(3))
    return o, d


def _solve_ellipse(o, d, ay, az, o_turned=None, taper: float = 0.0, length: float = 1.0):
    """Ray parameter of the nearer hit with the elliptic cylinder y^2/ay^2 + z^2/az^2 = s(x)^2 (NaN: miss), where
    s(x) = 1 + taper (0.5 - x / length) (a cone; 1 without taper); ``o_turned`` replaces the origin's y, z where
    the section is turned per ray."""
    oo = o if o_turned is None else o_turned
    oy, oz = oo[1] / ay, oo[2] / az
    dy, dz = d[1] / ay, d[2] / az
    s0 = 1.0 + taper * (0.5 - o[0] / length)  # s along the ray: s0 + t s1
    s1 = -taper * d[0] / length
    A = dy * dy + dz * dz - s1 * s1
    B = 2.0 * (oy * dy + oz * dz - s0 * s1)
    C = oy * oy + oz * oz - s0 * s0
    disc = B * B - 4.0 * A * C
    with np.errstate(invalid="ignore", divide="ignore"):
        return (-B - np.sqrt(disc)) / (2.0 * A)


def _section_angle(prim: Primitive, x: np.ndarray) -> np.ndarray:
    """The cross-section's turn (radians) at local x (0 when the cylinder is rigid)."""
    if prim.section_twist is None:
        return np.zeros(np.shape(x))
    xs, angles = prim.section_twist
    return np.interp(x, xs, angles)


def _section_scale(prim: Primitive, x: np.ndarray) -> np.ndarray:
    """The cross-section's size at local x against its middle's (1 when the cylinder does not taper)."""
    if not prim.taper:
        return np.ones(np.shape(x))
    return 1.0 + prim.taper * (0.5 - np.clip(x, 0.0, prim.dims[0]) / prim.dims[0])


def _turn(v, angle):
    """(x, y, z) turned by ``angle`` about local x (element-wise arrays)."""
    c, s = np.cos(angle), np.sin(angle)
    return (v[0], c * v[1] - s * v[2], s * v[1] + c * v[2])


def _intersect(prim: Primitive, xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
    """Depth of the nearest hit per ray (NaN = miss)."""
    if prim.kind == "wall":
        return np.full(xn.shape, prim.dims[0], dtype=np.float32)
    o, d = _local_rays(prim, xn, yn)
    with np.errstate(invalid="ignore", divide="ignore"):
        if prim.kind == "sphere":
            r = prim.dims[0]
            a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            b = 2.0 * (o[0] * d[0] + o[1] * d[1] + o[2] * d[2])
            c = float(o @ o) - r * r
            t = (-b - np.sqrt(b * b - 4 * a * c)) / (2 * a)
        elif prim.kind == "box":
            h = prim.dims
            tmin = np.full(xn.shape, -np.inf)
            tmax = np.full(xn.shape, np.inf)
            for i in range(3):
                t1 = (-h[i] - o[i]) / d[i]
                t2 = (h[i] - o[i]) / d[i]
                tmin = np.maximum(tmin, np.minimum(t1, t2))
                tmax = np.minimum(tmax, np.maximum(t1, t2))
            t = np.where((tmax >= tmin) & (tmin > 0), tmin, np.nan)
        else:  # elliptic cylinder with end caps, optional relief and optional twist along it
            L, ay, az = prim.dims
            alpha = _section_angle(prim, np.full(xn.shape, 0.5 * L))
            for _ in range(1 if prim.section_twist is None else 4):  # the section turned where the ray hits it
                t = _solve_ellipse(o, _turn(d, -alpha), ay, az, _turn(o, -alpha), prim.taper, L)
                x = o[0] + t * d[0]
                alpha = np.where(np.isfinite(x), _section_angle(prim, x), alpha)
            t = np.where((x >= 0) & (x <= L), t, np.nan)
            if prim.relief is not None:
                hit = np.isfinite(t)
                h = _relief_at(prim, o, d, t, hit, alpha)
                scale = _section_scale(prim, np.where(hit, x, 0.0))  # the relief's height on the section there
                t2 = _solve_ellipse(o, _turn(d, -alpha), ay * scale + h, az * scale + h, _turn(o, -alpha))
                x2 = o[0] + t2 * d[0]
                t = np.where(hit & np.isfinite(t2) & (x2 >= 0) & (x2 <= L), t2, t)
            for plane in (0.0, L):
                tc = (plane - o[0]) / d[0]
                a_cap = _section_angle(prim, np.full(xn.shape, plane))
                s_cap = _section_scale(prim, np.full(xn.shape, plane))
                yz = _turn((o[0] + tc * d[0], o[1] + tc * d[1], o[2] + tc * d[2]), -a_cap)
                yc, zc = yz[1] / (ay * s_cap), yz[2] / (az * s_cap)
                cap = (yc * yc + zc * zc <= 1.0) & (tc > 0)
                t = np.where(cap & ~(t <= tc), tc, t)
        t = np.where(t > 0, t, np.nan)
    return t.astype(np.float32)


def _relief_at(prim: Primitive, o, d, t, hit, alpha) -> np.ndarray:
    L = prim.dims[0]
    relief = prim.relief
    tt = np.where(hit, t, 0.0)
    p = _turn((o[0] + tt * d[0], o[1] + tt * d[1], o[2] + tt * d[2]), -alpha)
    phi = np.arctan2(p[2] / prim.dims[2], p[1] / prim.dims[1])
    rows = np.clip(p[0] / L, 0, 1) * (relief.shape[0] - 1)
    cols = (phi / (2 * np.pi) % 1.0) * relief.shape[1]
    return np.where(hit, sample_bilinear(relief, rows.ravel(), cols.ravel()).reshape(p[0].shape), 0.0)


def _shade(prim: Primitive, xn: np.ndarray, yn: np.ndarray, depth: np.ndarray, light: Lighting) -> np.ndarray:
    """Shaded colour (N, 3) for the pixels (N,) this primitive owns."""
    n = len(xn)
    cam = np.stack([xn * depth, yn * depth, depth], axis=-1).astype(np.float64)
    if prim.kind == "wall":
        normal_cam = np.tile([0.0, 0.0, -1.0], (n, 1))
        p = np.stack([xn * depth - prim.t[0], yn * depth - prim.t[1]], axis=-1)  # wall coordinates
    else:
        p = (cam - prim.t) @ prim.R
        if prim.kind == "sphere":
            nl = p
        elif prim.kind == "box":
            ratio = np.abs(p) / np.asarray(prim.dims)
            axis = np.argmax(ratio, axis=1)
            nl = np.zeros_like(p)
            nl[np.arange(n), axis] = np.sign(p[np.arange(n), axis])
        else:
            L, ay, az = prim.dims
            alpha = _section_angle(prim, p[:, 0])
            q = np.stack(_turn(p.T, -alpha), axis=-1)  # in the (turned) cross-section's frame
            # gradient of (y / (ay s))^2 + (z / (az s))^2 with s = s(x): a tapered section tilts its normals
            s_x = _section_scale(prim, p[:, 0])
            nl = np.stack([prim.taper / (L * s_x), q[:, 1] / (ay * s_x) ** 2, q[:, 2] / (az * s_x) ** 2], axis=-1)
            nl = np.stack(_turn(nl.T, alpha), axis=-1)
            on_cap = (p[:, 0] < 1e-4) | (p[:, 0] > L - 1e-4)
            nl[on_cap] = np.stack([np.where(p[on_cap, 0] < L / 2, -1.0, 1.0), np.zeros(on_cap.sum()),
                                   np.zeros(on_cap.sum())], axis=-1)
            p = q
        nl = nl / (np.linalg.norm(nl, axis=1, keepdims=True) + 1e-12)
        normal_cam = nl @ prim.R.T
    lambert = np.clip(normal_cam @ light.direction, 0.0, None)
    shade = light.ambient + (1.0 - light.ambient) * lambert
    color = _albedo(prim, p, n) * shade[:, None]
    if light.specular > 0:
        view = -cam / (np.linalg.norm(cam, axis=1, keepdims=True) + 1e-12)
        half = view + light.direction
        half /= np.linalg.norm(half, axis=1, keepdims=True) + 1e-12
        highlight = light.specular * np.clip(np.sum(normal_cam * half, axis=1), 0.0, None) ** light.shininess
        color = color + (highlight * (lambert > 0))[:, None]
    return np.clip(color, 0.0, None).astype(np.float32)


def _albedo(prim: Primitive, p: np.ndarray, n: int) -> np.ndarray:
    if prim.texture is None:
        return np.broadcast_to(prim.albedo, (n, 3))
    tex = prim.texture
    if prim.kind == "cylinder":
        L, ay, az = prim.dims
        rows = np.clip(p[:, 0] / L, 0, 1) * (tex.shape[0] - 1)
        cols = (np.arctan2(p[:, 2] / az, p[:, 1] / ay) / (2 * np.pi) % 1.0) * tex.shape[1]
        return sample_bilinear(tex, rows, cols)
    if prim.kind == "wall":
        a, b = p[:, 0], p[:, 1]
    elif prim.kind == "box":
        # Planar mapping on the face the point lies on.
        ratio = np.abs(p) / np.asarray(prim.dims)
        axis = np.argmax(ratio, axis=1)
        a = np.where(axis == 0, p[:, 1], p[:, 0])
        b = np.where(axis == 2, p[:, 1], p[:, 2])
    else:
        a, b = p[:, 0], p[:, 1]
    scale = tex.shape[0] / prim.texture_period_m
    return sample_bilinear(tex, b * scale, a * scale, wrap_rows=True)


def render(primitives: list[Primitive], camera: CameraModel, rays: np.ndarray,
           background: RenderResult | None = None, lighting: Lighting | None = None) -> RenderResult:
    """Render depth, primitive labels and shaded colour.

    Parameters
    ----------
    primitives
        At most 254 primitives; label k + 1 is primitive k.
    rays : (H, W, 2) float32
        Normalised coordinates of the pixel centres (:func:`twistcap.calib.ray_map`).
    background
        A render of the static primitives alone (same list order, same lighting); they are then not traced again.
    lighting
        The light (default :class:`Lighting`).
    """
    lighting = lighting or Lighting()
    H, W = camera.height, camera.width
    if background is None:
        zbuf = np.full((H, W), np.inf, dtype=np.float32)
        labels = np.zeros((H, W), dtype=np.uint8)
        color = np.zeros((H, W, 3), dtype=np.float32)
    else:
        zbuf, labels, color = background.depth.copy(), background.labels.copy(), background.color.copy()
    boxes = []
    for k, prim in enumerate(primitives):
        u0, u1, v0, v1 = _bbox(prim, camera)
        if background is not None and prim.static:
            u0 = u1 = v0 = v1 = 0
        boxes.append((u0, u1, v0, v1))
        if u0 >= u1 or v0 >= v1:
            continue
        xn = rays[v0:v1, u0:u1, 0]
        yn = rays[v0:v1, u0:u1, 1]
        t = _intersect(prim, xn, yn)
        region = zbuf[v0:v1, u0:u1]
        closer = t < region  # NaN compares False
        region[closer] = t[closer]
        labels[v0:v1, u0:u1][closer] = k + 1
    for k, (prim, (u0, u1, v0, v1)) in enumerate(zip(primitives, boxes)):
        mask = labels[v0:v1, u0:u1] == k + 1
        if not mask.any():
            continue
        sub = rays[v0:v1, u0:u1]
        color[v0:v1, u0:u1][mask] = _shade(prim, sub[..., 0][mask], sub[..., 1][mask], zbuf[v0:v1, u0:u1][mask],
                                            lighting)
    return RenderResult(zbuf, labels, color)
