"""Signed-distance-like fields for building smooth bodies: primitives and smooth unions.

A field maps points (P, 3) float64 to values (P,) float64, negative inside, positive outside,
in metres near the surface. The primitives here are exact distances (round cones) or first-order
estimates |F| / |grad F| of an implicit F (ellipsoids, swept ellipses), which is all a smooth
union and a Newton projection onto the zero set need: the blends are shaped by values within a
few centimetres of the surface, where the estimates are good.

Every primitive reports an axis-aligned box outside of which it is at least `margin` away from
the surface, so a union evaluates each primitive only on the points that can feel it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (C1) of two fields; equals min(a, b) where |a - b| >= k.

    The blend adds at most k / 4 of material where the two surfaces meet, so k is the fillet
    size in metres.
    """
    if k <= 0:
        return np.minimum(a, b)
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


def pchip_slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Fritsch-Carlson slopes for monotone cubic interpolation.

    x : (K,) strictly increasing; y : (K, C). Returns (K, C): zero at local extrema of the
    keys, so a profile never overshoots the values it was given (no bulge between two keys).
    """
    h = np.diff(x)[:, None]                       # (K-1, 1)
    delta = np.diff(y, axis=0) / h                # (K-1, C) secant slopes
    d = np.zeros_like(y)
    if x.shape[0] == 2:
        d[:] = delta[0]
        return d
    w1 = 2 * h[1:] + h[:-1]
    w2 = h[1:] + 2 * h[:-1]
    same = delta[:-1] * delta[1:] > 0
    safe0 = np.where(same, delta[:-1], 1.0)
    safe1 = np.where(same, delta[1:], 1.0)
    d[1:-1] = np.where(same, (w1 + w2) / (w1 / safe0 + w2 / safe1), 0.0)
    # One-sided three-point ends, clipped so they keep the sign of the first secant.
    for end, (d0, d1, h0, h1) in {0: (delta[0], delta[1], h[0], h[1]),
                                  -1: (delta[-1], delta[-2], h[-1], h[-2])}.items():
        e = ((2 * h0 + h1) * d0 - h0 * d1) / (h0 + h1)
        e = np.where(e * d0 <= 0, 0.0, e)
        e = np.where((d0 * d1 < 0) & (np.abs(e) > 3 * np.abs(d0)), 3 * d0, e)
        d[end] = e
    return d


@dataclass
class Profile:
    """Columns of values keyed along a parameter, interpolated by monotone cubics.

    keys : (K,) strictly increasing; values : (K, C). Outside the keys the end values hold.
    """

    keys: np.ndarray
    values: np.ndarray
    slopes: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        self.keys = np.asarray(self.keys, dtype=np.float64)
        self.values = np.asarray(self.values, dtype=np.float64)
        if self.keys.ndim != 1 or self.values.shape[0] != self.keys.shape[0]:
            raise ValueError(f"Profile keys {self.keys.shape} do not match values "
                             f"{self.values.shape}")
        if np.any(np.diff(self.keys) <= 0):
            raise ValueError(f"Profile keys must increase strictly: {self.keys}")
        self.slopes = pchip_slopes(self.keys, self.values)

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """t : (P,) -> (P, C)."""
        k = self.keys
        tc = np.clip(t, k[0], k[-1])
        i = np.clip(np.searchsorted(k, tc, side="right") - 1, 0, k.shape[0] - 2)
        h = (k[i + 1] - k[i])[:, None]
        u = ((tc - k[i]) / (k[i + 1] - k[i]))[:, None]
        u2, u3 = u * u, u * u * u
        return ((2 * u3 - 3 * u2 + 1) * self.values[i] + (u3 - 2 * u2 + u) * h * self.slopes[i]
                + (-2 * u3 + 3 * u2) * self.values[i + 1] + (u3 - u2) * h * self.slopes[i + 1])


def frame(axis: np.ndarray, front: np.ndarray) -> np.ndarray:
    """(3, 3) rows (u, w, e): e along axis, w = front made perpendicular to e, u = e x w."""
    e = np.asarray(axis, dtype=np.float64)
    e = e / np.linalg.norm(e)
    w = np.asarray(front, dtype=np.float64)
    w = w - e * (w @ e)
    w = w / np.linalg.norm(w)
    return np.stack([np.cross(e, w), w, e])


class Primitive:
    """Base: a field with a bounding box. Subclasses set `lo`, `hi` (3,) and `__call__`."""

    lo: np.ndarray
    hi: np.ndarray

    def __call__(self, p: np.ndarray) -> np.ndarray:
        """p : (P, 3) float64 -> (P,) float64 distance estimate."""
        raise NotImplementedError


class Ellipsoid(Primitive):
    """Ellipsoid with semi-axes `radii` along the rows of `axes` (orthonormal (3, 3))."""

    def __init__(self, center, radii, axes=None, margin: float = 0.1):
        self.center = np.asarray(center, dtype=np.float64)
        self.radii = np.asarray(radii, dtype=np.float64)
        self.axes = np.eye(3) if axes is None else np.asarray(axes, dtype=np.float64)
        reach = np.abs(self.axes.T) @ self.radii + margin  # box of the rotated ellipsoid
        self.lo, self.hi = self.center - reach, self.center + reach

    def __call__(self, p):
        q = (p - self.center) @ self.axes.T               # (P, 3) local coordinates
        k0 = np.linalg.norm(q / self.radii, axis=1)
        k1 = np.linalg.norm(q / self.radii ** 2, axis=1)
        # k0 (k0 - 1) / k1 is the first-order distance; at the centre fall back to -min radius.
        return np.where(k1 > 1e-12, k0 * (k0 - 1.0) / np.maximum(k1, 1e-12), -self.radii.min())


class RoundCone(Primitive):
    """Exact distance to the convex hull of two spheres (a, ra) and (b, rb)."""

    def __init__(self, a, ra: float, b, rb: float, margin: float = 0.1):
        self.a = np.asarray(a, dtype=np.float64)
        self.b = np.asarray(b, dtype=np.float64)
        self.ra, self.rb = float(ra), float(rb)
        r = max(ra, rb) + margin
        self.lo = np.minimum(self.a, self.b) - r
        self.hi = np.maximum(self.a, self.b) + r

    def __call__(self, p):
        # Inigo Quilez's round cone, in the plane of the axis and the point.
        ba = self.b - self.a
        l2 = ba @ ba
        rr = self.ra - self.rb
        a2 = l2 - rr * rr
        il2 = 1.0 / l2
        pa = p - self.a
        y = pa @ ba
        z = y - l2
        x2v = pa * l2 - y[:, None] * ba
        x2 = np.einsum("pi,pi->p", x2v, x2v)
        y2 = y * y * l2
        z2 = z * z * l2
        k = np.sign(rr) * rr * rr * x2
        d_mid = (np.sqrt(x2 * a2 * il2) + y * rr) * il2 - self.ra
        d_a = np.sqrt(x2 + y2) * il2 - self.ra
        d_b = np.sqrt(x2 + z2) * il2 - self.rb
        return np.where(np.sign(z) * a2 * z2 > k, d_b,
                        np.where(np.sign(y) * a2 * y2 < k, d_a, d_mid))


class Sweep(Primitive):
    """A generalised cylinder: a cross-section swept along segment a -> b.

    The cross-section at axial parameter t (0 at a, 1 at b; `profile` may key outside [0, 1]
    and is clamped to its keys) is a super-ellipse |x/ru|^n + |z/rz|^n = 1 centred at (du, dw),
    with rz = rf in front (z > 0) and rb behind, so a torso can have a flat back and a round
    belly; the halves meet with matching tangents at z = 0. Axes: e along the segment,
    w = `front` made perpendicular to e, u = e x w. profile columns: ru, rf, rb, du, dw, n.
    Beyond the first and last key the end cross-section is closed by a dome `cap0` / `cap1`
    metres long (its semi-axis along e); a cap of 0 is a flat end, for ends buried in other
    parts.
    """

    COLUMNS = ("ru", "rf", "rb", "du", "dw", "n")

    def __init__(self, a, b, front, profile: Profile, cap0: float = 0.0, cap1: float = 0.0,
                 margin: float = 0.1):
        self.a = np.asarray(a, dtype=np.float64)
        self.b = np.asarray(b, dtype=np.float64)
        self.length = float(np.linalg.norm(self.b - self.a))
        self.frame = frame(self.b - self.a, front)
        if profile.values.shape[1] != len(self.COLUMNS):
            raise ValueError(f"Sweep profile needs columns {self.COLUMNS}, got "
                             f"{profile.values.shape[1]}")
        self.profile = profile
        self.caps = (float(cap0), float(cap1))
        v = profile.values
        r = float(np.max(np.abs(v[:, 3:5]).sum(axis=1) + v[:, :3].max(axis=1))) + margin
        e = (self.b - self.a) / self.length
        ends = self.a + np.outer(profile.keys[[0, -1]], self.b - self.a)
        ends = ends + np.outer([-cap0, cap1], e)
        self.lo = ends.min(axis=0) - r
        self.hi = ends.max(axis=0) + r

    def __call__(self, p):
        q = (p - self.a) @ self.frame.T                    # (P, 3): u, w, axial metres
        t = q[:, 2] / self.length
        ru, rf, rb, du, dw, n = self.profile(t).T
        x = np.abs(q[:, 0] - du) / ru
        zs = q[:, 1] - dw
        rz = np.where(zs > 0, rf, rb)
        z = np.abs(zs) / rz
        xn, zn = x ** n, z ** n
        k0 = (xn + zn) ** (1.0 / n)
        # grad k0 = k0^(1-n) (x^(n-1) / ru, z^(n-1) / rz); distance ~ (k0 - 1) / |grad k0|.
        g = np.hypot(xn / np.maximum(x, 1e-12) / ru, zn / np.maximum(z, 1e-12) / rz)
        g = g * np.maximum(k0, 1e-12) ** (1.0 - n)
        k = self.profile.keys
        before = t < k[0]
        da = np.maximum(k[0] - t, t - k[-1]) * self.length      # > 0 beyond an end
        cap = np.where(before, self.caps[0], self.caps[1])
        domed = (da > 0) & (cap > 0)
        # Dome: K = sqrt(k0^2 + (da / cap)^2) = 1, with |grad K| from the chain rule.
        s = np.where(domed, da / np.where(cap > 0, cap, 1.0), 0.0)
        kk = np.sqrt(k0 * k0 + s * s)
        gk = np.hypot(k0 * g, s / np.where(cap > 0, cap, 1.0)) / np.maximum(kk, 1e-12)
        kk = np.where(domed, kk, k0)
        gk = np.where(domed, gk, g)
        dc = np.where(gk > 1e-12, (kk - 1.0) / np.maximum(gk, 1e-12), -np.minimum(ru, rb))
        # A flat end: the exact distance to a capped cylinder of that cross-section.
        d_flat = np.minimum(np.maximum(dc, da), 0.0) + np.hypot(np.maximum(dc, 0.0),
                                                                np.maximum(da, 0.0))
        return np.where(cap > 0, dc, d_flat)


class Mirror(Primitive):
    """The mirror image of a primitive in the plane x = 0 (the body's other side)."""

    def __init__(self, inner: Primitive):
        self.inner = inner
        self.lo = np.array([-inner.hi[0], inner.lo[1], inner.lo[2]])
        self.hi = np.array([-inner.lo[0], inner.hi[1], inner.hi[2]])

    def __call__(self, p):
        return self.inner(p * np.array([-1.0, 1.0, 1.0]))


class Floor(Primitive):
    """A field cut flat below y = y0 (smooth maximum with the half-space y >= y0, fillet k)."""

    def __init__(self, inner: Primitive, y0: float = 0.0, k: float = 0.005):
        self.inner, self.y0, self.k = inner, float(y0), float(k)
        self.lo, self.hi = inner.lo, inner.hi

    def __call__(self, p):
        return -smooth_min(-self.inner(p), p[:, 1] - self.y0, self.k)


def in_box(p: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Indices (K,) int64 of the points p (P, 3) inside the box [lo, hi], narrowed one axis at a
    time so the later tests run on the few points the earlier ones kept."""
    idx = np.nonzero((p[:, 0] >= lo[0]) & (p[:, 0] <= hi[0]))[0]
    for axis in (1, 2):
        q = p[idx, axis]
        idx = idx[(q >= lo[axis]) & (q <= hi[axis])]
    return idx


class Union(Primitive):
    """Primitives merged in order: value = smooth_min(value so far, primitive, blend).

    parts : (primitive, blend metres) pairs; a part may itself be a Union, so a hand can be
    blended tightly inside itself and loosely with the arm.
    """

    def __init__(self, parts: list[tuple[Primitive, float]], outside: float = 1.0):
        if not parts:
            raise ValueError("Union needs at least one part")
        self.parts = parts
        self.outside = float(outside)
        self.lo = np.min([prim.lo for prim, _ in parts], axis=0)
        self.hi = np.max([prim.hi for prim, _ in parts], axis=0)

    def __call__(self, p):
        # Points outside a part's box are at least its margin from it, so they read the
        # positive `outside` until some part claims them; the sign is right either way.
        value = np.full(p.shape[0], self.outside)
        for prim, blend in self.parts:
            near = in_box(p, prim.lo, prim.hi)
            if near.size:
                value[near] = smooth_min(value[near], prim(p[near]), blend)
        return value


def nearest_label(leaves: list[tuple[int, Primitive]], p: np.ndarray) -> np.ndarray:
    """Label of the primitive with the smallest value at each point.

    leaves : (label, primitive) pairs; p : (P, 3). Returns (P,) int64; -1 where no box holds
    the point.
    """
    best = np.full(p.shape[0], np.inf)
    label = np.full(p.shape[0], -1, dtype=np.int64)
    for lab, prim in leaves:
        near = in_box(p, prim.lo, prim.hi)
        if near.size == 0:
            continue
        d = prim(p[near])
        closer = d < best[near]
        best[near[closer]] = d[closer]
        label[near[closer]] = lab
    return label
