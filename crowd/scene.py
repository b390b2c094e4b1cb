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
lane_width = 3.0             # paths: spread across a lane (m)

[motion]
clips = ["walk", "idle"]     # each person plays one, chosen with `weights`
weights = [0.8, 0.2]
speed = [0.85, 1.15]         # playback-rate range, uniform
phase = "random"             # "random" (anywhere in the clip) or a number of seconds

[camera]
eye = [0.0, 9.0, 26.0]
target = [0.0, 1.0, 0.0]
fov = 40.0                   # vertical, degrees
```

`load_scene` checks every field and raises SceneError naming the file and the field.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import CrowdError

SOURCES = ("ansur2", "table2", "template")
LAYOUTS = ("grid", "random", "paths")
MAX_PEOPLE = 1_000_000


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
    from .resources import scenes_dir

    if not isinstance(value, str):
        raise f.fail(key, f"expected a file name, got {value!r}")
    for cand in (path.parent / value, scenes_dir() / value):
        if cand.is_file():
            return cand.resolve()
    raise f.fail(key, f"no such template {value!r} next to the scene or among the shipped "
                      "mannequins")


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(path, "(syntax)", str(exc)) from None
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
    lay.finish()

    m = _table(path, doc, "motion")
    clips = m.get("clips", ["walk"])
    if not isinstance(clips, list) or not clips or not all(isinstance(c, str) for c in clips):
        raise m.fail("clips", f"expected a non-empty list of clip names, got {clips!r}")
    weights = m.get("weights", [1.0] * len(clips))
    if (not isinstance(weights, list) or len(weights) != len(clips)
            or not all(isinstance(w, int | float) and not isinstance(w, bool) and w >= 0
                       for w in weights) or sum(weights) <= 0):
        raise m.fail("weights", f"expected {len(clips)} non-negative numbers, not all zero, "
                                f"one per clip; got {weights!r}")
    speed = m.vector("speed", (0.9, 1.1), 2)
    if not 0 < speed[0] <= speed[1] <= 10:
        raise m.fail("speed", f"expected 0 < low <= high <= 10, got {list(speed)}")
    phase = m.get("phase", "random")
    if phase != "random" and (isinstance(phase, bool) or not isinstance(phase, int | float)):
        raise m.fail("phase", f"expected \"random\" or seconds, got {phase!r}")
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
                 layout=Layout(kind, spacing, area, lanes, lane_width),
                 motion=Motion([str(x) for x in clips], [float(w) for w in weights], speed,
                               phase if phase == "random" else float(phase)),
                 camera=CameraSpec(eye, target, fov), path=path)


@dataclass
class Placement:
    """Where each person stands and how it moves.

    position : (N, 3) m on the floor; heading : (N,) rad about +Y (0 faces +Z);
    lane_length : (N,) m, walkers loop back after this far along their heading (0: never).
    """

    position: np.ndarray
    heading: np.ndarray
    lane_length: np.ndarray


def place_people(layout: Layout, count: int, rng: np.random.Generator) -> Placement:
    """Positions and headings for `count` people, vectorised."""
    n = count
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
        lanes = np.asarray(layout.lanes, dtype=np.float64)          # (L, 4)
        which = rng.integers(0, len(lanes), n)
        a, b = lanes[which, :2], lanes[which, 2:]
        d = b - a
        length = np.linalg.norm(d, axis=1)
        u = d / length[:, None]
        side = np.stack([u[:, 1], -u[:, 0]], -1)
        # Half walk one way, half the other; the lane's start is where each one loops from.
        back = rng.random(n) < 0.5
        start = np.where(back[:, None], b, a)
        u = np.where(back[:, None], -u, u)
        side = np.where(back[:, None], -side, side)
        offset = rng.uniform(-0.5, 0.5, n) * layout.lane_width
        xz = start + side * offset[:, None]
        heading = np.arctan2(u[:, 0], u[:, 1])
        lane = length
    pos = np.stack([xz[:, 0], np.zeros(n), xz[:, 1]], -1)
    return Placement(pos, heading, lane)
