"""The numpy skinning reference on the sample models in ../shared/models.

Needs ../shared (the Khronos samples and the MakeHuman bodies); skips with a reason without it.
"""

import base64
import warnings

import numpy as np
import pygltflib
import pytest

from conftest import MODELS, MODELS_MISSING
from crowd.exchange import gltf_io
from crowd.motion.skinning import pose_template
from crowd.transforms import quat_to_matrix

pytestmark = pytest.mark.skipif(not MODELS.is_dir(), reason=MODELS_MISSING)

FILES = ["khronos/SimpleSkin.gltf", "khronos/RiggedSimple.glb", "khronos/RiggedFigure.glb",
         "khronos/CesiumMan.glb", "makehuman/makehuman_female.glb",
         "makehuman/makehuman_male.glb"]


def load(rel):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the Cesium samples' weights need renormalising
        return gltf_io.load(MODELS / rel)


@pytest.mark.parametrize("rel", FILES)
def test_bind_pose_reproduces_rest_positions(rel):
    tpl = load(rel)
    posed = pose_template(tpl, None, [0.0])
    size = float(np.ptp(tpl.positions, axis=0).max())
    err = np.abs(posed.positions[0] - tpl.positions).max()
    assert err <= 1e-5 * size, f"{rel}: bind pose off by {err} (model size {size})"
    cos = np.sum(posed.normals[0] * tpl.normals, axis=-1)
    assert cos.min() > 1 - 1e-5


@pytest.mark.parametrize("rel", FILES)
def test_animation_is_continuous(rel):
    """Over each clip, no vertex jumps more between 1/240 s samples than a limb's plausible
    speed allows (10 m/s scaled to the model's size)."""
    tpl = load(rel)
    assert tpl.clips, f"{rel} has no animation"
    clip = tpl.clips[0]
    t = np.linspace(0.0, clip.duration, int(clip.duration * 240) + 1)
    posed = pose_template(tpl, clip.name, t, loop=False)
    size = float(np.ptp(tpl.positions, axis=0).max())
    step = np.linalg.norm(np.diff(posed.positions, axis=0), axis=-1).max()
    assert step < 10.0 * size / 1.8 / 240, f"{rel}: a vertex moves {step} in 1/240 s"
    assert np.isfinite(posed.positions).all()
    # The clip moves the body at all.
    assert np.abs(posed.positions - posed.positions[:1]).max() > 0.01 * size


def test_simple_skin_by_hand():
    """SimpleSkin: joint 0 at (0, 1, 0) stays put, joint 1 (same place) turns about +Z by the
    quaternions in the file. Each vertex is w0 * v + w1 * (R (v - c) + c), c = (0, 1, 0),
    computed here from the raw accessors with pygltflib, independently of crowd's loader."""
    path = MODELS / "khronos/SimpleSkin.gltf"
    g = pygltflib.GLTF2().load(str(path))

    def accessor(i):
        a = g.accessors[i]
        view = g.bufferViews[a.bufferView]
        raw = base64.b64decode(g.buffers[view.buffer].uri.split(",", 1)[1])
        dtype = {5126: np.float32, 5123: np.uint16}[a.componentType]
        width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}[a.type]
        start = (view.byteOffset or 0) + (a.byteOffset or 0)
        item = np.dtype(dtype).itemsize * width
        stride = view.byteStride or item  # joints and weights share one strided view here
        rows = [np.frombuffer(raw, dtype, width, start + k * stride) for k in range(a.count)]
        return np.stack(rows)

    attrs = g.meshes[0].primitives[0].attributes
    v = accessor(attrs.POSITION).astype(np.float64)
    w = accessor(attrs.WEIGHTS_0).astype(np.float64)
    jn = accessor(attrs.JOINTS_0)
    sampler = g.animations[0].samplers[0]
    times = accessor(sampler.input)[:, 0]
    quats = accessor(sampler.output).astype(np.float64)
    w1 = np.where(jn == 1, w, 0).sum(axis=1) / w.sum(axis=1)
    c = np.array([0.0, 1.0, 0.0])
    r = quat_to_matrix(quats)                                     # (K, 3, 3)
    expect = ((1 - w1)[None, :, None] * v[None]
              + w1[None, :, None] * (np.einsum("kij,vj->kvi", r, v - c) + c))
    got = pose_template(load("khronos/SimpleSkin.gltf"), "animation_0", times,
                        loop=False).positions
    np.testing.assert_allclose(got, expect, atol=1e-6)
    assert np.abs(expect - v).max() > 0.3  # the clip really bends it
