"""From a Scene to the people in it: who is which sex, where they stand, what they play, what
colour they wear. Everything follows from the scene's seed. Pure numpy; the GPU side is
`crowd.gpu.passes`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import memory
from ..motion.pose import BakedClips, Crowd, bake_clips
from ..template import Template
from ..view.camera import Camera, look_at, perspective
from .files import SLOT, Scene, SceneError, place_people

# Peak bytes per person of placing a scene's people and of giving them bodies (the fit's
# temporaries), measured with tracemalloc on the plaza: 55 k at the fit's peak.
PLACE_BYTES = 2_000
PERSON_BYTES = 56_000
CONFINE_LEAST = 6.0  # m: the smallest disc a cut-down crowd walks round in


@dataclass
class Group:
    """The people of one template.

    index : (n,) their positions in the whole crowd (0 .. count-1).
    colors : (n, 3) linear albedo.
    measurements : key -> (n,) mm of each person's body, and percentiles : key -> (n,) their
        percentile in the survey of their sex; None when everyone has the template's body.
    survey_mm : the relative keys' measurements in the survey's terms (`from_template`),
        what the percentiles are of.
    """

    sex: str
    template: Template
    baked: BakedClips
    crowd: Crowd
    colors: np.ndarray
    index: np.ndarray
    measurements: dict[str, np.ndarray] | None = None
    percentiles: dict[str, np.ndarray] | None = None
    survey_mm: dict[str, np.ndarray] | None = None
    model: object = None          # crowd.sizing.body.BodyModel when people have their own bodies
    coefficients: np.ndarray | None = None  # (n, C) their deformation rows


def clothing_colors(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) linear RGB: varied hues, muted like clothes, never black or white."""
    h = rng.random(n)
    s = rng.uniform(0.2, 0.5, n)
    v = rng.uniform(0.3, 0.8, n)
    k = (np.array([5.0, 3.0, 1.0])[None] + h[:, None] * 6) % 6
    rgb = v[:, None] - v[:, None] * s[:, None] * np.clip(np.minimum(k, 4 - k), 0, 1)
    return rgb ** 2.2  # sRGB-ish picks, stored linear as the shader expects


def build_groups(scene: Scene, templates: dict[str, Template], count: int | None = None,
                 log=print) -> list[Group]:
    """Split the scene's people by sex and give each a place, a clip, a phase, a speed and
    (unless the population source is 'template') a body of its own (`give_bodies`).

    templates : loaded templates by sex (those the scene needs).
    count : overrides the scene's head count (e.g. `--instances`). Fewer people than the
        scene holds are the ones standing nearest the camera's target, walking round and
        round within the disc they stand in (`_confine`), so a cut-down crowd (a software
        renderer's) fills the view and keeps filling it; more are placed by the layout.
    """
    n = max(count if count is not None else scene.count, scene.count)
    fitted = min(n, count) if count is not None else n
    memory.require(n * PLACE_BYTES + (fitted * PERSON_BYTES if scene.source != "template"
                                      else 0), f"{fitted:,} people of {scene.name}")
    rng = np.random.default_rng(scene.seed)
    female = rng.random(n) < scene.female_fraction
    weights = np.asarray(scene.motion.weights, dtype=np.float64)
    clip_pick = rng.choice(len(scene.motion.clips), size=n, p=weights / weights.sum())
    baked, walk_speed = {}, np.zeros(n)
    for sex, members in (("female", female), ("male", ~female)):
        if not members.any():
            continue
        names = [c.name for c in templates[sex].clips]
        missing = [c for c in scene.motion.clips if c not in names]
        if missing:
            raise SceneError(scene.path or scene.name, "motion.clips",
                             f"{templates[sex].name} has no clip {missing[0]!r} (it has {names})")
        baked[sex] = bake_clips(templates[sex], scene.motion.clips)
        # Metres over the ground per second of the clip (0: it walks in place).
        clip_speed = np.linalg.norm(baked[sex].stride, axis=1) / baked[sex].duration
        walk_speed[members] = clip_speed[clip_pick[members]]
    place = place_people(scene.layout, n, rng, walking=walk_speed > 0)
    if place.crowded:
        log(f"{scene.name}: the lanes hold {int((walk_speed > 0).sum()) - place.crowded} "
            f"walkers {SLOT:g} m apart; {place.crowded} more walk among them and may meet")
    speed = rng.uniform(*scene.motion.speed, n)
    unit_phase = rng.random(n)
    colors = clothing_colors(n, rng)
    groups = []
    for sex, members in (("female", np.nonzero(female)[0]), ("male", np.nonzero(~female)[0])):
        if members.size == 0:
            continue
        clip = clip_pick[members]
        w = walk_speed[members]
        on_lane = (place.lane_length[members] > 0) & (w > 0)
        if scene.motion.phase == "random":
            phase = unit_phase[members] * baked[sex].duration[clip]
        else:
            phase = np.full(members.size, float(scene.motion.phase))
        # A lane walker's phase is how far along its lane it is, and it keeps the lanes' pace
        # (its own body's stride: `give_bodies`).
        ws = np.maximum(w, 1e-9)
        phase = np.where(on_lane, place.along[members] / ws, phase)
        rate = np.where(on_lane, scene.layout.pace / ws, speed[members])
        crowd = Crowd(clip=clip, phase=phase, speed=rate, position=place.position[members],
                      heading=place.heading[members],
                      lane_length=np.where(on_lane, place.lane_length[members], 0.0))
        groups.append(Group(sex, templates[sex], baked[sex], crowd, colors[members], members))
    if count is not None and count < n:
        target = np.asarray(scene.camera.target)
        groups = _nearest(groups, target, count)
        groups = _confine(groups, target)
    if scene.source != "template":
        for k, g in enumerate(groups):
            give_bodies(g, scene.source, seed=scene.seed * 2 + k, log=log)
    return groups


def ground_positions(group: Group) -> np.ndarray:
    """(n, 3) where each person stands at time 0: a lane walker is its phase's walk along
    the lane from the lane's start (approximately: the clip's mean speed)."""
    c = group.crowd
    walk = np.linalg.norm(group.baked.stride[c.clip], axis=1) / group.baked.duration[c.clip]
    if c.has_bodies:
        walk = walk * c.root_scale
    lane = c.lanes().astype(np.float64)
    travel = np.where(lane > 0, np.mod(c.phase * walk, np.maximum(lane, 1e-9)), 0.0)
    forward = np.stack([np.sin(c.heading), np.zeros_like(c.heading), np.cos(c.heading)], -1)
    return c.position + forward * travel[:, None]


def _nearest(groups: list[Group], target: np.ndarray, count: int) -> list[Group]:
    """Keep the `count` people standing nearest `target` (on the floor) at time 0."""
    where = np.concatenate([ground_positions(g) for g in groups])
    dist = np.linalg.norm(where[:, [0, 2]] - target[[0, 2]], axis=1)
    keep = np.zeros(dist.shape, bool)
    keep[np.argsort(dist, kind="stable")[:count]] = True
    out, start = [], 0
    for g in groups:
        k = keep[start:start + len(g.crowd)]
        start += len(g.crowd)
        if k.any():
            c = g.crowd
            crowd = Crowd(clip=c.clip[k], phase=c.phase[k], speed=c.speed[k],
                          position=c.position[k], heading=c.heading[k],
                          lane_length=c.lanes()[k])
            out.append(Group(g.sex, g.template, g.baked, crowd, g.colors[k], g.index[k]))
    return out


def _confine(groups: list[Group], target: np.ndarray, least: float = CONFINE_LEAST
             ) -> list[Group]:
    """Keep a cut-down crowd where it was chosen: the disc round `target` (on the floor) that
    holds everyone at time 0. A walker's path becomes its chord through that disc, at least
    half the disc's radius long, walked round and round (a lane: `Crowd.lane_length`) from
    where it stands now, so the crowd's density in view lasts; standing people stay."""
    where = [ground_positions(g) for g in groups]
    radius = max(least, max(float(np.linalg.norm(w[:, [0, 2]] - target[[0, 2]], axis=1)
                                  .max(initial=0.0)) for w in where))
    out = []
    for g, now in zip(groups, where, strict=True):
        c = g.crowd
        walk = np.linalg.norm(g.baked.stride[c.clip], axis=1) / g.baked.duration[c.clip]
        ahead = np.stack([np.sin(c.heading), np.cos(c.heading)], -1)
        rel = now[:, [0, 2]] - target[[0, 2]]
        b = np.sum(rel * ahead, axis=1)
        half = np.sqrt(np.maximum(b * b - np.sum(rel * rel, axis=1) + radius * radius, 0.0))
        length = np.maximum(2.0 * half, 0.5 * radius)
        back = b + 0.5 * length          # from the chord's start to where it stands now
        moving = walk > 0
        start = now.copy()
        start[:, 0] -= np.sin(c.heading) * back
        start[:, 2] -= np.cos(c.heading) * back
        crowd = Crowd(clip=c.clip, speed=c.speed, heading=c.heading,
                      position=np.where(moving[:, None], start, c.position),
                      phase=np.where(moving, back / np.maximum(walk, 1e-9), c.phase),
                      lane_length=np.where(moving, length, c.lanes()))
        out.append(Group(g.sex, g.template, g.baked, crowd, g.colors, g.index))
    return out


def give_bodies(group: Group, source: str, seed: int, log=print) -> None:
    """Sample the group's people from `source` (ansur2 | table2), fit the template to each
    (best effort: the rare body a template cannot reach keeps its nearest fit) and store their
    bodies: adapted skeletons on the crowd, coefficient rows, measurements and percentiles."""
    import time

    from ..analysis.catalogue import KEYS
    from ..sizing.anthropometry import (
        EXTRA_COLUMNS,
        from_template,
        load_models,
        percentiles,
        relative_keys,
        sample_population,
        survey_means,
        to_template,
    )
    from ..sizing.body import adapt_skeleton, build_model, coefficients
    from ..sizing.fit import fit

    n = len(group.crowd)
    t0 = time.perf_counter()
    model = build_model(group.template)
    pop = sample_population(n, sex=group.sex, source=source, seed=seed)
    own = model.measurer.as_dict(model.measurer.values)
    means = survey_means(group.sex, source)
    targets = to_template({k: pop.column(k) for k in pop.keys if k not in EXTRA_COLUMNS},
                          own, means)
    result = fit(model, targets, best_effort=True)
    trans, ibm, _, _, ratio = adapt_skeleton(model, result.params)
    group.crowd.node_delta = trans - group.template.node_translations[None]
    group.crowd.root_scale = ratio
    # A lane walker keeps its place in the flow: a longer stride (root motion scales with
    # the legs) plays slower, so it covers the ground at the lanes' pace from the same spot.
    lane = group.crowd.lanes() > 0
    group.crowd.phase = np.where(lane, group.crowd.phase / ratio, group.crowd.phase)
    group.crowd.speed = np.where(lane, group.crowd.speed / ratio, group.crowd.speed)
    group.crowd.inverse_bind = ibm
    group.model = model
    group.coefficients = coefficients(model, result.params)
    group.measurements = {k: result.achieved[:, KEYS.index(k)] for k in targets}
    survey = load_models()[group.sex]
    in_survey = from_template(group.measurements, own, means)
    group.survey_mm = {k: in_survey[k] for k in relative_keys() if k in in_survey}
    group.percentiles = {k: percentiles(survey, k, v) for k, v in in_survey.items()
                         if k in survey.keys}
    worst = float(np.abs(result.residual[:, result.requested]).max())
    log(f"{n} {'women' if group.sex == 'female' else 'men'} from {source} fitted to "
        f"{group.template.name} in {time.perf_counter() - t0:.1f} s "
        f"(worst key {worst:.2f} mm off; {int((~result.converged).sum())} beyond 1 mm)")


def scene_camera(scene: Scene, width: int, height: int) -> Camera:
    """The scene's camera for a width x height picture."""
    eye = np.asarray(scene.camera.eye)
    target = np.asarray(scene.camera.target)
    dist = float(np.linalg.norm(eye - target))
    far = dist + 200.0
    return Camera(look_at(eye, target), perspective(np.radians(scene.camera.fov),
                                                    width / height, 0.1, far), width, height)
