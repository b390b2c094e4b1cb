"""Scene files: what a crowd is, in TOML.

```toml
[scene]
name = "plaza"
count = 2000                 # people
seed = 7                     # everything random in the scene follows from it

[templates]                  # per sex; paths relative to this file, or a shipped mannequin
female = "mannequin_female.glb"
male = "mannequin_male.glb"

[population]
source = "ansur2"            # ansur2 | table2 | template (everyone the template's size)
female_fraction = 0.5        # 0 = all men, 1 = all women

[layout]
kind = "paths"               # grid | random | paths
spacing = 1.4                # grid: metres between neighbours
area = [-20.0, -15.0, 20.0, 15.0]   # random: x_min, z_min, x_max, z_max
lanes = [[-20.0, 0.0, 20.0, 0.0]]   # paths: x0, z0, x1, z1 per lane; walkers loop along it
lane_width = 3.0             # paths: the lane's width (m), walked in tracks 1.3 m apart
pace = 1.25                  # paths: the walkers' speed over the ground (m/s)

[motion]
clips = ["walk", "idle"]     # each person plays one, chosen with `weights`
weights = [0.8, 0.2]
speed = [0.85, 1.15]         # playback-rate range, uniform (lane walkers keep the pace)
phase = "random"             # "random" (anywhere in the clip) or a number of seconds;
                             # a lane walker's is where it is along the lane

[camera]
eye = [0.0, 9.0, 26.0]
target = [0.0, 1.0, 0.0]
fov = 40.0                   # vertical, degrees
```

`load_scene` checks every field and raises SceneError naming the file and the field.

Lanes (`place_people`): nobody walks through anybody. A lane is walked in tracks TRACK
(1.3 m) apart across it, those on one side of its middle one way and the rest the other, and
on a track walkers keep SLOT (2.6 m) apart at one pace, so no one catches up with anyone.
Lanes along the x or z axis cross without a collision too: tracks lie on multiples of TRACK in
the world, and a track's walkers pass each place at times that fall between those of the
crossing track's walkers (`_slot_phase`). Walkers beyond the lanes' room, and other
crossings, are not so kept apart. People playing a clip that does not walk stand beside the
lanes, watching.
"""

from __future__ import annotations

import bisect
import heapq
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import CrowdError
from ..exchange.gltf_io import MAX_METRES  # a scene's places lie as near as a body's
from ..exchange.io_util import read_text_input

SOURCES = ("ansur2", "table2", "template")
LAYOUTS = ("grid", "random", "paths")
MAX_PEOPLE = 1_000_000
TRACK = 1.3   # m between a lane's tracks (SLOT / 2, for crossings: `_slot_phase`)
# m between walkers on a track; at a crossing two walkers' roots come no closer than
# SLOT / (2 sqrt 2), 0.92 m, where two of the male mannequin's skins stay 21 cm apart (at
# 2 m their hands met)
SLOT = 2.0 * TRACK
STAND_OUT = 1.0     # m outside a lane's edge where people who do not walk stand ...
STAND_APART = 1.2   # ... this far apart along it (+-STAND_JITTER)
STAND_JITTER = 0.15


class SceneError(CrowdError, ValueError):
    """A scene file that cannot be used; names the file and the field."""

    def __init__(self, path: str | Path, field_name: str, message: str):
        self.path = str(path)
        self.field = field_name
        super().__init__(f"{self.path}: {field_name}: {message}")


@dataclass
class Layout:
    kind: str = "grid"
    spacing: float = 1.4
    area: tuple[float, float, float, float] = (-10.0, -10.0, 10.0, 10.0)
    lanes: list[tuple[float, float, float, float]] = field(default_factory=list)
    lane_width: float = 3.0
    pace: float = 1.25


@dataclass
class Motion:
    clips: list[str] = field(default_factory=lambda: ["walk"])
    weights: list[float] = field(default_factory=lambda: [1.0])
    speed: tuple[float, float] = (0.9, 1.1)
    phase: str | float = "random"


@dataclass
class CameraSpec:
    eye: tuple[float, float, float] = (0.0, 8.0, 22.0)
    target: tuple[float, float, float] = (0.0, 1.0, 0.0)
    fov: float = 40.0


@dataclass
class Scene:
    """A validated scene. `templates` maps 'female'/'male' to resolved paths."""

    name: str
    count: int
    seed: int
    templates: dict[str, Path]
    source: str = "ansur2"
    female_fraction: float = 0.5
    layout: Layout = field(default_factory=Layout)
    motion: Motion = field(default_factory=Motion)
    camera: CameraSpec = field(default_factory=CameraSpec)
    path: Path | None = None


class _Fields:
    """Typed access to one TOML table, with errors naming file and dotted field."""

    def __init__(self, path: Path, table: dict, prefix: str):
        self.path, self.table, self.prefix = path, table, prefix
        self.used: set[str] = set()

    def fail(self, key: str, message: str) -> SceneError:
        return SceneError(self.path, f"{self.prefix}.{key}", message)

    def get(self, key: str, default):
        self.used.add(key)
        return self.table.get(key, default)

    def number(self, key: str, default, lo: float, hi: float, integer: bool = False):
        v = self.get(key, default)
        ok = isinstance(v, int) if integer else isinstance(v, int | float)
        if isinstance(v, bool) or not ok:
            raise self.fail(key, f"expected {'an integer' if integer else 'a number'}, "
                                 f"got {v!r}")
        if not lo <= v <= hi:
            raise self.fail(key, f"{v} is outside [{lo}, {hi}]")
        return int(v) if integer else float(v)

    def string(self, key: str, default, choices: tuple[str, ...] | None = None) -> str:
        v = self.get(key, default)
        if not isinstance(v, str):
            raise self.fail(key, f"expected a string, got {v!r}")
        if choices is not None and v not in choices:
            raise self.fail(key, f"{v!r} is not one of {', '.join(choices)}")
        return v

    def vector(self, key: str, default, n: int) -> tuple[float, ...]:
        v = self.get(key, default)
        if (not isinstance(v, list | tuple) or len(v) != n
                or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)):
            raise self.fail(key, f"expected {n} numbers, got {v!r}")
        if not np.all(np.isfinite(v)):
            raise self.fail(key, f"expected finite numbers, got {v!r}")
        if np.abs(np.asarray(v, dtype=np.float64)).max() > MAX_METRES:
            raise self.fail(key, f"expected places within {MAX_METRES:g} m of the origin, got "
                                 f"{v!r}")
        return tuple(float(x) for x in v)

    def finish(self) -> None:
        unknown = sorted(set(self.table) - self.used)
        if unknown:
            raise self.fail(unknown[0], f"unknown field (known: {', '.join(sorted(self.used))})")


def _table(path: Path, doc: dict, name: str, required: bool = False) -> _Fields:
    if name not in doc:
        if required:
            raise SceneError(path, name, "missing table")
        return _Fields(path, {}, name)
    if not isinstance(doc[name], dict):
        raise SceneError(path, name, "expected a table")
    return _Fields(path, doc[name], name)


def _resolve_template(path: Path, f: _Fields, key: str, value: object) -> Path:
    from ..exchange.resources import scenes_dir

    if not isinstance(value, str):
        raise f.fail(key, f"expected a file name, got {value!r}")
    if Path(value).suffix.lower() not in (".glb", ".gltf"):
        raise f.fail(key, f"expected a glTF template (.glb or .gltf), got {value!r}")
    for cand in (path.parent / value, scenes_dir() / value):
        if cand.is_file():
            return cand.resolve()
    raise f.fail(key, f"no such template {value!r} next to the scene or among the shipped "
                      "mannequins")


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file."""
    path = Path(path)
    text = read_text_input(path, lambda why: SceneError(path, "(file)", why))
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(path, "(syntax)", str(exc)) from None
    except RecursionError:
        raise SceneError(path, "(syntax)", "nested too deeply to be a scene file") from None
    known = {"scene", "templates", "population", "layout", "motion", "camera"}
    for key in doc:
        if key not in known:
            raise SceneError(path, key, f"unknown table (known: {', '.join(sorted(known))})")

    s = _table(path, doc, "scene", required=True)
    name = s.string("name", path.stem)
    count = s.number("count", 100, 1, MAX_PEOPLE, integer=True)
    seed = s.number("seed", 0, 0, 2**63 - 1, integer=True)
    s.finish()

    p = _table(path, doc, "population")
    source = p.string("source", "ansur2", SOURCES)
    female_fraction = p.number("female_fraction", 0.5, 0.0, 1.0)
    p.finish()

    t = _table(path, doc, "templates")
    templates = {}
    for sex, default in (("female", "mannequin_female.glb"), ("male", "mannequin_male.glb")):
        needed = female_fraction > 0 if sex == "female" else female_fraction < 1
        value = t.get(sex, default)
        if needed:
            templates[sex] = _resolve_template(path, t, sex, value)
    t.finish()

    lay = _table(path, doc, "layout")
    kind = lay.string("kind", "grid", LAYOUTS)
    spacing = lay.number("spacing", 1.4, 0.3, 100.0)
    area = lay.vector("area", (-10.0, -10.0, 10.0, 10.0), 4)
    if not (area[0] < area[2] and area[1] < area[3]):
        raise lay.fail("area", f"expected x_min < x_max and z_min < z_max, got {list(area)}")
    raw_lanes = lay.get("lanes", [])
    if not isinstance(raw_lanes, list):
        raise lay.fail("lanes", f"expected a list of [x0, z0, x1, z1], got {raw_lanes!r}")
    lanes = []
    for i, lane in enumerate(raw_lanes):
        one = _Fields(path, {"lanes": lane}, "layout").vector("lanes", None, 4)
        if np.hypot(one[2] - one[0], one[3] - one[1]) < 1.0:
            raise lay.fail(f"lanes[{i}]", "a lane must be at least 1 m long")
        lanes.append(one)
    if kind == "paths" and not lanes:
        raise lay.fail("lanes", "layout kind 'paths' needs at least one lane")
    lane_width = lay.number("lane_width", 3.0, 0.0, 100.0)
    pace = lay.number("pace", 1.25, 0.1, 5.0)
    if kind == "paths":
        pair = _overlapping_lanes(lanes, lane_width)
        if pair is not None:
            i, j = pair
            raise lay.fail("lanes", f"lanes[{i}] and lanes[{j}] run side by side and overlap: "
                                    f"their walkers would share tracks (set their centre "
                                    f"lines at least {max(lane_width, TRACK):g} m apart)")
    lay.finish()

    m = _table(path, doc, "motion")
    clips = m.get("clips", ["walk"])
    if not isinstance(clips, list) or not clips or not all(isinstance(c, str) for c in clips):
        raise m.fail("clips", f"expected a non-empty list of clip names, got {clips!r}")
    weights = m.get("weights", [1.0] * len(clips))
    if (not isinstance(weights, list) or len(weights) != len(clips)
            or not all(isinstance(w, int | float) and not isinstance(w, bool)
                       and math.isfinite(w) and w >= 0 for w in weights)
            or not 0 < math.fsum(weights) < math.inf):
        raise m.fail("weights", f"expected {len(clips)} finite non-negative numbers, not all "
                                f"zero, one per clip; got {weights!r}")
    speed = m.vector("speed", (0.9, 1.1), 2)
    if not 0 < speed[0] <= speed[1] <= 10:
        raise m.fail("speed", f"expected 0 < low <= high <= 10, got {list(speed)}")
    phase = m.get("phase", "random")
    if phase != "random" and (isinstance(phase, bool) or not isinstance(phase, int | float)
                              or not math.isfinite(phase)):
        raise m.fail("phase", f"expected \"random\" or a finite number of seconds, got "
                              f"{phase!r}")
    m.finish()

    c = _table(path, doc, "camera")
    eye = c.vector("eye", (0.0, 8.0, 22.0), 3)
    target = c.vector("target", (0.0, 1.0, 0.0), 3)
    if np.allclose(eye, target):
        raise c.fail("eye", "the camera's eye and target coincide")
    fov = c.number("fov", 40.0, 5.0, 150.0)
    c.finish()

    return Scene(name=name, count=count, seed=seed, templates=templates, source=source,
                 female_fraction=female_fraction,
                 layout=Layout(kind, spacing, area, lanes, lane_width, pace),
                 motion=Motion([str(x) for x in clips], [float(w) for w in weights], speed,
                               phase if phase == "random" else float(phase)),
                 camera=CameraSpec(eye, target, fov), path=path)


@dataclass
class Placement:
    """Where each person stands and how it moves.

    position : (N, 3) m on the floor (a lane walker: where its walk along the lane starts);
    heading : (N,) rad about +Y (0 faces +Z);
    lane_length : (N,) m, walkers loop back after this far along their heading (0: never);
    along : (N,) m, how far along its lane a lane walker is at time 0 (0 for anyone else);
    crowded : walkers beyond the lanes' room, put among the others.
    """

    position: np.ndarray
    heading: np.ndarray
    lane_length: np.ndarray
    along: np.ndarray
    crowded: int = 0


@dataclass
class _Lane:
    """A lane in its own terms: along its axis u (the lane's direction, turned to point up
    the world axis it runs nearest, x or z), across it on n (that axis turned a right angle
    in the floor, pointing up the other world axis)."""

    family: int                 # 0: runs nearer x, 1: nearer z
    u: np.ndarray               # (2,) x, z
    n: np.ndarray
    start: float                # u-coordinates of its ends, start < end
    end: float
    middle: float               # n-coordinate of its centre line
    width: float

    @classmethod
    def of(cls, lane: tuple[float, float, float, float], width: float) -> _Lane:
        a, b = np.array(lane[:2], float), np.array(lane[2:], float)
        d = (b - a) / np.linalg.norm(b - a)
        family = 0 if abs(d[0]) >= abs(d[1]) else 1
        u = d if d[family] > 0 else -d
        n = np.array([-u[1], u[0]]) if family == 0 else np.array([u[1], -u[0]])
        ends = sorted((float(u @ a), float(u @ b)))
        return cls(family, u, n, ends[0], ends[1], float(n @ a), width)

    def tracks(self) -> np.ndarray:
        """n-coordinates of its tracks: whole multiples of TRACK inside it, at least half a
        track from its edges (its centre line where none fits)."""
        half = self.width / 2 - TRACK / 2 + 1e-9
        k = np.arange(np.ceil((self.middle - half) / TRACK),
                      np.floor((self.middle + half) / TRACK) + 1)
        return k * TRACK if k.size else np.array([self.middle])

    def length(self) -> float:
        """How far its walkers go before they loop: a whole number of SLOTs (so that the
        slots of a track line up again across the loop), at least one."""
        return SLOT * max(1.0, np.floor((self.end - self.start) / SLOT + 1e-9))


def _slot_phase(family: int, sign: np.ndarray, track: np.ndarray) -> np.ndarray:
    """u-coordinate, modulo SLOT, of the slots of a track at n-coordinate `track` walked in
    direction `sign` (+1: up u) at time 0.

    An x-lane walker on the track at z = c passes x = X at times t with
    sign (X - phase) = v t (mod SLOT); a z-lane walker on the track at x = X passes z = c at
    sign' (c - phase') = v t. With tracks on multiples of TRACK = SLOT / 2, sign X = X and
    sign' c = c (mod SLOT), so phase = -sign c and phase' = sign' (SLOT / 2 - X) make the two
    times differ by half a slot, for every pair of tracks at once: at the crossing point each
    walker is half a slot from the nearest of the other track, and two walkers' centres come
    no closer than SLOT / (2 sqrt 2) while they cross."""
    phase = -sign * track if family == 0 else sign * (SLOT / 2 - track)
    return np.mod(phase, SLOT)


PARALLEL_RAD = 1e-6  # lanes whose directions differ by less are parallel


def _overlapping_lanes(lanes: list[tuple[float, float, float, float]], width: float
                       ) -> tuple[int, int] | None:
    """A pair (i < j) of parallel lanes whose bands overlap (they would share tracks), or
    None. O(n log n): lanes are grouped by direction (a bin of PARALLEL_RAD with the next),
    and within a group swept in order of their starts along u, keeping the lanes still
    running sorted by centre line, where only the nearest on either side can be too near."""
    frames = [_Lane.of(lane, width) for lane in lanes]
    near = max(width, TRACK) - 1e-9
    bins: dict[tuple[int, int], list[int]] = {}
    for k, f in enumerate(frames):
        angle = math.atan2(f.u[1 - f.family], f.u[f.family])
        bins.setdefault((f.family, math.floor(angle / PARALLEL_RAD)), []).append(k)
    found = []
    for (family, b), members in bins.items():
        group = sorted(set(members) | set(bins.get((family, b + 1), ())),
                       key=lambda k: frames[k].start)
        running: list[tuple[float, int]] = []   # (centre line, lane), sorted
        ends: list[tuple[float, float, int]] = []   # heap of (end, centre line, lane)
        for k in group:
            f = frames[k]
            while ends and ends[0][0] <= f.start:
                _, m, j = heapq.heappop(ends)
                del running[bisect.bisect_left(running, (m, j))]
            at = bisect.bisect_left(running, (f.middle, k))
            for m, j in running[max(at - 1, 0):at + 1]:
                if abs(m - f.middle) < near:
                    found.append((min(j, k), max(j, k)))
            running.insert(at, (f.middle, k))
            heapq.heappush(ends, (f.end, f.middle, k))
    return min(found) if found else None


def _lane_slots(lanes: list[_Lane]) -> tuple[np.ndarray, ...]:
    """Every walker's place in the lanes at time 0: (lane, sign, track, u-coordinate) of each
    slot, flat."""
    out = [], [], [], []
    for k, lane in enumerate(lanes):
        tracks = lane.tracks()
        length = lane.length()
        # The first half of the tracks (or the only one) walks up u, the rest down it.
        sign = np.where(np.arange(tracks.size) < (tracks.size + 1) // 2, 1.0, -1.0)
        m = np.arange(int(round(length / SLOT)))
        for c, sg in zip(tracks, sign, strict=True):
            first = _slot_phase(lane.family, np.float64(sg), np.float64(c))
            if sg > 0:
                u = lane.start + np.mod(first - lane.start, SLOT) + m * SLOT
            else:
                u = lane.end - np.mod(lane.end - first, SLOT) - m * SLOT
            for a, v in zip(out, (np.full(m.size, k), np.full(m.size, sg), np.full(m.size, c),
                                  u), strict=True):
                a.append(v)
    return tuple(np.concatenate(a) for a in out)


def _standing_spots(lanes: list[_Lane]) -> tuple[np.ndarray, np.ndarray]:
    """Places beside the lanes, STAND_APART along each edge and STAND_OUT outside it, that no
    lane covers: (M, 2) x, z and (M, 2) the direction to the lane they watch. Other lanes keep
    a margin of STAND_APART more, so where two lanes' edges meet their spots do not."""
    spots, faces, owner = [], [], []
    for k, lane in enumerate(lanes):
        u = np.arange(lane.start, lane.end + 1e-9, STAND_APART)
        for side in (-1.0, 1.0):
            c = lane.middle + side * (lane.width / 2 + STAND_OUT)
            spots.append(u[:, None] * lane.u + c * lane.n)
            faces.append(np.repeat(-side * lane.n[None], u.size, axis=0))
            owner.append(np.full(u.size, k))
    xz, face, owner = np.concatenate(spots), np.concatenate(faces), np.concatenate(owner)
    free = np.ones(len(xz), bool)
    for k, lane in enumerate(lanes):
        margin = np.where(owner == k, STAND_OUT / 2, STAND_OUT + STAND_APART)
        du, dn = xz @ lane.u, xz @ lane.n - lane.middle
        free &= ~((du > lane.start - margin) & (du < lane.end + margin)
                  & (np.abs(dn) < lane.width / 2 + margin))
    return xz[free], face[free]


def place_people(layout: Layout, count: int, rng: np.random.Generator,
                 walking: np.ndarray | None = None) -> Placement:
    """Positions and headings for `count` people, vectorised.

    walking : (count,) bool, who plays a clip that walks (default: everyone). On lanes the
        walkers take free places in the lanes' tracks and the others stand beside them.
    """
    n = count
    along = np.zeros(n)
    crowded = 0
    if layout.kind == "grid":
        side = int(np.ceil(np.sqrt(n)))
        ij = np.stack(np.divmod(np.arange(n), side), -1).astype(float)
        ij -= (side - 1) / 2
        jitter = rng.uniform(-0.15, 0.15, (n, 2)) * layout.spacing
        xz = ij * layout.spacing + jitter
        heading = rng.uniform(-0.25, 0.25, n)
        lane = np.zeros(n)
    elif layout.kind == "random":
        x0, z0, x1, z1 = layout.area
        xz = np.stack([rng.uniform(x0, x1, n), rng.uniform(z0, z1, n)], -1)
        heading = rng.uniform(-np.pi, np.pi, n)
        lane = np.zeros(n)
    else:
        walk = np.ones(n, bool) if walking is None else np.asarray(walking, bool)
        lanes = [_Lane.of(x, layout.lane_width) for x in layout.lanes]
        xz, heading, lane = np.zeros((n, 2)), np.zeros(n), np.zeros(n)
        who = np.nonzero(walk)[0]
        k, sign, track, u = _lane_slots(lanes)
        crowded = max(0, who.size - k.size)
        pick = rng.permutation(k.size)[:who.size]
        lengths = np.array([x.length() for x in lanes])
        offset = np.zeros(who.size)
        if crowded:
            # No free place left: the rest walk at random places among the others.
            pick = np.concatenate([pick, rng.integers(0, k.size, crowded)])
            offset[k.size:] = rng.uniform(0.0, SLOT, crowded)
        k, sign, track, u = k[pick], sign[pick], track[pick], u[pick]
        uu = np.stack([x.u for x in lanes])[k]
        nn = np.stack([x.n for x in lanes])[k]
        start = np.where(sign > 0, np.array([x.start for x in lanes])[k],
                         np.array([x.end for x in lanes])[k])
        xz[who] = start[:, None] * uu + track[:, None] * nn
        direction = sign[:, None] * uu
        heading[who] = np.arctan2(direction[:, 0], direction[:, 1])
        lane[who] = lengths[k]
        along[who] = np.mod(sign * (u - start) + offset, lengths[k])
        still = np.nonzero(~walk)[0]
        if still.size:
            spots, face = _standing_spots(lanes)
            if not len(spots):
                spots, face = np.zeros((1, 2)), np.array([[0.0, 1.0]])
            pick = rng.permutation(len(spots))[:still.size]
            if still.size > len(spots):
                pick = np.concatenate([pick, rng.integers(0, len(spots), still.size - pick.size)])
            xz[still] = spots[pick] + rng.uniform(-STAND_JITTER, STAND_JITTER, (still.size, 2))
            heading[still] = (np.arctan2(face[pick, 0], face[pick, 1])
                              + rng.uniform(-0.8, 0.8, still.size))
    pos = np.stack([xz[:, 0], np.zeros(n), xz[:, 1]], -1)
    return Placement(pos, heading, lane, along, crowded)
