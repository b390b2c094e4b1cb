"""Scene files: every field validated with an error that names the file and the field; the
bodies a scene's population gets."""

import numpy as np
import pytest

from crowd.scene.files import SceneError, load_scene, place_people


def scene_file(tmp_path, body, template=True):
    if template:
        (tmp_path / "body.glb").write_bytes(b"")  # resolved only, not read, by load_scene
        body = '[templates]\nfemale = "body.glb"\nmale = "body.glb"\n' + body
    p = tmp_path / "s.toml"
    p.write_text(body)
    return p


GOOD = """
[scene]
name = "test"
count = 50
seed = 3
[population]
source = "template"
female_fraction = 0.4
[layout]
kind = "paths"
lanes = [[-10.0, 0.0, 10.0, 0.0], [0.0, -8.0, 0.0, 8.0]]
lane_width = 2.0
[motion]
clips = ["walk", "idle"]
weights = [3, 1]
speed = [0.9, 1.2]
[camera]
eye = [0.0, 5.0, 20.0]
target = [0.0, 1.0, 0.0]
fov = 45
"""


def test_good_scene(tmp_path):
    s = load_scene(scene_file(tmp_path, GOOD))
    assert (s.name, s.count, s.seed, s.source) == ("test", 50, 3, "template")
    assert s.templates["female"].name == "body.glb"
    assert s.layout.lanes[1] == (0.0, -8.0, 0.0, 8.0)
    assert s.motion.weights == [3.0, 1.0]
    assert s.camera.fov == 45.0


@pytest.mark.parametrize("old, new, field", [
    ('count = 50', 'count = -1', "scene.count"),
    ('count = 50', 'count = 2.5', "scene.count"),
    ('source = "template"', 'source = "nope"', "population.source"),
    ('female_fraction = 0.4', 'female_fraction = 1.5', "population.female_fraction"),
    ('kind = "paths"', 'kind = "spiral"', "layout.kind"),
    ('lanes = [[-10.0, 0.0, 10.0, 0.0], [0.0, -8.0, 0.0, 8.0]]', 'lanes = [[0, 0, 0]]',
     "layout.lanes"),
    ('lanes = [[-10.0, 0.0, 10.0, 0.0], [0.0, -8.0, 0.0, 8.0]]', 'lanes = []', "layout.lanes"),
    ('weights = [3, 1]', 'weights = [1]', "motion.weights"),
    ('speed = [0.9, 1.2]', 'speed = [1.2, 0.9]', "motion.speed"),
    ('fov = 45', 'fov = "wide"', "camera.fov"),
    ('eye = [0.0, 5.0, 20.0]', 'eye = [0.0, 1.0, 0.0]', "camera.eye"),
    ('seed = 3', 'seed = 3\ncolour = 1', "scene.colour"),
    ('[camera]', '[cameras]', "cameras"),
])
def test_bad_fields_are_named(tmp_path, old, new, field):
    assert old in GOOD
    path = scene_file(tmp_path, GOOD.replace(old, new))
    with pytest.raises(SceneError) as err:
        load_scene(path)
    assert err.value.field == field and str(path) in str(err.value)


def test_missing_template_is_named(tmp_path):
    path = scene_file(tmp_path, '[templates]\nfemale = "nobody.glb"\n' + GOOD, template=False)
    with pytest.raises(SceneError, match="templates.female: no such template 'nobody.glb'"):
        load_scene(path)


def test_syntax_error_names_the_file(tmp_path):
    path = scene_file(tmp_path, "[scene\n")
    with pytest.raises(SceneError, match="s.toml"):
        load_scene(path)


@pytest.mark.parametrize("kind", ["grid", "random", "paths"])
def test_placements(tmp_path, kind):
    s = load_scene(scene_file(tmp_path, GOOD.replace('kind = "paths"', f'kind = "{kind}"')))
    p = place_people(s.layout, 500, np.random.default_rng(0))
    assert p.position.shape == (500, 3) and np.all(p.position[:, 1] == 0)
    assert p.heading.shape == (500,)
    if kind == "random":
        x0, z0, x1, z1 = s.layout.area
        assert np.all((p.position[:, 0] >= x0) & (p.position[:, 0] <= x1))
    if kind == "paths":
        # Everyone starts at a lane end, faces along it and loops over a whole number of
        # 2.6 m slots; 500 are more than the two narrow lanes' 13 places.
        assert set(np.round(p.lane_length, 6)) == {18.2, 15.6}
        d = np.stack([np.sin(p.heading), np.cos(p.heading)], -1)
        assert np.all(np.abs(np.abs(d).max(axis=1) - 1) < 1e-9)
        assert p.crowded == 500 - 13
        assert np.all((p.along >= 0) & (p.along < p.lane_length))
    if kind == "grid":
        assert np.abs(p.position[:, [0, 2]]).max() < 1.4 * 12


def test_a_scene_s_bodies_keep_the_template_s_chest_and_the_survey_s_percentiles():
    """give_bodies maps the sampled people's relative keys to the mannequin and back
    (to_template, from_template): the chests keep the template's breadth, in proportion, and
    their percentiles are the survey's, not those of the mesh's full breadth."""
    from crowd.analysis.landmarks import KEYS
    from crowd.exchange import gltf_io
    from crowd.exchange.resources import scenes_dir
    from crowd.scene.people import build_groups

    sc = load_scene(scenes_dir() / "small.toml")
    templates = {sex: gltf_io.load(p) for sex, p in sc.templates.items()}
    groups = build_groups(sc, templates, log=lambda *a: None)
    assert {g.sex for g in groups} == {"female", "male"}
    for g in groups:
        own = g.model.measurer.values[KEYS.index("chest_width")]
        assert np.median(g.measurements["chest_width"]) == pytest.approx(own, rel=0.08)
        assert 10.0 < np.median(g.percentiles["chest_width"]) < 90.0


def _roots(groups, time):
    """(N, 2) x, z of everyone's root at `time`, posed by the pose pass's numpy twin."""
    from crowd.motion.pose import sample_baked

    out = []
    for g in groups:
        tr, _, _ = sample_baked(g.baked, g.crowd, time)
        root = g.baked.root[g.crowd.clip]
        local = np.where((root >= 0)[:, None], tr[np.arange(root.size), np.maximum(root, 0)],
                         0.0)
        h, pos = g.crowd.heading, g.crowd.position
        out.append(np.stack([pos[:, 0] + np.cos(h) * local[:, 0] + np.sin(h) * local[:, 2],
                             pos[:, 2] - np.sin(h) * local[:, 0] + np.cos(h) * local[:, 2]], -1))
    return np.concatenate(out)


def _closest(groups, times):
    """The closest any two people's roots come at `times`: (walker-walker, anyone with
    someone standing), m."""
    from scipy.spatial import cKDTree

    lane = np.concatenate([g.crowd.lanes() for g in groups]) > 0
    worst = [np.inf, np.inf]
    for t in times:
        p = _roots(groups, t)
        pairs = cKDTree(p).query_pairs(1.0, output_type="ndarray")
        d = np.linalg.norm(p[pairs[:, 0]] - p[pairs[:, 1]], axis=1)
        both = lane[pairs[:, 0]] & lane[pairs[:, 1]]
        for k, m in enumerate((both, ~both)):
            if m.any():
                worst[k] = min(worst[k], float(d[m].min()))
    return worst


# Over two lattice periods (SLOT / pace = 2.1 s) finely, and random moments over the lanes'
# 144 s loop. Walkers crossing come within SLOT / (2 sqrt 2) = 0.92 m, less the walk's 2-3 cm
# of sway; standing people are 1.2 m apart, +-0.15 m.
TIMES = list(np.arange(0.0, 4.2, 0.05)) + list(np.random.default_rng(0).uniform(0, 300, 40))


@pytest.mark.parametrize("name, walking", [("plaza", 0.85), ("small", 0.5)])
def test_nobody_in_a_shipped_scene_walks_through_anybody(name, walking):
    """The shipped scenes, everyone with the template's body: across the lanes' tracks, along
    them and where they cross, no two people's roots come within 0.85 m."""
    from crowd.exchange import gltf_io
    from crowd.exchange.resources import scenes_dir
    from crowd.scene.people import build_groups

    sc = load_scene(scenes_dir() / f"{name}.toml")
    sc.source = "template"
    templates = {sex: gltf_io.load(p) for sex, p in sc.templates.items()}
    groups = build_groups(sc, templates, log=lambda *a: None)
    lane = np.concatenate([g.crowd.lanes() for g in groups]) > 0
    # The idle ones stand beside the lanes.
    assert lane.mean() == pytest.approx(walking, abs=0.2 if name == "small" else 0.05)
    walk, stand = _closest(groups, TIMES)
    assert walk > 0.85 and stand > 0.85


def test_lanes_keep_walkers_apart_in_every_direction(tmp_path):
    """Lanes along x and z, both ways on each, every place taken, the people of their own
    sizes: the crossing rule holds for every pair of directions and for bodies whose legs
    (and so strides) differ."""
    from crowd.exchange import gltf_io
    from crowd.exchange.resources import default_template_path
    from crowd.scene.files import _Lane, _lane_slots
    from crowd.scene.people import build_groups

    lanes = [[-9.0, -4.0, 9.0, -4.0], [9.0, 2.0, -9.0, 2.0], [-3.0, 9.0, -3.0, -9.0],
             [4.0, -9.0, 4.0, 9.0]]
    room = len(_lane_slots([_Lane.of(x, 4.0) for x in lanes])[0])
    assert room == 4 * 2 * 6                # two tracks a lane, one each way; 6 slots a track
    body = GOOD.replace('source = "template"', 'source = "ansur2"').replace(
        "count = 50", f"count = {room}").replace('weights = [3, 1]', 'weights = [1, 0]')
    body = body.replace("lanes = [[-10.0, 0.0, 10.0, 0.0], [0.0, -8.0, 0.0, 8.0]]",
                        f"lanes = {lanes}").replace("lane_width = 2.0", "lane_width = 4.0")
    female, male = default_template_path("female"), default_template_path("male")
    path = scene_file(tmp_path, f'[templates]\nfemale = "{female}"\nmale = "{male}"\n' + body,
                      template=False)
    sc = load_scene(path)
    templates = {sex: gltf_io.load(p) for sex, p in sc.templates.items()}
    logged = []
    groups = build_groups(sc, templates, log=logged.append)
    assert not any("walk among them" in m for m in logged)
    scales = np.concatenate([g.crowd.root_scale for g in groups])
    assert scales.max() - scales.min() > 0.15
    walk, _ = _closest(groups, TIMES)
    assert walk > 0.85


def test_walkers_beyond_the_lanes_room_are_said(tmp_path):
    from crowd.exchange import gltf_io
    from crowd.exchange.resources import default_template_path
    from crowd.scene.people import build_groups

    female, male = default_template_path("female"), default_template_path("male")
    path = scene_file(tmp_path, f'[templates]\nfemale = "{female}"\nmale = "{male}"\n'
                      + GOOD.replace('weights = [3, 1]', 'weights = [1, 0]'), template=False)
    sc = load_scene(path)
    logged = []
    build_groups(sc, {sex: gltf_io.load(p) for sex, p in sc.templates.items()},
                 log=logged.append)
    assert "test: the lanes hold 13 walkers 2.6 m apart; 37 more walk among them" in logged[0]


def test_lanes_that_overlap_side_by_side_are_refused(tmp_path):
    path = scene_file(tmp_path, GOOD.replace(
        "lanes = [[-10.0, 0.0, 10.0, 0.0], [0.0, -8.0, 0.0, 8.0]]",
        "lanes = [[-10.0, 0.0, 10.0, 0.0], [12.0, 1.5, -3.0, 1.5]]"))
    with pytest.raises(SceneError, match="lanes.0. and lanes.1. run side by side") as err:
        load_scene(path)
    assert err.value.field == "layout.lanes"


def _overlaps_brute(lanes, width):
    """Every overlapping pair, pair by pair (the quadratic check the sweep replaced)."""
    from crowd.scene.files import PARALLEL_RAD, TRACK, _Lane

    f = [_Lane.of(lane, width) for lane in lanes]
    out = set()
    for i in range(len(f)):
        for j in range(i + 1, len(f)):
            a, b = f[i], f[j]
            turn = np.arccos(np.clip(a.u @ b.u, -1, 1))
            if (a.family == b.family and turn < PARALLEL_RAD / 2
                    and abs(a.middle - b.middle) < max(width, TRACK) - 1e-9
                    and a.start < b.end and b.start < a.end):
                out.add((i, j))
    return out


def test_the_lane_overlap_sweep_finds_what_checking_every_pair_finds():
    from crowd.scene.files import _overlapping_lanes

    rng = np.random.default_rng(4)
    for trial in range(300):
        n = int(rng.integers(2, 12))
        lanes = []
        for _ in range(n):
            x0, z = rng.integers(-6, 6, 2) * 1.5
            length = float(rng.integers(1, 8)) * 2.0
            lane = [float(x0), float(z), float(x0) + length, float(z)]
            if rng.random() < 0.3:        # some run along z
                lane = [lane[1], lane[0], lane[3], lane[2]]
            if rng.random() < 0.3:        # some walked the other way
                lane = lane[2:] + lane[:2]
            lanes.append(lane)
        width = float(rng.choice([1.0, 3.0, 4.5]))
        want = _overlaps_brute(lanes, width)
        got = _overlapping_lanes(lanes, width)
        assert (got is None) == (not want), (trial, lanes, width, got, want)
        assert got is None or got in want


def test_twenty_thousand_lanes_load(tmp_path):
    """The overlap check is a sweep, not every pair (20,000 lanes never finished before)."""
    lanes = ", ".join(f"[{x}.0, {z * 5}.0, {x + 3}.0, {z * 5}.0]"
                      for z in range(200) for x in range(0, 400, 4))
    path = scene_file(tmp_path, GOOD.replace(
        "lanes = [[-10.0, 0.0, 10.0, 0.0], [0.0, -8.0, 0.0, 8.0]]", f"lanes = [{lanes}]"))
    assert len(load_scene(path).layout.lanes) == 20_000
    bad = lanes + ", [1.0, 1.0, 2.0, 1.0]"          # one beside the first, overlapping it
    path = scene_file(tmp_path, GOOD.replace(
        "lanes = [[-10.0, 0.0, 10.0, 0.0], [0.0, -8.0, 0.0, 8.0]]", f"lanes = [{bad}]"))
    with pytest.raises(SceneError, match=r"lanes\[0\] and lanes\[20000\] run side by side"):
        load_scene(path)


def test_at_a_crossing_two_men_s_skins_stay_apart(tmp_path):
    """Roots apart is not bodies apart: two single-track lanes crossing, every place taken by
    the male mannequin, skinned by the numpy reference over a lattice period: the nearest two
    skins come is 21 cm at SLOT 2.6 m (at 2 m, under 1 cm: swinging hands met)."""
    from scipy.spatial import cKDTree

    from crowd.exchange import gltf_io
    from crowd.exchange.resources import default_template_path
    from crowd.motion.pose import crowd_palette
    from crowd.motion.skinning import linear_blend_skin
    from crowd.scene.people import build_groups

    body = GOOD.replace("count = 50", "count = 20").replace(
        "female_fraction = 0.4", "female_fraction = 0.0").replace(
        "lanes = [[-10.0, 0.0, 10.0, 0.0], [0.0, -8.0, 0.0, 8.0]]",
        "lanes = [[-13.0, 0.0, 13.0, 0.0], [0.0, -13.0, 0.0, 13.0]]").replace(
        'clips = ["walk", "idle"]\nweights = [3, 1]', 'clips = ["walk"]\nweights = [1]')
    path = scene_file(tmp_path, f'[templates]\nmale = "{default_template_path("male")}"\n'
                      + body, template=False)
    sc = load_scene(path)
    (g,) = build_groups(sc, {"male": gltf_io.load(sc.templates["male"])}, log=lambda *a: None)
    assert (g.crowd.lanes() > 0).all() and len(g.crowd) == 20
    tpl = g.template
    every = slice(None, None, 3)      # a third of the vertices: 1-2 cm apart on the skin
    nearest, pairs = np.inf, 0
    for t in np.arange(0.0, 2.1, 0.1):
        roots = _roots([g], t)
        close = [(a, b) for a in range(20) for b in range(a + 1, 20)
                 if np.linalg.norm(roots[a] - roots[b]) < 1.5]
        if not close:
            continue
        who = sorted({i for ab in close for i in ab})
        skin, _ = linear_blend_skin(tpl.positions[every], tpl.normals[every], tpl.joints[every],
                                    tpl.weights[every],
                                    crowd_palette(tpl, g.baked, g.crowd, t)[who])
        at = {i: k for k, i in enumerate(who)}
        for a, b in close:
            d = cKDTree(skin[at[a]]).query(skin[at[b]])[0].min()
            nearest, pairs = min(nearest, float(d)), pairs + 1
    assert pairs > 10 and nearest > 0.15
