"""Posing a crowd: baked clips, per-person timing and placement, joint palettes.

This is the numpy twin of `shaders/pose.comp`; the two do the same arithmetic in the same
order, and tests compare them. Clips are baked once to evenly spaced frames of every node's
local TRS (what a GPU samples cheaply); between frames translations and scales are lerped and
rotations nlerped on the shorter arc. `bake_error` measures what baking costs against exact
glTF sampling.

Each person plays clip c from time `phase + speed * t`. A clip whose root translation gains a
`stride` per loop (a walk with root motion) keeps walking: every completed loop adds one
stride, so a looping walker travels instead of jumping back. A person with a lane length L
walks a loop: the root's forward (+Z) translation is wrapped into [0, L).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..template import Template
from ..transforms import quat_from_axis_angle, trs_matrix
from .animation import sample_clip

BAKE_RATE = 60.0  # frames per second of a baked clip (rounded up so frames divide the clip)
STILL_STRIDE = 1e-4  # m: a clip whose root gains less than this per loop stays in place


@dataclass
class BakedClips:
    """Every clip of a template sampled at even frames, all clips in one frame list.

    translations, scales : (F, M, 3) float32; rotations : (F, M, 4) float32 (unit, xyzw).
    first, count : (C,) int, the frames of clip c are first[c] .. first[c] + count[c] - 1,
        frame k at k / rate[c] seconds, the last exactly at duration[c].
    rate, duration : (C,) float64.
    root : (C,) int, node whose translation carries root motion (-1: none).
    stride : (C, 3) float64, root translation gained per loop (zero when it loops in place).
    root_rest : (C, 3) float64, that node's rest translation in the template (zero: none).
    names : clip names.
    """

    translations: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray
    first: np.ndarray
    count: np.ndarray
    rate: np.ndarray
    duration: np.ndarray
    root: np.ndarray
    stride: np.ndarray
    root_rest: np.ndarray
    names: list[str]


def root_motion_node(template: Template, clip) -> int:
    """The shallowest node with a translation channel, or -1."""
    depth = np.zeros(template.num_nodes, dtype=int)
    for m, p in enumerate(template.node_parents):
        depth[m] = depth[p] + 1 if p >= 0 else 0
    nodes = [ch.node for ch in clip.channels if ch.path == "translation"]
    return min(nodes, key=lambda m: (depth[m], m)) if nodes else -1


def bake_clips(template: Template, names: list[str] | None = None,
               rate: float = BAKE_RATE) -> BakedClips:
    """Bake the named clips (default: all) at about `rate` frames per second."""
    clips = [template.clip(n) for n in names] if names is not None else list(template.clips)
    if not clips:
        raise ValueError(f"{template.name}: no clips to bake")
    parts_t, parts_r, parts_s = [], [], []
    first, count, rates, durations, roots, strides = [], [], [], [], [], []
    total = 0
    for clip in clips:
        d = clip.duration
        if d <= 0:
            raise ValueError(f"{template.name}: clip {clip.name!r} has no duration to loop")
        k = int(np.ceil(d * rate))
        t = np.arange(k + 1) * (d / k)
        pose = sample_clip(template, clip, t, loop=False)
        parts_t.append(pose.translations)
        parts_r.append(pose.rotations)
        parts_s.append(pose.scales)
        root = root_motion_node(template, clip)
        stride = np.zeros(3)
        if root >= 0:
            stride = pose.translations[-1, root] - pose.translations[0, root]
            if np.linalg.norm(stride) < STILL_STRIDE:
                # A clip that loops in place ends where it began up to rounding (1e-18 m
                # for the mannequins' idle), which would read as an endlessly slow walk.
                stride = np.zeros(3)
        first.append(total)
        count.append(k + 1)
        rates.append(k / d)
        durations.append(d)
        roots.append(root)
        strides.append(stride)
        total += k + 1
    return BakedClips(
        translations=np.concatenate(parts_t).astype(np.float32),
        rotations=np.concatenate(parts_r).astype(np.float32),
        scales=np.concatenate(parts_s).astype(np.float32),
        first=np.array(first), count=np.array(count), rate=np.array(rates),
        duration=np.array(durations), root=np.array(roots), stride=np.array(strides),
        root_rest=np.array([template.node_translations[r] if r >= 0 else np.zeros(3)
                            for r in roots], dtype=np.float64),
        names=[c.name for c in clips])


@dataclass
class Crowd:
    """Per-person playback and placement.

    clip : (N,) int, index into BakedClips; phase : (N,) s; speed : (N,) playback rate;
    position : (N, 3) m, where the root's parent space is put in the world;
    heading : (N,) rad about +Y (0: facing +Z).
    lane_length : (N,) m; > 0 wraps the root's forward travel into [0, lane_length).
    node_delta : (N, M, 3) m, each body's adapted node rest translations minus the template's
        (crowd.sizing.body's adapted skeleton); root_scale : (N,) its root-motion scale (leg ratio);
        inverse_bind : (N, J, 4, 4) its inverse bind matrices. None: the template's body.
    """

    clip: np.ndarray
    phase: np.ndarray
    speed: np.ndarray
    position: np.ndarray
    heading: np.ndarray
    lane_length: np.ndarray | None = None
    node_delta: np.ndarray | None = None
    root_scale: np.ndarray | None = None
    inverse_bind: np.ndarray | None = None

    @property
    def has_bodies(self) -> bool:
        return self.node_delta is not None

    def lanes(self) -> np.ndarray:
        """(N,) float32 lane lengths (zeros when none were given)."""
        if self.lane_length is None:
            return np.zeros(len(self), np.float32)
        return np.asarray(self.lane_length, np.float32)

    def __len__(self) -> int:
        return int(self.clip.shape[0])


def sample_baked(baked: BakedClips, crowd: Crowd, time: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local TRS of every node of every person at world time `time`.

    returns translations (N, M, 3), rotations (N, M, 4), scales (N, M, 3), float32 math as the
    shader does it.
    """
    c = crowd.clip
    f32 = np.float32
    t = crowd.phase.astype(f32) + crowd.speed.astype(f32) * f32(time)
    dur = baked.duration[c].astype(f32)
    loops = np.floor(t / dur)
    tau = t - loops * dur
    u = tau * baked.rate[c].astype(f32)
    f0 = np.minimum(np.floor(u), (baked.count[c] - 2).astype(f32))
    a = (u - f0)[:, None, None]
    i0 = baked.first[c] + f0.astype(np.int64)
    tr = baked.translations[i0] * (1 - a) + baked.translations[i0 + 1] * a
    sc = baked.scales[i0] * (1 - a) + baked.scales[i0 + 1] * a
    q0, q1 = baked.rotations[i0], baked.rotations[i0 + 1]
    q1 = np.where(np.sum(q0 * q1, axis=-1, keepdims=True) < 0, -q1, q1)
    q = q0 * (1 - a) + q1 * a
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    root = baked.root[c]
    moving = np.nonzero(root >= 0)[0]
    tr[moving, root[moving]] += (loops[moving, None] * baked.stride[c[moving]]).astype(f32)
    if crowd.has_bodies:
        rest = baked.root_rest[c[moving]].astype(f32)
        scale = np.asarray(crowd.root_scale, f32)[moving, None]
        tr[moving, root[moving]] = rest + scale * (tr[moving, root[moving]] - rest)
    lane = crowd.lanes()
    wrap = moving[lane[moving] > 0]
    z = tr[wrap, root[wrap], 2]
    tr[wrap, root[wrap], 2] = z - lane[wrap] * np.floor(z / lane[wrap])
    if crowd.has_bodies:
        tr += np.asarray(crowd.node_delta, f32)
    return tr, q, sc


def placement_matrices(crowd: Crowd) -> np.ndarray:
    """(N, 4, 4): translate(position) @ rotate_y(heading)."""
    q = quat_from_axis_angle(np.array([0.0, 1.0, 0.0]), crowd.heading)
    return trs_matrix(crowd.position, q, np.ones((len(crowd), 3)))


def crowd_palette(template: Template, baked: BakedClips, crowd: Crowd, time: float
                  ) -> np.ndarray:
    """(N, J, 4, 4) skinning matrices: placement @ world[joint] @ inverse_bind."""
    from .skinning import global_matrices

    tr, q, sc = sample_baked(baked, crowd, time)
    world = global_matrices(trs_matrix(tr, q, sc), template.node_parents)
    world = placement_matrices(crowd)[:, None] @ world
    ibm = (np.asarray(crowd.inverse_bind, np.float64) if crowd.has_bodies
           else template.inverse_bind.astype(np.float64))
    return world[:, template.skin_joints] @ ibm


def bake_error(template: Template, baked: BakedClips, samples: int = 997) -> float:
    """Largest distance (m) between a vertex skinned from baked frames and from exact glTF
    sampling, over `samples` times spread through every clip."""
    from .skinning import global_matrices, joint_palette, linear_blend_skin, local_matrices

    worst = 0.0
    for ci, name in enumerate(baked.names):
        # Times off the frame grid, where interpolation differs most.
        t = (np.arange(samples) + 0.37) / samples * baked.duration[ci]
        n = len(t)
        crowd = Crowd(clip=np.full(n, ci), phase=t, speed=np.zeros(n),
                      position=np.zeros((n, 3)), heading=np.zeros(n))
        pal_baked = crowd_palette(template, baked, crowd, 0.0)
        exact = sample_clip(template, template.clip(name), t, loop=False)
        pal_exact = joint_palette(template, global_matrices(local_matrices(exact),
                                                            template.node_parents))
        pb, _ = linear_blend_skin(template.positions, template.normals, template.joints,
                                  template.weights, pal_baked)
        pe, _ = linear_blend_skin(template.positions, template.normals, template.joints,
                                  template.weights, pal_exact)
        worst = max(worst, float(np.linalg.norm(pb - pe, axis=-1).max()))
    return worst
