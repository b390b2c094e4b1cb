"""Pinhole cameras in numpy: the matrices the draw shaders get, and the same projection on the
CPU so tests can predict where a vertex lands in the picture.

Column vectors; OpenGL clip space (z in [-1, 1]); pixel (0, 0) is the top-left corner of the
top-left pixel of the saved image (rows top-down, as PNG stores them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VIEWS = {
    # direction from the target to the eye, for a body that faces +Z
    "front": (0.0, 0.0, 1.0),
    "back": (0.0, 0.0, -1.0),
    "side": (1.0, 0.0, 0.0),       # the body's left side
    "three_quarter": (0.55, 0.18, 0.82),
}


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """World -> view matrix (4, 4): the camera looks down its -Z axis."""
    eye = np.asarray(eye, dtype=np.float64)
    f = np.asarray(target, dtype=np.float64) - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    if np.linalg.norm(s) < 1e-9:  # looking straight up or down
        s = np.cross(f, (0.0, 0.0, -1.0))
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def perspective(fov_y: float, aspect: float, near: float, far: float) -> np.ndarray:
    """View -> clip matrix (4, 4); fov_y in radians."""
    f = 1.0 / np.tan(fov_y / 2)
    m = np.zeros((4, 4))
    m[0, 0] = f / aspect
    m[1, 1] = f
    m[2, 2] = (far + near) / (near - far)
    m[2, 3] = 2 * far * near / (near - far)
    m[3, 2] = -1.0
    return m


@dataclass
class Camera:
    """A camera for a `width` x `height` picture.

    view, proj : (4, 4) float64 column-vector matrices.
    """

    view: np.ndarray
    proj: np.ndarray
    width: int
    height: int

    @property
    def view_proj(self) -> np.ndarray:
        return self.proj @ self.view

    @property
    def eye(self) -> np.ndarray:
        """(3,) camera position in world space."""
        return np.linalg.inv(self.view)[:3, 3]

    def project(self, points: np.ndarray) -> np.ndarray:
        """points (..., 3) world -> (..., 3): pixel x, pixel y (top-down), NDC depth."""
        p = np.asarray(points, dtype=np.float64)
        clip = np.einsum("ij,...j->...i", self.view_proj[:, :3], p) + self.view_proj[:, 3]
        ndc = clip[..., :3] / clip[..., 3:4]
        x = (ndc[..., 0] + 1) * 0.5 * self.width
        y = (1 - ndc[..., 1]) * 0.5 * self.height
        return np.stack([x, y, ndc[..., 2]], axis=-1)

    @classmethod
    def framing(cls, points: np.ndarray, width: int, height: int, view: str = "front",
                fov_y_deg: float = 30.0, margin: float = 0.06) -> Camera:
        """A camera looking along `view` (a key of VIEWS or a (3,) direction) at the centre of
        the bounding box of `points` (P, 3), as close as it can be with every point inside
        the picture and `margin` of each half-width to spare."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        centre = 0.5 * (lo + hi)
        radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-6)
        d = np.asarray(VIEWS[view] if isinstance(view, str) else view, dtype=np.float64)
        d /= np.linalg.norm(d)
        aspect = width / height
        fov_y = np.radians(fov_y_deg)
        tan_y = np.tan(fov_y / 2) * (1 - margin)
        tan_x = np.tan(fov_y / 2) * aspect * (1 - margin)
        # In the camera's axes (fixed by the view direction alone), a point at lateral offsets
        # (x, y) and depth z towards the eye is inside when |x| <= (dist - z) tan_x, and the
        # same for y: the nearest distance that keeps every point inside.
        rot = look_at(d, np.zeros(3))[:3, :3]
        local = (pts - centre) @ rot.T
        need = np.maximum(np.abs(local[:, 0]) / tan_x, np.abs(local[:, 1]) / tan_y) + local[:, 2]
        dist = max(float(need.max()), radius * 1e-3)
        eye = centre + d * dist
        near = max(dist - radius * 1.5, dist * 0.01)
        return cls(look_at(eye, centre), perspective(fov_y, aspect, near, dist + radius * 1.5),
                   width, height)
