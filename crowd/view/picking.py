"""Which person is under a pixel: a ray from the camera against each person's upright
capsule (floor to head, around the posed root joint). Pure numpy, from the palettes the GPU
pose pass wrote."""

from __future__ import annotations

import numpy as np

from .camera import Camera

PICK_RADIUS = 0.35  # m, a person's capsule radius for clicking


def pixel_ray(camera: Camera, px: float, py: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixel (top-left origin) -> (origin (3,), unit direction (3,)) in world space."""
    ndc = np.array([2 * px / camera.width - 1, 1 - 2 * py / camera.height])
    inv = np.linalg.inv(camera.view_proj)
    near = inv @ np.array([ndc[0], ndc[1], -1.0, 1.0])
    far = inv @ np.array([ndc[0], ndc[1], 1.0, 1.0])
    a, b = near[:3] / near[3], far[:3] / far[3]
    return a, (b - a) / np.linalg.norm(b - a)


def pick(origin: np.ndarray, direction: np.ndarray, roots: np.ndarray, heights: np.ndarray,
         radius: float = PICK_RADIUS) -> int:
    """Nearest person whose vertical capsule (axis from (x, 0, z) to (x, height, z) under
    each root (N, 3)) the ray hits; -1 when it hits none."""
    n = roots.shape[0]
    if n == 0:
        return -1
    # Closest approach between the ray and each vertical axis line, in the floor plane.
    d2 = direction[[0, 2]]
    rel = roots[:, [0, 2]] - origin[[0, 2]]
    dd = float(d2 @ d2)
    t = (rel @ d2) / dd if dd > 1e-12 else np.zeros(n)
    t = np.maximum(t, 0.0)
    hit = origin + t[:, None] * direction
    miss = np.linalg.norm(hit[:, [0, 2]] - roots[:, [0, 2]], axis=1)
    ok = (miss <= radius) & (hit[:, 1] >= -radius) & (hit[:, 1] <= heights + radius)
    if not ok.any():
        return -1
    return int(np.argmin(np.where(ok, t, np.inf)))


def describe_pick(view, px: float, py: float) -> str:
    """A report of the person under pixel (px, py) of the view's camera."""
    cam = view.camera()
    origin, direction = pixel_ray(cam, px, py)
    best = None
    for g, p in zip(view.groups, view.pipelines, strict=True):
        pal = p.palettes()[:, p.root_joint]
        roots = pal[:, :3, :3] @ p.root_bind + pal[:, :3, 3]
        heights = np.full(len(roots), 2.0 * float(p.root_bind[1]) + 0.2)
        k = pick(origin, direction, roots, heights)
        if k >= 0:
            dist = float(np.linalg.norm(roots[k] - origin))
            if best is None or dist < best[0]:
                best = (dist, g, k)
    if best is None:
        return "nobody there"
    _, g, k = best
    head = f"person {int(g.index[k])} ({g.sex}, {g.template.name})"
    if g.measurements is None:
        return (f"{head}: everyone here has the template's body (population source "
                f"'{view.scene.source}')")
    lines = [f"{head}:"]
    for key, values in g.measurements.items():
        pct = g.percentiles[key][k] if g.percentiles is not None else float("nan")
        survey = (f"   (survey {g.survey_mm[key][k]:.0f} mm)"
                  if g.survey_mm and key in g.survey_mm else "")
        lines.append(f"  {key:<22} {values[k]:8.1f} mm   {pct:5.1f} percentile{survey}")
    return "\n".join(lines)
