"""Measuring bodies by rules that place each slice anew, vectorised over N bodies (§3.5.1).

Entry points: `Measurer.measure(positions (N, V, 3), joints (N, J, 3))` -> (N, 21) mm, each
body re-posed into the canonical posture (`crowd.analysis.posture`) and measured by the rules
`crowd.analysis.landmarks` placed on its template, on its own joints and surface;
`measure_proxies` and `measure_combinations` on the measurer's proxy rows, as the fit uses
them; `slices` (one body's slice points); `loop_girth`. How a body's slices are cut anew and
why it measures what a fresh analysis of its own mesh would: `docs/analysis.md`.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from ..errors import CrowdError
from .catalogue import Landmark
from .hull import hull_perimeter_xy, next_row, plane_coordinates, row_sum
from .posture import FRAME_ROLES, SIDES, arm_angle, body_axes, turn

MM_PER_M = 1000.0  # templates are in metres (glTF), measurements in millimetres (ANSUR)
GIRTH_MODES = ("hull", "polygon")
# Bodies are measured in chunks of about this many (body, proxy point) pairs, bounding the
# temporaries to a few hundred MB.
CHUNK_POINTS = 2_000_000
# Chunks go to one thread per core: numpy lets go of the GIL inside each array operation, and
# a chunk's operations are large enough that the threads spend most of their time there. A
# chunk is never split below this many bodies (smaller ones are overhead-bound).
MIN_CHUNK_BODIES = 128
# Rows x bodies per block where a chunk is gathered in blocks (3 coordinates x 128 KB:
# well inside the 2 MB L2 with its inputs).
BLOCK_ELEMENTS = 32_768


def _cores() -> int:
    """Cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class MeasureError(CrowdError, ValueError):
    """Positions that cannot be measured with a template's proxies (wrong shape or size)."""



def loop_girth(loops: np.ndarray, hint: np.ndarray | None = None, girth: str = "hull"
               ) -> np.ndarray:
    """Girth of closed slice loops in their own planes (Newell's), what `Measurer` reports.

    loops : (B, K, 3) float, each row an ordered closed loop (a slice's points on one body).
    hint : optional (K,) bool hull vertices of the template's loop (`convex_hull_perimeter`).
    girth : 'hull' (a tape: convex hull perimeter) or 'polygon' (the loop's own perimeter).
    Returns (B,) perimeters, in the units of `loops`, float32 for float32 input else float64.
    """
    p = np.asarray(loops)
    if p.ndim != 3 or p.shape[2] != 3 or p.shape[1] < 3:
        raise ValueError(f"loops must be (B, K, 3) with K >= 3, got {p.shape}")
    dtype = np.float32 if p.dtype == np.float32 else np.float64
    return _loop_girth(np.ascontiguousarray(np.transpose(p, (2, 1, 0)), dtype=dtype), hint,
                       girth)


def _loop_girth(q: np.ndarray, hint: np.ndarray | None, girth: str) -> np.ndarray:
    """`loop_girth` on coordinate- and point-major loops (3, K, B)."""
    x, y = plane_coordinates(q)
    if girth == "hull":
        return hull_perimeter_xy(x, y, hint)[0]
    if girth != "polygon":
        raise MeasureError(f"girth must be one of {GIRTH_MODES}, got {girth!r}")
    dx, dy = next_row(x) - x, next_row(y) - y
    return row_sum(np.sqrt(dx * dx + dy * dy))


def _point_major(x: np.ndarray, dtype) -> np.ndarray:
    """(n, U, 3) -> (3, U, n) contiguous in dtype, copied in blocks of vertices: a plain
    transposing copy strides through the whole input for every output row (2x slower)."""
    n, u, _ = x.shape
    out = np.zeros((3, u, n), dtype=dtype)
    step = max(8, BLOCK_ELEMENTS // n)
    for lo in range(0, u, step):
        out[:, lo:lo + step] = x[:, lo:lo + step].transpose(2, 1, 0)
    return out


# --- the landmarks' measuring programs ---------------------------------------------------

@dataclass(frozen=True)
class Level:
    """A height along the body's up axis, metres: 'max' | 'min' | 'mean' of proxy points'
    heights (`points`), 'joint' a joint's (`joint`, its row in `Measurer.joints`), or 'sum',
    sum_k weights[k] parts[k] of other levels (a fraction of the way between two, say)."""

    reduce: str
    points: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    joint: int = -1
    parts: tuple = ()
    weights: tuple = ()


@dataclass(frozen=True)
class Ring:
    """A closed slice loop of the template: points (K,) int64 proxy points in loop order
    (counter-clockwise about the plane normal), hint (K,) bool its hull vertices, third (K,)
    int64 proxy points whose edges are the third edge of each triangle the loop crosses (from
    point k to k + 1): the strip of triangles in which a body's rule cuts it anew; angle (K,)
    each point's angle round the slice's axis, the same for every ring of a band (where a
    band's neighbouring rings lend their edges)."""

    points: np.ndarray
    hint: np.ndarray
    third: np.ndarray
    angle: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class Plane:
    """Where a ring is cut on each body: through the affine combination `at` of joints
    ((row, weight), ...), or through the ring's own centroid where `at` is empty; normal to
    the sum of the unit directions of the joint pairs `normal` ((a, b): from a to b), or to the
    body's up where it is empty."""

    at: tuple = ()
    normal: tuple = ()


@dataclass(frozen=True)
class Girth:
    """The tape girth of one ring (`Measurer.rings`) that the deformation carries with it (a
    slice at a joint, at a bone's midpoint or at an extremum of its limb's profile), cut on
    each body by the plane its rule places there (`plane`)."""

    ring: int
    plane: Plane


@dataclass(frozen=True)
class Band:
    """A slice whose place a rule sets anew on every body: the girth ('girth') or the
    left-right extent ('breadth') of the slice at the rule's target, cut from the template's
    slices `rings` (R,) ring ids, in order of position: the two rings round the target (beyond
    the band, its two end rings) are each cut by the target's plane and their values
    interpolated linearly in position.

    at : the rule: a level, or (with `along`) a fixed fraction of the bone. along : None for
        horizontal slices, whose position is their mean height and whose target is the
        level; or (a, b) joint rows for slices perpendicular to the bone a -> b, whose
        position is the fraction of the way from a to b at their centroid and whose target
        is the fraction at which the bone reaches the level (or the fraction itself).
    home : the ring at the template's own target (the slice the template is measured on).
    """

    rings: np.ndarray
    at: Level | float
    along: tuple[int, int] | None
    measure: str
    home: int


@dataclass(frozen=True)
class Curve:
    """An open slice curve, points (K,) int64 in order, measured between heights: the length
    of its stretches whose height lies between `bottom` and `top` (None: unbounded), of the
    whole curve ('whole'), of the part before its lowest point ('to_lowest') or after it
    ('from_lowest'). home : the points of it that the template's own heights keep."""

    points: np.ndarray
    part: str = "whole"
    bottom: Level | None = None
    top: Level | None = None
    home: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))


@dataclass(frozen=True)
class Height:
    """Vertical distance `top` - `bottom` along the body's up axis."""

    top: Level
    bottom: Level


@dataclass(frozen=True)
class Distance:
    """Straight distance between two joints (rows a, b of `Measurer.joints`)."""

    a: int
    b: int


@dataclass(frozen=True)
class Sum:
    """The weighted sum of programs' lengths (`parts`: Height, Distance, ...), one weight per
    part: a joint-to-joint length plus a fraction of stature, where a bony landmark sits at
    a fixed offset from a joint."""

    parts: tuple
    weights: tuple


Program = Girth | Band | Curve | Height | Distance | Sum
# A band's rings this many away lend their edges where a body's plane leaves a ring's strip.
NEIGHBOURS = (1, -1, 2, -2, 3, -3, 4, -4)
# Slots per ring whose template points place it when a body's ring is looked for.
PLACE_POINTS = 8
# A cut tries every spare edge left at once for at most this many (slot, edge) pairs.
SPARE_SLOTS = 8192
# hull_hints' key of the ring a band's kept hull belongs to, less the band's program index.
BAND_RING = -1000
# Joints every body's frame is taken from: up from the feet to the head, left across the hips
# and the shoulders (as `crowd.analysis.rig` finds the template's).
FRAME_JOINTS = ("head", "foot_l", "foot_r", "thigh_l", "thigh_r", "upper_arm_l", "upper_arm_r")


def _level_points(lv: Level | float | None) -> list[np.ndarray]:
    if not isinstance(lv, Level):
        return []
    return [lv.points] + [p for part in lv.parts for p in _level_points(part)]


def _level_joints(lv: Level | float | None) -> list[int]:
    if not isinstance(lv, Level):
        return []
    return [lv.joint] * (lv.reduce == "joint") + [j for part in lv.parts
                                                  for j in _level_joints(part)]


def _program_points(prog: Program, rings: tuple[Ring, ...]) -> list[np.ndarray]:
    """The proxy points a program reads."""
    if isinstance(prog, Girth):
        return [rings[prog.ring].points, rings[prog.ring].third]
    if isinstance(prog, Band):
        return ([p for r in prog.rings for p in (rings[r].points, rings[r].third)]
                + _level_points(prog.at))
    if isinstance(prog, Curve):
        return [prog.points] + _level_points(prog.bottom) + _level_points(prog.top)
    if isinstance(prog, Height):
        return _level_points(prog.top) + _level_points(prog.bottom)
    if isinstance(prog, Sum):
        return [p for part in prog.parts for p in _program_points(part, rings)]
    return []


def _program_joints(prog: Program) -> list[int]:
    if isinstance(prog, Girth):
        return [j for j, _ in prog.plane.at] + [j for pair in prog.plane.normal for j in pair]
    if isinstance(prog, Band):
        return _level_joints(prog.at) + list(prog.along or ())
    if isinstance(prog, Curve):
        return _level_joints(prog.bottom) + _level_joints(prog.top)
    if isinstance(prog, Height):
        return _level_joints(prog.top) + _level_joints(prog.bottom)
    if isinstance(prog, Distance):
        return [prog.a, prog.b]
    if isinstance(prog, Sum):
        return [j for part in prog.parts for j in _program_joints(part)]
    return []


def _nearest_angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each angle of a (K,), the index of the nearest angle of b (M,), round the circle."""
    order = np.argsort(b)
    s = b[order]
    ext = np.concatenate([s[-1:] - 2 * np.pi, s, s[:1] + 2 * np.pi])
    idx = np.concatenate([order[-1:], order, order[:1]])
    at = np.clip(np.searchsorted(ext, a), 1, ext.size - 1)
    before = np.abs(a - ext[at - 1]) <= np.abs(ext[at] - a)
    return idx[np.where(before, at - 1, at)]


class _Body:
    """One chunk of n bodies, coordinate- and point-major: its rows xs (3, U + A, n), proxy
    points pts (3, P, n), joints (3, A, n), the body axes up and left (3, n), heights of the
    points (P, n) and of the joints (A, n) along up, and the levels and ring values found so
    far."""

    def __init__(self, m: Measurer, xs: np.ndarray):
        u = m.vertices.shape[0]
        # The vertex rows are read where they lie among the joint rows (a copy of them alone
        # costs as much as a third of the measuring programs).
        self.xs = np.ascontiguousarray(xs)
        self.flat = self.xs.reshape(3, -1)
        self.pts = m._points(self.xs)
        self.joints = xs[:, u:]
        j = {name: self.joints[:, k] for k, name in enumerate(m.joint_names)}
        up, self.left, _ = body_axes(j)
        self.up = up
        self.height = np.einsum("dpn,dn->pn", self.pts, up)
        self.joint_height = np.einsum("dan,dn->an", self.joints, up)
        self.levels: dict[int, np.ndarray] = {}
        self.values: dict[tuple[int, str], np.ndarray] = {}
        self.slices: dict[int, np.ndarray] = {}     # program -> its slice points (3, K, n)

    def gather(self, rows: np.ndarray, bodies: np.ndarray | None = None) -> np.ndarray:
        """Vertex rows[..., m] of body bodies[m] (rows (K, n): body m's row k; by default
        body m is column m): (3, ...) positions. One flat take per call: a two-array fancy
        index into (3, U, n) is 3x slower."""
        n = self.xs.shape[2]
        at = np.arange(rows.shape[-1]) if bodies is None else bodies
        return np.take(self.flat, (rows * n + at).ravel(), axis=1, mode="clip").reshape(
            3, *rows.shape)


@dataclass
class Measurer:
    """The landmarks of one template as proxies; measures any number of deformed copies.

    Built once per template by `crowd.analysis.landmarks.analyse`. Arrays index the template's
    vertices only through `vertices` and its joints only through `joints`; everything else indexes
    into those or into the proxy points. A body is given as its positions and its joints (the
    skeleton it is bound to); every rule that places a slice is evaluated on it anew.

    template : the template's name, for messages.
    num_vertices : V of the template; num_joints : J, its skin joints.
    landmarks : the 21 Landmark records, in `keys` order (Table 1 order).
    programs : one measuring program per landmark.
    vertices : (U,) int64 template vertices the proxies read (sorted).
    joints : (A,) int64 skin joints the programs read; joint_names : their rig roles (A,),
        FRAME_JOINTS among them.
    edge_ij : (E, 2) int64 the two ends of each edge point, as rows into `vertices`.
    edge_r : (E,) float64 fraction along the edge from its first end: proxy point p is
        (1 - r) v_i + r v_j of its edge (i, j).
    rings : the slice loops that Girth and Band programs measure.
    values : (21,) float64 the template's own measurements, mm.
    posture : the canonical posture bodies are measured in (`crowd.analysis.posture`): per side
        (SIDES order) the rows its upper arm moves (K,) and their weights (K,). Every body's
        rows are re-posed into it, by a turn found from its own joints, before anything is
        measured. Empty: measured as bound.
    """

    template: str
    num_vertices: int
    num_joints: int
    landmarks: tuple[Landmark, ...]
    programs: tuple[Program, ...]
    vertices: np.ndarray
    joints: np.ndarray
    joint_names: tuple[str, ...]
    edge_ij: np.ndarray
    edge_r: np.ndarray
    rings: tuple[Ring, ...]
    values: np.ndarray = field(default_factory=lambda: np.zeros(0))
    posture: tuple = ()
    _tables: dict = field(default_factory=dict, repr=False, compare=False)
    _direct: np.ndarray = field(init=False, repr=False, compare=False)
    _slot: np.ndarray = field(init=False, repr=False, compare=False)
    _index: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # Measuring takes with mode="clip" (numpy's bounds check per index halves a gather's
        # speed), so every index is checked here, once.
        u, e = self.vertices.shape[0], self.edge_r.shape[0]
        rings = [r for prog in self.programs if isinstance(prog, Girth | Band)
                 for r in ([prog.ring] if isinstance(prog, Girth) else
                           [*prog.rings, prog.home])]
        if rings and (min(rings) < 0 or max(rings) >= len(self.rings)):
            raise MeasureError(f"{self.template}: program rings must index [0, "
                               f"{len(self.rings)}), got [{min(rings)}, {max(rings)}]")
        points = [p for prog in self.programs for p in _program_points(prog, self.rings)]
        points += [r.points for r in self.rings]
        joints = [j for prog in self.programs for j in _program_joints(prog)]
        for rows, w in self.posture:
            if rows.size and (rows.min() < 0 or rows.max() >= self.rows) \
                    or w.shape != rows.shape:
                raise MeasureError(f"{self.template}: posture rows must index [0, "
                                   f"{self.rows}), with one weight each")
        if self.posture and (len(self.posture) != len(SIDES) or not set(FRAME_ROLES)
                             <= set(self.joint_names)):
            raise MeasureError(f"{self.template}: a posture needs one entry per side and the "
                               f"joints {', '.join(FRAME_ROLES)}")
        for name, idx, size in (("edge_ij", self.edge_ij, u),
                                ("program points", np.concatenate(points or [np.zeros(0, int)]),
                                 e),
                                ("program joints", np.array(joints, dtype=np.int64),
                                 self.joints.shape[0]),
                                ("joints", self.joints, self.num_joints)):
            if idx.size and (idx.min() < 0 or idx.max() >= size):
                raise MeasureError(f"{self.template}: {name} must index [0, {size}), got "
                                   f"[{idx.min()}, {idx.max()}]")
        direct = [p for prog in self.programs if not isinstance(prog, Girth | Band)
                  for p in _program_points(prog, self.rings)]
        direct += [p for prog in self.programs if isinstance(prog, Band)
                   for p in _level_points(prog.at)]
        direct += [self.rings[prog.ring].points for prog in self.programs
                   if isinstance(prog, Girth)]
        self._direct = np.unique(np.concatenate(direct or [np.zeros(0, np.int64)]))
        self._slot = np.full(e, -1, dtype=np.int64)
        self._slot[self._direct] = np.arange(self._direct.size)
        self._index = {id(prog): k for k, prog in enumerate(self.programs)}
        missing = [r for r in FRAME_JOINTS if r not in self.joint_names]
        if missing or len(self.joint_names) != self.joints.shape[0]:
            raise MeasureError(f"{self.template}: joint_names must name every row of joints "
                               f"and the frame joints {', '.join(FRAME_JOINTS)}; missing "
                               f"{', '.join(missing) or 'none'}")

    @property
    def keys(self) -> tuple[str, ...]:
        return tuple(lm.key for lm in self.landmarks)

    @property
    def rows(self) -> int:
        """Rows of a body's proxy input: the U proxy vertices, then the A joints."""
        return self.vertices.shape[0] + self.joints.shape[0]

    def joint(self, role: str) -> int:
        """Row of a rig role in `joints`."""
        return self.joint_names.index(role)

    def as_dict(self, values: np.ndarray) -> dict[str, float]:
        """(21,) values (one body) -> {key: mm}."""
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if v.shape[0] != len(self.landmarks):
            raise MeasureError(f"{self.template}: {v.shape[0]} values for "
                               f"{len(self.landmarks)} landmarks")
        return {k: float(x) for k, x in zip(self.keys, v, strict=True)}

    def home_points(self, key: str) -> np.ndarray:
        """(K,) proxy point ids of what the template itself is measured on for `key`: its
        ring (a Band's home ring) or the stretch of its curve within the curve's heights."""
        prog = self.programs[self.keys.index(key)]
        if isinstance(prog, Girth):
            return self.rings[prog.ring].points
        if isinstance(prog, Band):
            return self.rings[prog.home].points
        if isinstance(prog, Curve):
            return prog.home
        raise MeasureError(f"{self.template}: {key} is not measured on the surface")

    def proxy_rows(self, positions: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """Positions (N, V, 3) and skin-joint positions (N, J, 3) (or one body's (V, 3) and
        (J, 3)) -> the (N, U + A, 3) rows `measure_proxies` takes."""
        p, j = np.asarray(positions), np.asarray(joints)
        if p.ndim == 2:
            p = p[None]
        if j.ndim == 2:
            j = j[None]
        if p.ndim != 3 or p.shape[1:] != (self.num_vertices, 3):
            raise MeasureError(f"{self.template}: positions are {p.shape}, expected "
                               f"(N, {self.num_vertices}, 3) or ({self.num_vertices}, 3)")
        if j.shape[1:] != (self.num_joints, 3) or j.shape[0] not in (1, p.shape[0]):
            raise MeasureError(f"{self.template}: joints are {np.asarray(joints).shape}, "
                               f"expected ({p.shape[0]}, {self.num_joints}, 3) or "
                               f"({self.num_joints}, 3): the bodies' bind-pose joints")
        j = np.broadcast_to(j, (p.shape[0], *j.shape[1:]))
        dtype = np.result_type(p.dtype, j.dtype)
        return np.concatenate([p[:, self.vertices], j[:, self.joints]], axis=1).astype(
            dtype, copy=False)

    def measure(self, positions: np.ndarray, joints: np.ndarray, girth: str = "hull"
                ) -> np.ndarray:
        """Measure bodies that are deformed copies of the template (same vertex order).

        positions : (N, V, 3) or (V, 3) float32/float64, metres, in the template's vertex order.
        joints : (N, J, 3) or (J, 3) the bodies' bind-pose skin-joint positions (one skeleton
            may serve all N).
        girth : 'hull' (what a tape measures) or 'polygon' (the slice's plain perimeter, eq. 6).
        Returns (N, 21) float64 millimetres in `keys` order ((21,) for one (V, 3) body).
        Computed in the input's precision (float32: about 1e-7 relative).
        """
        one = np.asarray(positions).ndim == 2
        out = self.measure_proxies(self.proxy_rows(positions, joints), girth=girth)
        return out[0] if one else out

    def slices(self, positions: np.ndarray, joints: np.ndarray) -> dict[str, np.ndarray]:
        """One body's slices as measured: {key: (K, 3) points} for every girth and breadth,
        cut where the body's own rules place them (a point may repeat: a slot whose edges
        the plane missed copies its neighbour's). positions (V, 3), joints (J, 3)."""
        rows = self.proxy_rows(positions, joints)
        b = _Body(self, self._posed(np.ascontiguousarray(np.transpose(rows, (2, 1, 0)))))
        for prog in self.programs:
            self._run(prog, b, "hull", {})
        return {self.keys[k]: p[:, :, 0].T for k, p in b.slices.items()}

    def hull_hints(self, n: int) -> dict[int, np.ndarray]:
        """Per-body hull hints for `measure_proxies`: {ring id: (n, K) bool}, the template
        hull of every Girth's ring for each of n bodies (a Band's rings are tried with the
        template's, which a body whose rule moves its slice shares with the others)."""
        out = {}
        for k, p in enumerate(self.programs):
            if isinstance(p, Girth):
                hint = self._strip((p.ring,))["hint"][0]
                out[p.ring] = np.repeat(hint[None], n, axis=0)
            elif isinstance(p, Band) and p.measure == "girth":
                # A band's hint is the hull on the ring a body was last cut on (key
                # BAND_RING - k), of which its hull is kept (key -1 - k).
                tab = self._strip(tuple(int(r) for r in p.rings))
                home = list(p.rings).index(p.home)
                out[-1 - k] = np.repeat(tab["hint"][home][None], n, axis=0)
                out[BAND_RING - k] = np.full(n, home, dtype=np.int64)
        return out

    def measure_proxies(self, proxy_positions: np.ndarray, girth: str = "hull",
                        hulls: dict[int, np.ndarray] | None = None) -> np.ndarray:
        """`measure` on the proxy rows alone: (N, U + A, 3), positions of `vertices` then of
        `joints` (`proxy_rows`) -> (N, 21) mm. What a fitting loop deforms and measures
        instead of whole bodies.

        hulls : optional per-body hints (`hull_hints`), each body's slice hulls from an
            earlier measurement of a similar body (a fit's previous step), tried instead of
            the template's; updated with this measurement's. Only the time depends on them.
        """
        x = np.asarray(proxy_positions)
        if x.ndim != 3 or x.shape[1:] != (self.rows, 3):
            raise MeasureError(f"{self.template}: proxy positions are {x.shape}, expected "
                               f"(N, {self.rows}, 3) (proxy_rows)")
        dtype = np.float32 if x.dtype == np.float32 else np.float64
        return self._measure_chunks(x.shape[0], lambda lo, hi: _point_major(x[lo:hi], dtype),
                                    girth, hulls)

    def measure_combinations(self, weights: np.ndarray, shapes: np.ndarray,
                             girth: str = "hull", hulls: dict[int, np.ndarray] | None = None
                             ) -> np.ndarray:
        """`measure_proxies` on proxies that mix fixed shapes: body n's proxy rows are
        sum_c weights[n, c] shapes[:, :, c] (a deformation linear in its coefficients, the
        template's positions one of the shapes).

        weights : (N, C) float; shapes : (3, U + A, C) float, coordinate- and point-major, the
            layout measuring works in. Each chunk of bodies is then one matrix product, with
            nothing to transpose (building (N, U, 3) and transposing it cost 3.5x more).
        Computed in the precision of `shapes`; the rest as `measure_proxies`.
        """
        w = np.asarray(weights)
        s = np.asarray(shapes)
        if s.ndim != 3 or s.shape[:2] != (3, self.rows) or w.ndim != 2 \
                or w.shape[1] != s.shape[2]:
            raise MeasureError(f"{self.template}: weights {w.shape} and shapes {s.shape} do "
                               f"not combine: expected (N, C) and (3, {self.rows}, C)")
        dtype = np.float32 if s.dtype == np.float32 else np.float64
        flat = np.ascontiguousarray(s.reshape(-1, s.shape[2]), dtype=dtype)
        w = w.astype(dtype, copy=False)
        return self._measure_chunks(
            w.shape[0], lambda lo, hi: (flat @ w[lo:hi].T).reshape(3, s.shape[1], -1),
            girth, hulls)

    def _measure_chunks(self, n: int, chunk_of, girth: str,
                        hulls: dict[int, np.ndarray] | None) -> np.ndarray:
        """(n, 21) mm for n bodies whose point-major proxy rows chunk_of(lo, hi) gives (3,
        U + A, hi - lo), measured chunk by chunk on a thread per core."""
        if girth not in GIRTH_MODES:
            raise MeasureError(f"girth must be one of {GIRTH_MODES}, got {girth!r}")
        out = np.zeros((n, len(self.programs)))
        if hulls is not None:
            want = {k: h.shape[1:] for k, h in self.hull_hints(0).items()}
            for k, h in hulls.items():
                if k not in want or h.shape != (n, *want[k]):
                    raise MeasureError(f"{self.template}: hull hint {k} must be "
                                       f"{(n, *want.get(k, ()))} as hull_hints gives it")
        # A body's points in a chunk: its rows, the points levels and curves read, and the
        # two ends of the strip edges of the one ring each slice is cut from.
        width = self.rows + self._direct.size + sum(
            3 * self._strip(tuple(int(r) for r in p.rings) if isinstance(p, Band)
                            else (p.ring,))["ea"].shape[1]
            for p in self.programs if isinstance(p, Girth | Band))
        step = max(1, CHUNK_POINTS // width)
        workers = _cores()
        # Enough chunks for every core, where the bodies allow it.
        step = min(step, max(MIN_CHUNK_BODIES, -(-n // workers)))

        def chunk(lo: int) -> None:
            # Each chunk writes its own rows of `out` and of the hints, nothing shared.
            hi = min(lo + step, n)
            out[lo:hi] = self._measure_chunk(
                self._posed(chunk_of(lo, hi)), girth,
                {} if hulls is None else {k: h[lo:hi] for k, h in hulls.items()})

        starts = range(0, n, step)
        if workers > 1 and len(starts) > 1:
            with ThreadPoolExecutor(min(workers, len(starts))) as pool:
                for _ in pool.map(chunk, starts):  # re-raises a chunk's error
                    pass
        else:
            for lo in starts:
                chunk(lo)
        return out

    # -- evaluation on one chunk, coordinate- and point-major (3, ..., n) --------------------

    def _posed(self, xs: np.ndarray) -> np.ndarray:
        """(3, U + A, n) bind-pose rows, a chunk's own -> re-posed in place into the canonical
        posture (`crowd.analysis.posture`), each body by the turn its own joints give."""
        if not self.posture:
            return xs
        u = self.vertices.shape[0]
        at = {r: xs[:, u + self.joint(r)].copy() for r in FRAME_ROLES}      # (3, n)
        up, left, front = body_axes(at)
        for side, (rows, w) in zip(SIDES, self.posture, strict=True):
            angle = arm_angle(up, left, at[f"upper_arm_{side}"], at[f"forearm_{side}"])
            xs[:, rows] = turn(np.take(xs, rows, axis=1), at[f"upper_arm_{side}"][:, None],
                               w.astype(xs.dtype)[:, None], front[:, None], angle[None])
        return xs

    def _points(self, xs: np.ndarray) -> np.ndarray:
        """(3, U, n) proxy vertices -> (3, D, n) the proxy points levels and curves read
        (`_slot` maps a point to its row; rings are cut from their edges' ends instead)."""
        e_count, n = self._direct.size, xs.shape[2]
        pts = np.zeros((3, e_count, n), dtype=xs.dtype)
        r = self.edge_r[self._direct].astype(xs.dtype)[:, None]
        i, j = self.edge_ij[self._direct, 0], self.edge_ij[self._direct, 1]
        # In blocks of edges whose ends stay in cache between gathering and interpolating:
        # whole, the ends are 20 MB of memory traffic for 542 bodies (blocks: 2x faster).
        step = max(8, BLOCK_ELEMENTS // n)
        for lo in range(0, e_count, step):
            hi = min(lo + step, e_count)
            a = np.take(xs, i[lo:hi], axis=1, mode="clip")
            e = pts[:, lo:hi]
            np.subtract(np.take(xs, j[lo:hi], axis=1, mode="clip"), a, out=e)
            e *= r[lo:hi]
            e += a
        return pts

    @staticmethod
    def _rows(a: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """a[..., ids, :]: a view when ids are consecutive (a slice loop's points are), else a
        copy."""
        if ids.size and ids[-1] - ids[0] == ids.size - 1 and (ids[1:] - ids[:-1] == 1).all():
            return a[..., ids[0]:ids[-1] + 1, :]
        return np.take(a, ids, axis=-2, mode="clip")

    def _measure_chunk(self, xs: np.ndarray, girth: str, hulls: dict[int, np.ndarray]
                       ) -> np.ndarray:
        body = _Body(self, xs)
        out = np.zeros((xs.shape[2], len(self.programs)))
        for k, prog in enumerate(self.programs):
            out[:, k] = self._run(prog, body, girth, hulls)
        return out * MM_PER_M

    def _level(self, lv: Level, b: _Body) -> np.ndarray:
        key = id(lv)
        if key not in b.levels:
            if lv.reduce == "joint":
                v = b.joint_height[lv.joint]
            elif lv.reduce == "sum":
                v = sum(w * self._level(p, b) for w, p in zip(lv.weights, lv.parts,
                                                              strict=True))
            else:
                h = self._rows(b.height, self._slot[lv.points])
                v = (row_sum(h) / h.shape[0] if lv.reduce == "mean"
                     else {"max": h.max, "min": h.min}[lv.reduce](axis=0))
            b.levels[key] = v
        return b.levels[key]

    def _plane(self, plane: Plane, ring: Ring, b: _Body) -> tuple[np.ndarray, np.ndarray]:
        """A Girth's plane on every body: origin and unit normal (3, n)."""
        if plane.at:
            origin = sum(w * b.joints[:, j] for j, w in plane.at)
        else:
            origin = (row_sum(np.swapaxes(self._rows(b.pts, self._slot[ring.points]), 0, 1))
                      / ring.points.size)
        if plane.normal:
            normal = 0.0
            for a, c in plane.normal:
                d = b.joints[:, c] - b.joints[:, a]
                normal = normal + d / np.sqrt((d * d).sum(axis=0))
        else:
            normal = b.up
        return origin, normal / np.sqrt((normal * normal).sum(axis=0))

    def _strip(self, rings: tuple[int, ...]) -> dict[str, np.ndarray]:
        """Rings as padded tables (R, K) (padded with copies of each ring's first point): the
        ends (rows into `vertices`) of each cut edge e_k and of the third edge t_k of the
        triangle from point k to k + 1, the template's fractions on the cut edges, the
        template hulls, each slot's previous slot in its own ring, and a few slots evenly
        round each ring, whose template points place it."""
        if rings not in self._tables:
            k = max(self.rings[r].points.size for r in rings)
            cut = np.zeros((len(rings), k), dtype=np.int64)
            third = np.zeros((len(rings), k), dtype=np.int64)
            hint = np.zeros((len(rings), k), dtype=bool)
            prev = np.zeros((len(rings), k), dtype=np.int64)
            place = np.zeros((len(rings), PLACE_POINTS), dtype=np.int64)
            for i, r in enumerate(rings):
                ring = self.rings[r]
                n = ring.points.size
                cut[i], third[i] = ring.points[0], ring.third[0]
                cut[i, :n], third[i, :n] = ring.points, ring.third
                hint[i, :n] = ring.hint
                prev[i, :n] = np.roll(np.arange(n), 1)
                place[i] = cut[i, np.linspace(0, n, PLACE_POINTS, endpoint=False).astype(int)]
            ends, tends, pends = self.edge_ij[cut], self.edge_ij[third], self.edge_ij[place]
            pt = np.take_along_axis(tends, prev[..., None], axis=1)
            # The edges a slot falls back on, in order: the third edges beside it, then ...
            tab = {"ea": ends[..., 0], "ec": ends[..., 1], "r": self.edge_r[cut],
                   "hint": hint, "pa": pends[..., 0], "pc": pends[..., 1],
                   "pr": self.edge_r[place],
                   "spare": [(pt[..., 0], pt[..., 1]), (tends[..., 0], tends[..., 1])]}
            # ... each slot's nearest cut edge, by angle, in the rings NEIGHBOURS away.
            for d in NEIGHBOURS:
                near = np.zeros((len(rings), k), dtype=np.int64)
                for i, r in enumerate(rings):
                    a, o = self.rings[r], self.rings[rings[min(max(i + d, 0), len(rings) - 1)]]
                    near[i] = a.points[0]
                    near[i, :a.points.size] = o.points[_nearest_angle(a.angle, o.angle)]
                e = self.edge_ij[near]
                tab["spare"].append((e[..., 0], e[..., 1]))
            self._tables[rings] = tab
        return self._tables[rings]

    def _cut_some(self, tab: dict[str, np.ndarray], rows: np.ndarray, bodies: np.ndarray,
                  b: _Body, origin: np.ndarray, normal: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
        """`_cut` of the bodies `bodies` (m,) alone: rows, origin and normal are theirs."""
        return self._cut(tab, rows, b, origin, normal, bodies)

    def _cut(self, tab: dict[str, np.ndarray], rows: np.ndarray, b: _Body, origin: np.ndarray,
             normal: np.ndarray, bodies: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """Ring rows[n] of `tab` cut anew on each body n by its plane (origin, normal (3, n)):
        (3, K, n) points and (K, n) hint. Slot k holds the plane's crossing of e_k or, where
        the plane has moved past one of its ends, of the third edge t_(k-1) or t_k beside it
        (a plane crosses two of a triangle's three edges), or, where the deformation tilted
        the slice out of its strip, of the edge at the same angle on a neighbouring ring;
        with none of them crossed, a copy of the crossing last met before it round the ring
        (which the hull ignores)."""
        off = (origin * normal).sum(axis=0)
        at = np.arange(rows.size) if bodies is None else bodies             # body of column m
        pa = b.gather(tab["ea"][rows].T, at)                                # (3, K, n)
        pc = b.gather(tab["ec"][rows].T, at)
        da = np.einsum("dkn,dn->kn", pa, normal) - off
        step = da - (np.einsum("dkn,dn->kn", pc, normal) - off)
        same = np.abs(step) <= np.finfo(step.dtype).tiny
        # An edge the plane runs along keeps the template's point.
        t = np.where(same, tab["r"][rows].T.astype(step.dtype), da / np.where(same, 1.0, step))
        p = pa + np.clip(t, 0.0, 1.0) * (pc - pa)
        k, n = np.nonzero((t < 0.0) | (t > 1.0))                            # slots missed
        flat = p.reshape(3, -1)
        spares = tab["spare"]
        level = 0
        while k.size and level < len(spares):
            # Spare edges are tried one level at a time while many slots are missed, and
            # all the levels left at once when few are (each try costs a dozen array calls).
            few = k.size * (len(spares) - level) <= max(4 * rows.size, SPARE_SLOTS)
            group = spares[level:] if few else spares[level:level + 1]
            level += len(group)
            ends = [b.gather(np.stack([e[rows[n], k] for e in side]), at[n])
                    for side in zip(*group, strict=True)]                   # (3, G, M)
            da = np.einsum("dgm,dm->gm", ends[0], normal[:, n]) - off[n]
            step = da - (np.einsum("dgm,dm->gm", ends[1], normal[:, n]) - off[n])
            t = da / np.where(step == 0.0, 1.0, step)
            hit = (t >= 0.0) & (t <= 1.0) & (step != 0.0)                  # (G, M)
            first = np.argmax(hit, axis=0)
            got = np.nonzero(hit.any(axis=0))[0]
            g = first[got]
            qa, qc = ends[0][:, g, got], ends[1][:, g, got]
            flat[:, k[got] * rows.size + n[got]] = qa + t[g, got] * (qc - qa)
            keep = np.ones(k.size, dtype=bool)
            keep[got] = False
            k, n = k[keep], n[keep]
        if k.size:
            cols = np.unique(n)
            missing = np.zeros((p.shape[1], cols.size), dtype=bool)
            missing[k, np.searchsorted(cols, n)] = True
            slot = np.arange(missing.shape[0])[:, None]
            last = np.maximum.accumulate(np.where(~missing, slot, -1), axis=0)
            last = np.where(last < 0, last[-1:], last)
            take = np.where(last < 0, slot, last)
            p[:, :, cols] = np.take_along_axis(p[:, :, cols], np.broadcast_to(
                take[None], (3, *take.shape)), axis=1)
        return p, np.ascontiguousarray(tab["hint"][rows].T)

    def _value(self, p: np.ndarray, hint: np.ndarray, b: _Body, girth: str, what: str,
               hull: np.ndarray | None = None, cols: np.ndarray | None = None
               ) -> np.ndarray:
        """The girth or breadth (n,) of slice points p (3, K, n) of the bodies `cols` (all
        when None); hint (K, n) bool, or per-body hulls `hull` (n, K) to try and update."""
        if what == "breadth":
            s = np.einsum("dkn,dn->kn", p, b.left if cols is None else b.left[:, cols])
            return s.max(axis=0) - s.min(axis=0)
        if girth != "hull":
            return _loop_girth(p, hint[:, 0], girth)
        x, y = plane_coordinates(p)
        if hull is None:
            return hull_perimeter_xy(x, y, hint)[0]
        v, on_hull = hull_perimeter_xy(x, y, np.ascontiguousarray(hull.T))
        hull[...] = on_hull.T
        return v

    def _girth(self, prog: Girth, b: _Body, girth: str, hulls: dict[int, np.ndarray]
               ) -> np.ndarray:
        ring = self.rings[prog.ring]
        tab = self._strip((prog.ring,))
        p, hint = self._cut(tab, np.zeros(b.xs.shape[2], dtype=np.int64), b,
                            *self._plane(prog.plane, ring, b))
        b.slices[self._index[id(prog)]] = p
        return self._value(p, hint, b, girth, "girth", hulls.get(prog.ring))

    def _band(self, prog: Band, b: _Body, girth: str, hulls: dict[int, np.ndarray],
              k: int) -> np.ndarray:
        tab = self._strip(tuple(int(r) for r in prog.rings))
        n = b.xs.shape[2]
        # Each body is cut on the ring nearest its target, whose strip its plane crosses; a
        # ring's place on it is that of the centroid of PLACE_POINTS of its template points
        # (height, or fraction of the bone: both affine in position).
        place, far = (np.take(b.xs, tab[e].ravel(), axis=1, mode="clip").reshape(
            3, *tab[e].shape, n) for e in ("pa", "pc"))
        far -= place
        far *= tab["pr"].astype(place.dtype)[..., None]
        place = (place + far).mean(axis=2)                                  # (3, R, n)
        if prog.along is None:
            target = self._level(prog.at, b)
            pos = np.einsum("drn,dn->rn", place, b.up)
            plane = (b.up * target, b.up)
        else:
            ja, jb = (b.joints[:, j] for j in prog.along)
            bone = jb - ja
            length2 = (bone * bone).sum(axis=0)
            # The fraction of the bone at each place: (x - a) . bone / |bone|^2.
            pos = np.einsum("drn,dn->rn", place - ja[:, None], bone) / length2
            if isinstance(prog.at, Level):
                level = self._level(prog.at, b)
                ha, hb = (b.joint_height[j] for j in prog.along)
                target = (ha - level) / (ha - hb)
            else:
                target = np.full(n, float(prog.at))
            plane = (ja + target * bone, bone / np.sqrt(length2))
        near = np.argmin(np.abs(pos - target), axis=0)                      # (n,)
        last = pos.shape[0] - 1
        key = (id(prog.at), tuple(int(x) for x in prog.rings))
        if key not in b.values:   # the chest's girth and width share their cut
            b.values[key] = self._cut(tab, near, b, *plane)
        p, hint = b.values[key]
        b.slices[k] = p
        hull = hulls.get(-1 - k)
        if hull is not None:
            moved = hulls[BAND_RING - k] != near
            hull[moved] = tab["hint"][near[moved]]
            hulls[BAND_RING - k][...] = near
        value = self._value(p, hint, b, girth, prog.measure, hull)
        # A target past either end of the band (a body beyond what the band was built for)
        # is extrapolated from the two end rings, each cut where it lies: its own strip
        # cannot reach that far, and the measurement must still lead a fit back.
        gap = 0.5 * np.abs(pos[1] - pos[0]), 0.5 * np.abs(pos[last] - pos[last - 1])
        beyond = (((near == 0) & (target < pos[0] - gap[0]))
                  | ((near == last) & (target > pos[last] + gap[1])))
        if beyond.any():
            sub = np.nonzero(beyond)[0]
            end = np.where(near[sub] == 0, 0, last)
            side = np.where(end == 0, 1, last - 1)
            ends = []
            for ring in (end, side):
                at = pos[ring, sub]
                if prog.along is None:
                    cut = (b.up[:, sub] * at, b.up[:, sub])
                else:
                    cut = (ja[:, sub] + at * bone[:, sub], plane[1][:, sub])
                q, h = self._cut_some(tab, ring, sub, b, *cut)
                ends.append((at, self._value(q, h, b, girth, prog.measure, cols=sub)))
            (p0, v0), (p1, v1) = ends
            value[sub] = v0 + (target[sub] - p0) * (v1 - v0) / np.where(p1 != p0, p1 - p0, 1.0)
        return value

    def _curve(self, prog: Curve, b: _Body) -> np.ndarray:
        ids = self._slot[prog.points]
        q = self._rows(b.pts, ids)
        d = np.diff(q, axis=1)
        seg = np.sqrt((d * d).sum(axis=0))                               # (K - 1, n)
        h = self._rows(b.height, ids)
        h0, h1 = h[:-1], h[1:]
        lo = -np.inf if prog.bottom is None else self._level(prog.bottom, b)
        hi = np.inf if prog.top is None else self._level(prog.top, b)
        # The share of each straight stretch between the two heights.
        dh = h1 - h0
        flat = np.abs(dh) <= np.finfo(h.dtype).tiny
        safe = np.where(flat, 1.0, dh)
        a, c = (lo - h0) / safe, (hi - h0) / safe
        share = np.clip(np.maximum(a, c), 0.0, 1.0) - np.clip(np.minimum(a, c), 0.0, 1.0)
        share = np.where(flat, ((h0 >= lo) & (h0 <= hi)).astype(h.dtype), share)
        seg = seg * share
        if prog.part != "whole":
            low = np.argmin(h, axis=0)                                   # (n,) lowest point
            before = np.arange(seg.shape[0])[:, None] < low
            seg = np.where(before == (prog.part == "to_lowest"), seg, 0.0)
        return row_sum(seg)

    def _run(self, prog: Program, b: _Body, girth: str, hulls: dict[int, np.ndarray]
             ) -> np.ndarray:
        if isinstance(prog, Girth):
            return self._girth(prog, b, girth, hulls)
        if isinstance(prog, Band):
            return self._band(prog, b, girth, hulls, self._index[id(prog)])
        if isinstance(prog, Curve):
            return self._curve(prog, b)
        if isinstance(prog, Height):
            return self._level(prog.top, b) - self._level(prog.bottom, b)
        if isinstance(prog, Distance):
            d = b.joints[:, prog.a] - b.joints[:, prog.b]
            return np.sqrt((d * d).sum(axis=0))
        if isinstance(prog, Sum):
            return sum(k * self._run(p, b, girth, hulls)
                       for k, p in zip(prog.weights, prog.parts, strict=True))
        raise TypeError(f"unknown measuring program {type(prog).__name__}")
