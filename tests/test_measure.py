"""Landmarks and measurement: analytic shapes first, then an independent slicer, then bodies.

Tolerances are in physical units or stated relative to the quantity: a girth to 0.5 % of 2 pi r
on a polygonal tube (the polygon's own shortfall is 0.04 % at 64 sides), a mannequin girth to
1 mm of trimesh's section, a similarity transform to 1e-6 relative (float64 all through).
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from rig_changes import SERIES, t_pose
from scipy.spatial import ConvexHull

from crowd.analysis import landmarks, measure, posture
from crowd.analysis.hull import HULL_ULPS, convex_hull_perimeter, plane_coordinates
from crowd.analysis.landmarks import (
    ACROMION_ABOVE_SHOULDER,
    ACROMION_OUTSIDE_SHOULDER,
    KEYS,
    LANDMARKS,
    LandmarkError,
    analyse,
    section,
)
from crowd.analysis.measure import Band, Girth, MeasureError, loop_girth
from crowd.analysis.posture import canonical_posture
from crowd.analysis.rig import find_rig
from crowd.app.cli import main
from crowd.exchange import gltf_io
from crowd.sizing.anthropometry import ansur2_survey, survey_keys
from crowd.template import Template
from crowd.transforms import quat_from_axis_angle, quat_to_matrix
from helpers import cylinder_chain

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
ANSUR = SHARED / "data" / "ansur2"
SCENES = ROOT / "scenes"
MAKEHUMAN = SHARED / "models" / "makehuman"
KHRONOS = SHARED / "models" / "khronos"


def _need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"{path} not present (tests need ../shared or the generated mannequins)")
    return path


def _load(path: Path) -> Template:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the Khronos samples' weights are renormalised
        return gltf_io.load(_need(path))


_CACHE: dict[Path, tuple[Template, landmarks.Measurer]] = {}


def _analysed(path: Path) -> tuple[Template, landmarks.Measurer]:
    if path not in _CACHE:
        t = _load(path)
        _CACHE[path] = (t, analyse(t))
    return _CACHE[path]


def _joints(t: Template) -> np.ndarray:
    """(J, 3) the template's bind-pose joints, which a Measurer measures a body with."""
    return find_rig(t).positions


def _rotation(axis, deg: float) -> np.ndarray:
    return quat_to_matrix(quat_from_axis_angle(np.asarray(axis, float), np.radians(deg)))


def _transformed(t: Template, scale: float = 1.0, rot: np.ndarray | None = None,
                 shift=(0.0, 0.0, 0.0)) -> Template:
    """The template with its bind pose moved by x -> scale * rot @ x + shift (mesh and
    joints alike: the inverse bind matrices follow)."""
    m = np.eye(4)
    m[:3, :3] = scale * (np.eye(3) if rot is None else rot)
    m[:3, 3] = shift
    p = t.positions.astype(np.float64) @ m[:3, :3].T + m[:3, 3]
    ibm = t.inverse_bind.astype(np.float64) @ np.linalg.inv(m)
    return Template(positions=p.astype(np.float32), normals=t.normals, triangles=t.triangles,
                    joints=t.joints, weights=t.weights, node_names=t.node_names,
                    node_parents=t.node_parents, node_translations=t.node_translations,
                    node_rotations=t.node_rotations, node_scales=t.node_scales,
                    skin_joints=t.skin_joints, inverse_bind=ibm.astype(np.float32),
                    clips=t.clips, name=t.name + "_moved")


# --- convex hulls ------------------------------------------------------------------------------

def _scipy_perimeter(p: np.ndarray) -> float:
    try:
        return float(ConvexHull(p).area)  # in 2-D, qhull's "area" is the perimeter
    except Exception:  # all points collinear: the hull is a doubled segment
        q = p - p.mean(axis=0)
        s = q @ np.linalg.svd(q)[2][0]
        return 2.0 * float(s.max() - s.min())


def _point_sets(rng, b: int, k: int, kind: str) -> np.ndarray:
    if kind == "gauss":
        return rng.normal(size=(b, k, 2))
    if kind == "star":  # star-shaped rings with deep dents, in loop order (body-slice-like)
        a = np.sort(rng.uniform(0, 2 * np.pi, (b, k)), axis=1)
        r = rng.uniform(0.2, 1.0, (b, k))
        return np.stack([r * np.cos(a), r * np.sin(a)], -1) + rng.normal(size=(b, 1, 2))
    if kind == "thin":  # nearly collinear, with repeated points
        p = rng.normal(size=(b, k, 2)) * [1.0, 1e-3]
        p[:, ::3] = p[:, :1]
        return p
    return rng.integers(0, 4, size=(b, k, 2)).astype(float)  # grid: ties everywhere


@pytest.mark.parametrize("kind", ["gauss", "star", "thin", "grid"])
def test_hull_perimeter_matches_scipy(kind):
    rng = np.random.default_rng(7)
    for k in (3, 4, 7, 30, 97):
        p = _point_sets(rng, 16, k, kind)
        ref = np.array([_scipy_perimeter(q) for q in p])
        try:
            hint = np.zeros(k, bool)
            hint[ConvexHull(p[0]).vertices] = True  # row 0's hull, a wrong guess for the others
        except Exception:
            hint = None
        # Per-row hints, some wrong: the points' own (scrambled) order, at random.
        rows = rng.random((16, k)) < 0.5
        rows[:, :3] = True
        for h in (None, hint, rows):
            per, on = convex_hull_perimeter(p, hint=h)
            np.testing.assert_allclose(per, ref, rtol=1e-12, atol=1e-12)
            for q, flags in zip(p, on, strict=True):  # every true hull vertex is flagged
                if kind != "thin" and kind != "grid":
                    kept = {tuple(x) for x in q[flags]}
                    assert {tuple(x) for x in q[ConvexHull(q).vertices]} <= kept
            per32, _ = convex_hull_perimeter(p.astype(np.float32), hint=h)
            assert per32.dtype == np.float32
            np.testing.assert_allclose(per32, ref, rtol=1e-6, atol=1e-6)


def test_hull_hint_shortcut_is_exact_on_deformed_copies():
    """Deformed copies of a non-convex loop (the fast path's case) and a scrambled copy (which
    must fall back) both give scipy's perimeter."""
    rng = np.random.default_rng(3)
    a = np.linspace(0, 2 * np.pi, 80, endpoint=False)
    r = 1.0 + 0.3 * np.sin(5 * a)                          # a five-lobed, dented ring
    ring = np.stack([r * np.cos(a), r * np.sin(a)], -1)
    hint = np.zeros(80, bool)
    hint[ConvexHull(ring).vertices] = True
    copies = ring[None] * rng.uniform(0.8, 1.2, (50, 1, 2)) + rng.normal(0, 0.02, (50, 80, 2))
    copies[-1] = copies[-1][rng.permutation(80)]
    per, _ = convex_hull_perimeter(copies, hint=hint)
    np.testing.assert_allclose(per, [_scipy_perimeter(q) for q in copies], rtol=1e-12)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_shared_hint_with_copies(dtype):
    """A hint shared by every row with two copies of a point side by side (a welded seam cuts
    the slice twice at one place): a copy of a hull vertex changes nothing, and a dent hinted
    with its copy, whose zero edge would hide the dent's right turn, is not taken for the
    hull."""
    a = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    ring = np.stack([np.cos(a), 0.6 * np.sin(a)], -1)
    seam = np.insert(ring, 5, ring[5] + 1e-9, axis=0)            # copy of a hull vertex
    dent = np.insert(ring, 20, [[-0.5, 0.0], [-0.5, 1e-9]], axis=0)  # a dent and its copy
    for pts in (seam, dent):
        rng = np.random.default_rng(1)
        copies = (pts[None] * rng.uniform(0.9, 1.1, (8, 1, 2))).astype(dtype)
        per, _ = convex_hull_perimeter(copies, hint=np.ones(len(pts), bool))
        ref = [_scipy_perimeter(q.astype(np.float64)) for q in copies]
        np.testing.assert_allclose(per, ref, rtol=1e-12 if dtype == np.float64 else 2e-6)


def test_hull_hint_shortcut_refuses_a_pentagram():
    """A pentagon's corners hinted in pentagram order turn left everywhere with the centre on
    the left of every edge, but wind twice round it: not the hull."""
    a = 2 * np.pi * np.array([0, 2, 4, 1, 3]) / 5
    star = np.stack([np.cos(a), np.sin(a)], -1)[None]
    per, _ = convex_hull_perimeter(star, hint=np.ones(5, bool))
    assert per[0] == pytest.approx(10 * np.sin(np.pi / 5), rel=1e-12)


def _jittered_proxies(t, m, n: int, seed: int) -> np.ndarray:
    """(n, U + A, 3) float64 proxy rows (vertices, then joints) of the template scaled per
    axis (0.85-1.15), its vertices jittered by 2 mm, so that hulls differ from body to body."""
    rng = np.random.default_rng(seed)
    p = m.proxy_rows(t.positions.astype(np.float64), _joints(t))[0]
    out = p[None] * rng.uniform(0.85, 1.15, (n, 1, 3))
    out[:, :m.vertices.size] += rng.normal(0, 0.002, (n, m.vertices.size, 3))
    return out


def _girth_slices(m, body: np.ndarray) -> dict[str, np.ndarray]:
    """The slice points (K, 3) each girth of one body's proxy rows (U + A, 3) is taped on."""
    u = m.vertices.size
    positions = np.zeros((m.num_vertices, 3), dtype=body.dtype)  # posed in the body's precision
    positions[m.vertices] = body[:u]
    joints = np.zeros((m.num_joints, 3), dtype=body.dtype)
    joints[m.joints] = body[u:]
    return {k: v for k, v in m.slices(positions, joints).items() if k.endswith("girth")}


def _assert_hints_hold_hulls(m, bodies: np.ndarray, hulls: dict[int, np.ndarray]) -> None:
    """Each body's hint holds its ring girths' hull vertices: the perimeter scipy gives,
    within the hull's own tolerance (HULL_ULPS of the slice's size in the body's precision,
    which a point that barely bulges past a chord may cost: in float32, 3 µm)."""
    rings = {p.ring: m.keys[k] for k, p in enumerate(m.programs) if isinstance(p, Girth)}
    ulps = 1e-12 if bodies.dtype == np.float64 else float(HULL_ULPS
                                                         * np.finfo(np.float32).eps)
    for body, n in zip(bodies, range(len(bodies)), strict=True):
        slices = _girth_slices(m, body)
        for r, h in hulls.items():
            if r not in rings:
                continue
            q = slices[rings[r]]
            x, y = plane_coordinates(q.T[:, :, None])
            flat = np.stack([x[:, 0], y[:, 0]], -1)
            assert _scipy_perimeter(flat[h[n]]) == pytest.approx(_scipy_perimeter(flat),
                                                                 rel=ulps)


def test_per_body_hulls_change_nothing_but_time(makehuman_female):
    """measure_proxies with per-body hull hints (the template's, then each body's own from the
    call before, as a fit passes them) gives what it gives without, and leaves in the hints
    every body's hull vertices."""
    t, m = makehuman_female
    bodies = _jittered_proxies(t, m, 5, seed=2)
    plain = m.measure_proxies(bodies)
    hulls = m.hull_hints(5)
    assert all(h.shape[0] == 5 for h in hulls.values())
    np.testing.assert_allclose(m.measure_proxies(bodies, hulls=hulls), plain, rtol=1e-14)
    moved = bodies * [1.01, 1.0, 0.98]
    np.testing.assert_allclose(m.measure_proxies(moved, hulls=hulls), m.measure_proxies(moved),
                               rtol=1e-14)
    _assert_hints_hold_hulls(m, moved, hulls)
    with pytest.raises(MeasureError, match="hull hint"):
        m.measure_proxies(bodies, hulls={0: np.ones((4, 3), bool)})


def test_hull_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(B, K, 2\)"):
        convex_hull_perimeter(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="hint"):
        convex_hull_perimeter(np.zeros((2, 5, 2)), hint=np.ones(4, bool))


# --- slicing: a skinned tube, analytically ------------------------------------------------------

R, SIDES = 0.1, 64
POLYGON = 2 * SIDES * R * np.sin(np.pi / SIDES)  # a regular 64-gon: 0.04 % short of 2 pi r


def _tube_loop(t: Template, origin, normal):
    chains = section(t.positions, t.triangles, origin, normal)
    assert len(chains) == 1 and chains[0].closed
    return chains[0]


def test_section_of_a_tube_is_one_ordered_ring():
    """Each quad of the tube is two triangles, so a cross-section cuts its two upright edges
    and its diagonal: 2 x SIDES points, in order round the axis, on the 64-gon."""
    t = cylinder_chain(radius=R, lengths=(0.5, 0.5), rings_per_bone=8, sides=SIDES)
    c = _tube_loop(t, [0, 0.3, 0], [0, 1, 0])
    assert c.i.shape == (2 * SIDES,) and c.faces.shape == (2 * SIDES,) and (c.faces >= 0).all()
    pts = c.points(t.positions)
    np.testing.assert_allclose(pts[:, 1], 0.3, atol=1e-7)
    radius = np.hypot(pts[:, 0], pts[:, 2])
    assert (radius <= R + 1e-7).all() and (radius >= R * np.cos(np.pi / SIDES) - 1e-7).all()
    turn = np.diff(np.unwrap(np.arctan2(pts[:, 2], pts[:, 0])))
    assert (np.sign(turn) == np.sign(turn[0])).all()             # one way round, once
    assert abs(turn.sum()) == pytest.approx(2 * np.pi * (2 * SIDES - 1) / (2 * SIDES), rel=0.02)
    # (i, j, t) reproduce the points: t is the fraction of the edge from i
    p = t.positions.astype(np.float64)
    np.testing.assert_allclose((1 - c.t)[:, None] * p[c.i] + c.t[:, None] * p[c.j], pts)


def test_tube_girth_is_2_pi_r():
    t = cylinder_chain(radius=R, lengths=(0.5, 0.5), rings_per_bone=8, sides=SIDES)
    pts = _tube_loop(t, [0, 0.3, 0], [0, 1, 0]).points(t.positions)
    for mode in ("hull", "polygon"):
        g = loop_girth(pts[None], girth=mode)[0]
        assert abs(g / (2 * np.pi * R) - 1) < 0.005
        assert g == pytest.approx(POLYGON, rel=1e-6)


def test_tilted_tube_and_tilted_plane():
    """A tube rotated by an odd angle about an odd axis, sliced across its axis, keeps 2 pi r;
    a plane tilted 23.9 degrees from the cross-section cuts the ellipse of semi-axes r and
    r / cos 23.9 degrees (Ramanujan's perimeter)."""
    t = cylinder_chain(radius=R, lengths=(0.5, 0.5), rings_per_bone=8, sides=SIDES)
    rot = _rotation([0.3, 0.5, 0.8], 37.7)
    moved = _transformed(t, rot=rot, shift=(0.4, -1.3, 2.2))
    axis = rot @ [0.0, 1.0, 0.0]
    origin = rot @ [0.0, 0.62, 0.0] + [0.4, -1.3, 2.2]
    pts = _tube_loop(moved, origin, axis).points(moved.positions)
    assert abs(loop_girth(pts[None])[0] / (2 * np.pi * R) - 1) < 0.005
    tilt = np.radians(23.9)
    normal = rot @ [np.sin(tilt), np.cos(tilt), 0.0]
    pts = _tube_loop(moved, origin, normal).points(moved.positions)
    a, b = R / np.cos(tilt), R
    h = ((a - b) / (a + b)) ** 2
    ellipse = np.pi * (a + b) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h)))
    assert abs(loop_girth(pts[None])[0] / ellipse - 1) < 0.005


def test_tube_girth_follows_the_skinned_body():
    """Proxies found once on the bind pose measure the posed tube (the 'bend' clip turns the
    upper bone 90 degrees): the slice plane moves with the body."""
    from crowd.motion.skinning import pose_template

    t = cylinder_chain(radius=R, lengths=(0.5, 0.5), rings_per_bone=8, sides=SIDES)
    c = _tube_loop(t, [0, 0.8, 0], [0, 1, 0])            # in the upper bone, rigidly moved
    posed = pose_template(t, "bend", np.array([0.0, 0.7, 1.3, 1.9])).positions  # (4, V, 3)
    pts = np.stack([c.points(p) for p in posed])
    np.testing.assert_allclose(loop_girth(pts), POLYGON, rtol=1e-6)
    assert not np.allclose(pts[-1], pts[0], atol=0.05)   # it did move


# --- the 21 landmarks -----------------------------------------------------------------------------

def test_landmark_table():
    assert len(LANDMARKS) == 21 and KEYS == tuple(lm.key for lm in LANDMARKS)
    assert [lm.paper_id for lm in LANDMARKS] == list(range(1, 22))
    assert {lm.kind for lm in LANDMARKS} == {"G", "OG", "L"}
    assert KEYS[:8] == ("ankle_girth", "calf_girth", "knee_girth", "thigh_girth", "wrist_girth",
                        "upper_arm_girth", "hip_girth", "waist_girth")
    header = (_need(ANSUR) / "ANSUR II FEMALE Public.csv").read_text().splitlines()[0].lower()
    columns = set(header.split(","))
    for lm in LANDMARKS:
        assert set(lm.ansur2_variables()) <= columns, lm.key
        assert lm.definition


@pytest.fixture(scope="module")
def makehuman_female():
    return _analysed(MAKEHUMAN / "makehuman_female.glb")


def test_measure_shapes_and_errors(makehuman_female):
    t, m = makehuman_female
    j = _joints(t)
    assert m.keys == KEYS and m.values.shape == (21,)
    one = m.measure(t.positions, j.astype(np.float32))
    assert one.shape == (21,) and one.dtype == np.float64
    many = m.measure(np.stack([t.positions] * 3), j.astype(np.float32))
    assert many.shape == (3, 21)
    np.testing.assert_allclose(many, np.tile(m.values, (3, 1)), rtol=1e-5)  # float32 input
    np.testing.assert_allclose(m.measure(t.positions.astype(np.float64), j), m.values,
                               rtol=1e-12)
    rows = m.proxy_rows(t.positions, j.astype(np.float32))
    assert rows.shape == (1, m.rows, 3)
    np.testing.assert_allclose(m.measure_proxies(rows)[0], one)
    assert set(m.as_dict(one)) == set(KEYS)
    with pytest.raises(MeasureError, match="makehuman_female.*expected"):
        m.measure(t.positions[:-1], j)
    with pytest.raises(MeasureError, match="joints are .* bind-pose joints"):
        m.measure(t.positions, j[:-1])
    with pytest.raises(MeasureError, match="girth must be"):
        m.measure(t.positions, j, girth="tape")


def test_measurer_refuses_indices_out_of_range():
    """Measuring gathers without numpy's bounds checks, so a Measurer checks its indices once,
    when it is made."""
    _, m = _analysed(SCENES / "mannequin_female.glb")
    bad = m.edge_ij.copy()
    bad[3, 1] = m.vertices.shape[0]
    with pytest.raises(MeasureError, match=r"mannequin_female.glb: edge_ij must index \[0, "):
        dataclasses.replace(m, edge_ij=bad)
    girth = next(k for k, prog in enumerate(m.programs) if isinstance(prog, Girth))
    programs = list(m.programs)
    programs[girth] = dataclasses.replace(m.programs[girth], ring=len(m.rings))
    with pytest.raises(MeasureError, match="program rings must index"):
        dataclasses.replace(m, programs=tuple(programs))
    ring = m.rings[m.programs[girth].ring]
    rings = list(m.rings)
    rings[m.programs[girth].ring] = dataclasses.replace(ring, points=ring.points + 10 ** 7)
    with pytest.raises(MeasureError, match="program points must index"):
        dataclasses.replace(m, rings=tuple(rings))
    with pytest.raises(MeasureError, match="joints must index"):
        dataclasses.replace(m, joints=m.joints + m.num_joints)


def test_threaded_chunks_measure_as_one(monkeypatch):
    """Bodies measured in chunks on several threads, each chunk writing its bodies' hull hints
    back, give what one thread measuring them all in one chunk gives, hulls included."""
    t, m = _analysed(SCENES / "mannequin_female.glb")
    rng = np.random.default_rng(3)
    p = m.proxy_rows(t.positions, _joints(t))[0][None] * rng.uniform(0.8, 1.2, (300, 1, 3))
    p = (p + rng.normal(0.0, 0.002, p.shape)).astype(np.float32)   # hulls change: 2 mm noise
    hulls = m.hull_hints(300)
    monkeypatch.setattr(measure, "_cores", lambda: 2)            # two chunks of 150 bodies
    threaded = m.measure_proxies(p, hulls=hulls)
    monkeypatch.setattr(measure, "_cores", lambda: 1)
    monkeypatch.setattr(measure, "CHUNK_POINTS", 10 ** 9)
    alone = m.hull_hints(300)
    np.testing.assert_array_equal(threaded, m.measure_proxies(p, hulls=alone))
    # Both hold each body's hulls: which of a slice's repeated points (a slot whose edge the
    # plane missed copies its neighbour's) is flagged depends on how bodies were grouped.
    for h in (hulls, alone):
        _assert_hints_hold_hulls(m, p[:8], {k: v[:8] for k, v in h.items()})
    start = m.hull_hints(300)
    assert any((h != start[k]).any() for k, h in hulls.items())  # hints were updated


def test_mixed_shapes_measure_as_their_positions(makehuman_female, monkeypatch):
    """measure_combinations, each chunk one product of weights and shapes, measures what
    measure_proxies measures on the positions those make, hull hints included."""
    t, m = makehuman_female
    rng = np.random.default_rng(4)
    base = m.proxy_rows(t.positions.astype(np.float64), _joints(t))[0]
    shapes = np.concatenate([rng.normal(0.0, 0.002, (3, *base.shape)), base[None]])  # (C, U, 3)
    weights = np.concatenate([rng.normal(0.0, 1.0, (300, 3)), np.ones((300, 1))], axis=1)
    positions = np.einsum("nc,cud->nud", weights, shapes)
    point_major = np.ascontiguousarray(shapes.transpose(2, 1, 0))
    monkeypatch.setattr(measure, "MIN_CHUNK_BODIES", 64)
    monkeypatch.setattr(measure, "CHUNK_POINTS", 100 * m.rows)
    hulls, mixed_hulls = m.hull_hints(300), m.hull_hints(300)
    mixed = m.measure_combinations(weights, point_major, hulls=mixed_hulls)
    plain = m.measure_proxies(positions, hulls=hulls)
    # A band's slice is cut from the ring nearest its plane; where two rings are as near
    # within rounding, either may be taken, and on these rough bodies (each vertex moved on
    # its own) their cuts differ a little: 0.16 mm seen.
    bands = np.array([isinstance(p, Band) for p in m.programs])
    np.testing.assert_allclose(mixed[:, ~bands], plain[:, ~bands], rtol=1e-12)
    np.testing.assert_allclose(mixed[:, bands], plain[:, bands], rtol=0, atol=0.5)
    # Both hold each body's hulls (a point on a hull edge may be flagged or not).
    _assert_hints_hold_hulls(m, positions[:12], {k: h[:12] for k, h in mixed_hulls.items()})
    single = m.measure_combinations(weights[:5], point_major.astype(np.float32))
    # float32 carries ~0.2 um at a body's size, which a length between two heights keeps
    np.testing.assert_allclose(single, m.measure_proxies(positions[:5]), rtol=2e-6, atol=1e-3)
    with pytest.raises(MeasureError, match=r"weights \(300, 3\) and shapes .* do not combine"):
        m.measure_combinations(weights[:, :3], point_major)
    with pytest.raises(MeasureError, match="girth must be"):
        m.measure_combinations(weights, point_major, girth="tape")


def test_shared_and_lone_hull_hints_measure_alike(makehuman_female):
    """Per-body hints that groups of bodies share are checked once per group, the rest body by
    body: with a group of 30 on the template's hulls, a group of 20 on hulls of other bodies
    (wrong for them) and 7 bodies each on its own earlier hull, every girth is what it is
    without hints, and every hint is left holding its body's hull."""
    t, m = makehuman_female
    bodies = _jittered_proxies(t, m, 57, seed=8)
    plain = m.measure_proxies(bodies)
    own = m.hull_hints(57)
    m.measure_proxies(bodies * 1.001, hulls=own)                 # each body's earlier hulls
    other = m.hull_hints(1)
    m.measure_proxies(bodies[-1:] * [1.1, 0.9, 1.0], hulls=other)  # a differently shaped body
    start = m.hull_hints(1)
    hulls = {k: np.concatenate([np.repeat(start[k], 30, axis=0),
                                np.repeat(other[k], 20, axis=0), own[k][50:]])
             for k in own}
    np.testing.assert_allclose(m.measure_proxies(bodies, hulls=hulls), plain, rtol=1e-14)
    _assert_hints_hold_hulls(m, bodies, hulls)
    assert any((other[k] != start[k]).any() for k in other)


def test_float32_girths_of_noisy_bodies_match_float64():
    """Jittered bodies (2 mm, so that slice points come close together and chords get short)
    measured in float32, with the template's hulls and then with each body's own, agree with
    float64 within 5 um: a hint passes only where each corner or point it lets through moves
    the perimeter by at most half the tolerance (1.4 um here). A bound on cross products let
    hull vertices just outside short chords through (0.15 mm of girth lost). The girths whose
    slice a rule places are cut from the band ring nearest the rule's plane, which rounding
    can make the next one: they are compared on bodies scaled without jitter, where the two
    rings cut the same slice."""
    t, m = _analysed(SCENES / "mannequin_female.glb")
    rng = np.random.default_rng(11)
    scaled = m.proxy_rows(t.positions, _joints(t))[0][None] * rng.uniform(0.85, 1.15,
                                                                         (400, 1, 3))
    rings = [k for k, p in enumerate(m.programs) if isinstance(p, Girth)]
    bands = [k for k, p in enumerate(m.programs) if isinstance(p, Band)]
    for p, keys in (((scaled + rng.normal(0.0, 0.002, scaled.shape)).astype(np.float32),
                     rings), (scaled.astype(np.float32), bands)):
        exact = m.measure_proxies(p.astype(np.float64))[:, keys]
        np.testing.assert_allclose(m.measure_proxies(p)[:, keys], exact, rtol=0, atol=5e-3)
        hulls = m.hull_hints(400)
        m.measure_proxies(p * np.float32(1.001), hulls=hulls)
        np.testing.assert_allclose(m.measure_proxies(p, hulls=hulls)[:, keys], exact, rtol=0,
                                   atol=5e-3)


def test_only_proxy_vertices_matter(makehuman_female):
    t, m = makehuman_female
    p = t.positions.astype(np.float64).copy()
    others = np.setdiff1d(np.arange(t.num_vertices), m.vertices)
    p[others] += np.random.default_rng(0).normal(0, 0.05, (others.size, 3))
    j = _joints(t).copy()
    unread = np.setdiff1d(np.arange(t.num_joints), m.joints)
    j[unread] += 0.05
    np.testing.assert_array_equal(m.measure(p, j), m.values)


def test_polygon_perimeter_is_never_below_the_tape(makehuman_female):
    t, m = makehuman_female
    tape = m.measure(t.positions.astype(np.float64), _joints(t))
    poly = m.measure(t.positions.astype(np.float64), _joints(t), girth="polygon")
    girth = np.array([lm.kind == "G" for lm in LANDMARKS])
    assert (poly[girth] >= tape[girth] - 1e-9).all()
    np.testing.assert_array_equal(poly[~girth], tape[~girth])


def test_similar_bodies_measure_alike(makehuman_female):
    """Scaled by 1.1: 1.1 x; turned about +Y by an odd angle and moved: the same. Both with
    the template's proxies, and by analysing the transformed template afresh."""
    t, m = makehuman_female
    p, j = t.positions.astype(np.float64), _joints(t)
    rot = _rotation([0, 1, 0], 71.3)
    np.testing.assert_allclose(m.measure(1.1 * p, 1.1 * j), 1.1 * m.values, rtol=1e-9)
    shift = [3.0, 0.2, -7.0]
    np.testing.assert_allclose(m.measure(p @ rot.T + shift, j @ rot.T + shift), m.values,
                               rtol=1e-9)
    scaled = analyse(_transformed(t, scale=1.1))
    np.testing.assert_allclose(scaled.values, 1.1 * m.values, rtol=0.002)
    turned = analyse(_transformed(t, rot=rot, shift=(3.0, 0.2, -7.0)))
    np.testing.assert_allclose(turned.values, m.values, rtol=0.002)


def test_deformed_bodies_measure_by_interpolation(makehuman_female):
    """Per-body anisotropic scaling, skeleton and skin alike: heights follow the vertical
    factor and a horizontal girth the horizontal one (to 1e-3: the body's up, head over feet,
    leans 0.45 degrees forward, and a stretch changes that lean a little)."""
    t, m = makehuman_female
    p, j = t.positions.astype(np.float64), _joints(t)
    k = np.array([[1.0, 1.0, 1.0], [1.2, 1.0, 1.2], [1.0, 1.3, 1.0]])
    out = m.measure(p[None] * k[:, None], j[None] * k[:, None])
    d = dict(zip(KEYS, (out / m.values).T, strict=True))
    for key in ("body_height", "inside_leg", "waist_height"):
        np.testing.assert_allclose(d[key], [1.0, 1.0, 1.3], rtol=1e-3)
    np.testing.assert_allclose(d["waist_girth"], [1.0, 1.2, 1.0], rtol=1e-3)


def test_girths_of_noisy_bodies_match_scipy(makehuman_female):
    """Bodies jittered vertex by vertex (2 mm), where the template's hull vertices are often
    not the body's: every girth equals scipy's hull of the same interpolated points, projected
    on the loop's own Newell plane."""
    t, m = makehuman_female
    rng = np.random.default_rng(5)
    bodies = t.positions[None].astype(np.float64) + rng.normal(0, 0.002, (6, t.num_vertices, 3))
    got = m.measure(bodies, _joints(t))
    slices = [m.slices(p, _joints(t)) for p in bodies]
    for k, lm in enumerate(m.landmarks):
        if lm.kind != "G":
            continue
        for b in range(len(bodies)):
            pts = slices[b][lm.key]
            c = pts.mean(axis=0)
            n = np.cross(pts - c, np.roll(pts, -1, axis=0) - c).sum(axis=0)
            n /= np.linalg.norm(n)
            u = np.cross(n, np.eye(3)[int(np.argmin(np.abs(n)))])
            u /= np.linalg.norm(u)
            flat = np.stack([(pts - c) @ u, (pts - c) @ np.cross(n, u)], axis=1)
            assert got[b, k] == pytest.approx(1000 * _scipy_perimeter(flat), abs=1e-6), lm.key


# --- against an independent slicer ---------------------------------------------------------------

def _trimesh_girth(t: Template, origin: np.ndarray, normal: np.ndarray) -> float:
    """trimesh's section of the whole mesh; the piece enclosing origin, taped (convex hull)."""
    trimesh = pytest.importorskip("trimesh")
    from trimesh.intersections import mesh_plane

    mesh = trimesh.Trimesh(t.positions.astype(np.float64), t.triangles, process=True)
    seg = mesh_plane(mesh, normal, origin)                          # (S, 2, 3)
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    v = np.cross(normal, u)
    flat = np.stack([(seg - origin) @ u, (seg - origin) @ v], -1)   # (S, 2, 2)
    key = np.round(flat.reshape(-1, 2) / 1e-9).astype(np.int64)
    _, node = np.unique(key, axis=0, return_inverse=True)
    node = node.reshape(-1, 2)
    parent = list(range(int(node.max()) + 1))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    for a, b in node:
        parent[find(int(a))] = find(int(b))
    comp = np.array([find(int(a)) for a in node[:, 0]])
    best = None
    for c in np.unique(comp):
        s = flat[comp == c]                                         # its segments
        y0, y1 = s[:, 0, 1], s[:, 1, 1]
        cross = (y0 > 0) != (y1 > 0)                                # straddle the +u ray?
        x_at = s[:, 0, 0] + (s[:, 1, 0] - s[:, 0, 0]) * y0 / np.where(cross, y0 - y1, 1.0)
        if np.count_nonzero(cross & (x_at > 0)) % 2:                # encloses the origin
            per = _scipy_perimeter(s.reshape(-1, 2))
            best = per if best is None else max(best, per)
    assert best is not None
    return best


def test_mannequin_girths_match_trimesh():
    """Our slices against trimesh's of the mesh in the posture it is measured in."""
    t, m = _analysed(SCENES / "mannequin_female.glb")
    slices = m.slices(t.positions.astype(np.float64), _joints(t))
    rig = find_rig(t)
    posed = canonical_posture(t, rig).apply(t.positions, rig.positions)[0]
    t = dataclasses.replace(t, positions=posed)
    for k, lm in enumerate(m.landmarks):
        if lm.kind != "G":
            continue
        pts = slices[lm.key]
        c = pts.mean(axis=0)
        n = np.cross(pts - c, np.roll(pts, -1, axis=0) - c).sum(axis=0)
        n /= np.linalg.norm(n)
        theirs = 1000.0 * _trimesh_girth(t, c, n)
        assert abs(m.values[k] - theirs) < 1.0, (lm.key, m.values[k], theirs)


# --- bodies ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("sex", ["female", "male"])
def test_a_and_t_pose_bindings_measure_alike(sex):
    """The same body bound in A-pose and in T-pose: every measurement within 1 %.

    The shipped T-pose mannequin is the A-pose mesh posed by skinning, so where skinning moved
    the surface itself the two bodies would differ, whatever measures them. The mannequin's
    torso below the shoulders follows the spine alone, so measuring the T-pose vertices with
    the A-pose template's own proxies gives the A-pose values too (within 1 %), except the
    upper arm's length and the back width: their shoulder anchors are rings of skin round the
    joints (and the upper arm's acromion is skin on the shoulder), and the skin there does
    move when the arm rises.
    """
    ta, a = _analysed(SCENES / f"mannequin_{sex}.glb")
    tt, t = _analysed(SCENES / f"mannequin_{sex}_tpose.glb")
    rel = t.values / a.values - 1
    bad = [(k, f"{100 * r:+.2f}%") for k, r in zip(KEYS, rel, strict=True) if abs(r) >= 0.01]
    assert not bad, bad
    same = a.measure(tt.positions.astype(np.float64), _joints(tt)) / a.values - 1
    moved = [(k, f"{100 * r:+.2f}%") for k, r in zip(KEYS, same, strict=True)
             if abs(r) >= 0.01 and k not in ("upper_arm_length", "back_width")]
    assert not moved, f"mannequin_{sex}_tpose's surface is not the A-pose body's: {moved}"


# --- any humanoid rig -----------------------------------------------------------------------

@pytest.mark.parametrize("change", list(SERIES))
@pytest.mark.parametrize("sex", ["female", "male"])
def test_a_changed_rig_measures_as_the_original(sex, change):
    """The MakeHuman bodies with their rigs changed as users' rigs differ (tests/rig_changes.py:
    limb bones split in series sharing their weights, named as MPFB names them or not named at
    all; a neck of three joints; the pelvis joint 6 cm behind the body; Blender bone-roll
    frames; all at once, turned and moved): all 21 measurements within 0.5% of the original
    rig's."""
    base, m0 = _analysed(MAKEHUMAN / f"makehuman_{sex}.glb")
    changed = SERIES[change](base)
    m = analyse(changed)
    rel = m.values / m0.values - 1
    bad = [(k, f"{100 * r:+.3f}%") for k, r in zip(KEYS, rel, strict=True) if abs(r) >= 0.005]
    assert not bad, bad


@pytest.mark.parametrize("sex", ["female", "male"])
def test_a_body_bound_in_t_pose_measures_as_in_a_pose(sex):
    """The MakeHuman body re-bound in T-pose by our own skinning (the arms raised from 47-49
    degrees to level): every measurement within 1% of the A-pose binding's. Both are measured
    in the canonical posture; measured as bound, the male's chest breadth read 9% broader."""
    base, m0 = _analysed(MAKEHUMAN / f"makehuman_{sex}.glb")
    tee = t_pose(base)
    rig = find_rig(tee)
    bone = rig.positions[rig.roles["forearm_l"]] - rig.positions[rig.roles["upper_arm_l"]]
    assert abs(bone[1]) < 1e-6 * np.linalg.norm(bone)             # level (the body is Y-up)
    rel = analyse(tee, rig).values / m0.values - 1
    bad = [(k, f"{100 * r:+.2f}%") for k, r in zip(KEYS, rel, strict=True) if abs(r) >= 0.01]
    assert not bad, bad


def test_the_canonical_posture_lowers_the_arms_to_its_angle():
    """Posture.apply turns each upper arm to ARM_DEG under the horizontal about the body's
    front, moves nothing its arms do not carry, and the measurer re-poses its proxy rows
    exactly as the whole mesh is re-posed (the two implementations of one formula)."""
    t, m = _analysed(SCENES / "mannequin_male_tpose.glb")
    rig = find_rig(t)
    pose = canonical_posture(t, rig)
    p, j = pose.apply(t.positions, rig.positions)
    for s in "lr":
        bone = j[rig.roles[f"forearm_{s}"]] - j[rig.roles[f"upper_arm_{s}"]]
        under = np.degrees(np.arcsin(-(bone @ rig.up) / np.linalg.norm(bone)))
        assert under == pytest.approx(posture.ARM_DEG, abs=0.05)  # the measurer's frame
    still = pose.weight.sum(axis=0) == 0
    np.testing.assert_array_equal(p[still], t.positions[still].astype(np.float64))
    assert np.abs(p - t.positions).max() > 0.3                       # hands came down 30+ cm
    rows = m.proxy_rows(t.positions.astype(np.float64), rig.positions)
    xs = np.ascontiguousarray(rows.transpose(2, 1, 0))
    posed = m._posed(xs)[:, :, 0].T
    np.testing.assert_allclose(posed[:m.vertices.size], p[m.vertices], atol=1e-12)
    np.testing.assert_allclose(posed[m.vertices.size:], j[m.joints], atol=1e-12)


def _ansur_ranges(sex: str) -> dict[str, tuple[float, float]]:
    survey = ansur2_survey(sex, _need(ANSUR))
    return {k: (float(v.min()), float(v.max()))
            for k, v in survey_keys(survey, weight=False).items()}


# Where a MakeHuman body lies outside the ANSUR II range of its sex, and why it is still an
# adult's measurement: the key is allowed this fraction beyond the range, no more.
MAKEHUMAN_OUTSIDE = {
    # The default female's wrist is slighter than any of the 1,986 ANSUR II women's (122 mm
    # against a minimum of 124 mm); it is the body's, the girth at the wrist joint is a minimum.
    ("female", "wrist_girth"): 0.03,
}


@pytest.mark.parametrize("sex", ["female", "male"])
def test_makehuman_bodies_are_plausible_adults(sex):
    _, m = _analysed(MAKEHUMAN / f"makehuman_{sex}.glb")
    ranges = _ansur_ranges(sex)
    for key, (lo, hi) in ranges.items():
        slack = MAKEHUMAN_OUTSIDE.get((sex, key), 0.0)
        v = m.values[KEYS.index(key)]
        assert lo * (1 - slack) <= v <= hi * (1 + slack), (key, v, lo, hi)
    assert np.isfinite(m.values).all() and (m.values > 0).all()


@pytest.mark.parametrize("path", [SCENES / "mannequin_female.glb", SCENES / "mannequin_male.glb",
                                  MAKEHUMAN / "makehuman_female.glb",
                                  MAKEHUMAN / "makehuman_male.glb", KHRONOS / "CesiumMan.glb"])
def test_acromions_are_placed_from_the_shoulder_joints(path):
    """ANSUR's upper arm length starts at the acromion, on top of the shoulder, and its
    biacromial breadth (our back width) spans the two: each 2.1% of stature above and 1.8%
    outside its shoulder joint, whatever the skin does there."""
    t, m = _analysed(path)
    rig = find_rig(t)
    joint = {r: rig.positions[rig.joint(r)] for r in ("upper_arm_l", "upper_arm_r", "forearm_r")}
    v = dict(zip(KEYS, m.values, strict=True))
    stature = v["body_height"]
    bone = 1000 * np.linalg.norm(joint["forearm_r"] - joint["upper_arm_r"])
    across = 1000 * np.linalg.norm(joint["upper_arm_l"] - joint["upper_arm_r"])
    assert v["upper_arm_length"] == pytest.approx(bone + ACROMION_ABOVE_SHOULDER * stature,
                                                  abs=0.5)
    assert v["back_width"] == pytest.approx(across + 2 * ACROMION_OUTSIDE_SHOULDER * stature,
                                            abs=0.5)


@pytest.mark.parametrize("name", ["CesiumMan.glb", "RiggedFigure.glb"])
def test_khronos_figures_measure(name):
    t, m = _analysed(KHRONOS / name)
    assert np.isfinite(m.values).all() and (m.values > 0).all()
    height = m.values[KEYS.index("body_height")]
    assert 1000 < height < 2000                       # both are about 1.5 m tall
    assert m.values[KEYS.index("inside_leg")] < m.values[KEYS.index("waist_height")] < height


def test_landmark_errors_name_template_and_landmark(makehuman_female):
    """Without the right shin's triangles there is no ankle to tape."""
    t, _ = makehuman_female
    knee_y, ankle_y = 0.446, 0.068                                # the rig's calf_r / foot_r
    p = t.positions
    shin = ((p[:, 0] < 0) & (p[:, 1] > ankle_y + 0.02) & (p[:, 1] < knee_y - 0.02))
    keep = ~shin[t.triangles.astype(np.int64)].any(axis=1)
    broken = dataclasses.replace(t, triangles=t.triangles[keep], name="shinless")
    with pytest.raises(LandmarkError, match="shinless: ankle_girth: no closed slice loop"):
        analyse(broken)


# --- the command line --------------------------------------------------------------------------

def test_cli_measure(capsys):
    path = _need(MAKEHUMAN / "makehuman_female.glb")
    assert main(["measure", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["units"] == "mm" and doc["template"] == str(path)
    assert list(doc["measurements"]) == list(KEYS)
    assert doc["landmarks"]["waist_girth"]["ansur2"] == "waistcircumference"
    _, m = _analysed(path)
    np.testing.assert_allclose(list(doc["measurements"].values()), m.values, atol=0.051)
    assert main(["measure", str(path)]) == 0
    table = capsys.readouterr().out
    assert "waist_girth" in table and "waistcircumference" in table and "mm" in table
    assert main(["measure", str(path.with_name("nothing.glb"))]) == 2


def test_cli_measure_into_a_closed_pipe():
    """`crowd measure ... | head` with the reader gone before anything is written: a quiet
    exit, no traceback (the pipe's read end is closed before the command starts, so its
    first write fails whatever the timing)."""
    path = _need(SCENES / "mannequin_female.glb")
    read, write = os.pipe()
    os.close(read)
    try:
        res = subprocess.run([sys.executable, "-m", "crowd.app.cli", "measure", str(path)],
                             stdout=write, stderr=subprocess.PIPE, text=True, timeout=300)
    finally:
        os.close(write)
    assert res.returncode == 0 and res.stderr == "", res.stderr


def test_a_template_far_outside_the_survey_is_warned_about(capsys):
    """CesiumMan's scye depth (neck joint to the top spine joint) is 64 mm, under half the
    smallest of Table 2's women: `crowd measure` says so, naming the key and the survey's
    range. The shipped mannequins, built to the survey's means, get no warning."""
    path = _need(KHRONOS / "CesiumMan.glb")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")   # its weights are renormalised
        assert main(["measure", str(path), "--json"]) == 0
    out, err = capsys.readouterr()
    doc = json.loads(out)
    assert any(w.startswith("scye_length") and "142-235 mm" in w for w in doc["warnings"])
    assert "warning: scye_length" in err
    assert main(["measure", str(SCENES / "mannequin_male.glb"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["warnings"] == []


def test_an_empty_segment_is_named_before_anything_is_sliced():
    """A body whose right hand is pulled back up the forearm (every vertex past the wrist
    joint's cut moved before it): the analysis stops at the empty segment, naming it and the
    joint it is cut at, before any slice."""
    t, _ = _analysed(SCENES / "mannequin_female.glb")
    rig = find_rig(t)
    wrist, elbow = (rig.positions[rig.roles[r]] for r in ("hand_r", "forearm_r"))
    axis = (wrist - elbow) / np.linalg.norm(wrist - elbow)
    p = t.positions.astype(np.float64).copy()
    right = (p - rig.positions[rig.roles["pelvis"]]) @ rig.left < 0
    past = right & ((p - wrist) @ axis > -0.01) & (np.linalg.norm(p - wrist, axis=1) < 0.3)
    p[past] = wrist - 0.02 * axis
    broken = dataclasses.replace(t, positions=p.astype(np.float32), name="handless")
    hand = t.node_names[t.skin_joints[rig.roles["hand_r"]]]
    with pytest.raises(LandmarkError, match=rf"handless: segment hand_r: no vertex falls in "
                                            rf"it \(cut at joint '{hand}'\)"):
        analyse(broken)
