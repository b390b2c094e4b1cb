"""Pictures of what the analysis finds, drawn offscreen: the segments (the paper's Fig. 7).

Entry points: `segment_picture(template, seg, rig)` -> (H, 2 W, 3) uint8; `split_corners`, which
cuts triangles into corner patches so per-vertex values show crisp.
"""

from __future__ import annotations

import numpy as np

from ..analysis.rig import Rig
from ..analysis.segmentation import SEGMENT_COLORS, Segmentation
from ..gpu.offscreen import render_meshes
from ..template import Template
from ..view.camera import Camera


def split_corners(positions: np.ndarray, normals: np.ndarray, triangles: np.ndarray,
                  values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cut every triangle into its three corner regions, so that per-vertex values (segment
    colours) show as crisp patches instead of blending across the triangle.

    positions, normals : (V, 3); triangles : (T, 3) int; values : (V, C) per-vertex data.
    Returns positions, normals (18 T, 3) float64, triangles (6 T, 3) uint32 and values
    (18 T, C): corner a's region is the quad (a, mid ab, centroid, mid ca), as two triangles,
    carrying a's value; normals are interpolated like the positions.
    """
    tri = np.asarray(triangles, dtype=np.int64)

    def corners(a: np.ndarray) -> np.ndarray:
        a = np.asarray(a, dtype=np.float64)[tri]                       # (T, 3 corners, 3)
        g = a.mean(axis=1, keepdims=True)                              # centroid
        nxt = np.roll(a, -1, axis=1)
        prv = np.roll(a, 1, axis=1)
        # (T, 3 corners, 6 points): two triangles (c, m_next, g) and (c, g, m_prev), CCW.
        quad = [a, 0.5 * (a + nxt), np.broadcast_to(g, a.shape),
                a, np.broadcast_to(g, a.shape), 0.5 * (a + prv)]
        return np.stack(quad, axis=2).reshape(-1, 3)

    pos = corners(positions)
    nrm = corners(normals)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    val = np.repeat(np.asarray(values)[tri], 6, axis=1).reshape(-1, np.shape(values)[1])
    out_tri = np.arange(pos.shape[0], dtype=np.uint32).reshape(-1, 3)
    return pos, nrm, out_tri, val


def segment_picture(template: Template, seg: Segmentation, rig: Rig,
            size: tuple[int, int] = (480, 800)) -> np.ndarray:
    """The segments in SEGMENT_COLORS, seen from the front and from the body's left side,
    side by side (the paper's Fig. 7): (H, 2 W, 3) uint8 for size = (W, H) per view.

    The bind pose is drawn in the body's own axes (Rig.body_frame), so a template that is
    Z-up, faces +X or stands off the origin is shown upright and facing the camera.
    """
    frame = rig.body_frame()
    centre = template.positions.astype(np.float64).mean(axis=0)
    pos = (template.positions - centre) @ frame        # rows: p^T F = (F^T p)^T, body axes
    nrm = template.normals.astype(np.float64) @ frame
    p, n, tri, col = split_corners(pos, nrm, template.triangles, SEGMENT_COLORS[seg.labels])
    views = []
    for view in ("front", "side"):
        cam = Camera.framing(pos, size[0], size[1], view=view)
        views.append(render_meshes(p, n, tri, cam, colors=col[None]).rgb)
    return np.concatenate(views, axis=1)
