"""glTF loading and saving (crowd.exchange.gltf_io) and the mesh helpers it uses (crowd.mesh).

Two sources of files: the sample models in ../shared/models (facts from their ATTRIBUTION.txt),
and small skinned glTFs this file writes itself from arrays (`Gltf`), so that every refusal
and every encoding the samples lack (JOINTS_1, normalised weights, node matrices, sparse and
interleaved accessors, external buffers) is exercised.
"""

from __future__ import annotations

import base64
import copy
import json
import os
import urllib.parse
import warnings
from pathlib import Path

import numpy as np
import pygltflib
import pytest

from crowd.errors import GltfError
from crowd.exchange.gltf_io import (
    FLOAT,
    SHORT,
    UNSIGNED_BYTE,
    UNSIGNED_INT,
    UNSIGNED_SHORT,
    GltfWarning,
    load,
    save,
)
from crowd.mesh import vertex_normals, weld_map
from crowd.transforms import quat_from_axis_angle, quat_to_matrix, to_gltf, trs_matrix

DTYPE = {UNSIGNED_BYTE: "<u1", SHORT: "<i2", UNSIGNED_SHORT: "<u2", UNSIGNED_INT: "<u4",
         FLOAT: "<f4"}
F32 = 1e-6  # relative float32 round-off allowance on values of order 1


def _rotations_z(angles) -> np.ndarray:
    return quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), np.asarray(angles)).astype(np.float32)


class Gltf:
    """A small skinned glTF written by the test itself, to be broken on purpose.

    A vertical strip of 6 vertices and 4 triangles; nodes[0] carries the mesh and the skin,
    nodes[1] 'root' at the origin is the parent of nodes[2] 'tip' one metre up. Vertex weights
    blend root to tip with height. One LINEAR clip rotates the tip about +Z.
    """

    POSITIONS = np.array([[-0.5, 0, 0], [0.5, 0, 0], [-0.5, 1, 0], [0.5, 1, 0], [-0.5, 2, 0],
                          [0.5, 2, 0]], dtype=np.float32)
    TRIANGLES = np.array([[0, 1, 3], [0, 3, 2], [2, 3, 5], [2, 5, 4]])

    def __init__(self):
        self.bin = bytearray()
        self.doc: dict = {"asset": {"version": "2.0"}, "accessors": [], "bufferViews": []}
        v = len(self.POSITIONS)
        joints = np.tile([0, 1, 0, 0], (v, 1))
        up = self.POSITIONS[:, 1] / 2
        weights = np.stack([1 - up, up, 0 * up, 0 * up], axis=1)
        self.attributes = {"POSITION": self.add(self.POSITIONS, FLOAT, "VEC3"),
                           "JOINTS_0": self.add(joints, UNSIGNED_SHORT, "VEC4"),
                           "WEIGHTS_0": self.add(weights, FLOAT, "VEC4")}
        self.primitive = {"attributes": self.attributes,
                          "indices": self.add(self.TRIANGLES.reshape(-1), UNSIGNED_SHORT,
                                              "SCALAR")}
        inverse_bind = np.stack([np.eye(4), trs_matrix([0, -1, 0], [0, 0, 0, 1], [1, 1, 1])])
        self.doc.update({
            "scene": 0,
            "scenes": [{"nodes": [0, 1]}],
            "nodes": [{"mesh": 0, "skin": 0}, {"name": "root", "children": [2]},
                      {"name": "tip", "translation": [0.0, 1.0, 0.0]}],
            "meshes": [{"primitives": [self.primitive]}],
            "skins": [{"joints": [1, 2],
                       "inverseBindMatrices": self.add(to_gltf(inverse_bind), FLOAT, "MAT4")}],
            "animations": [{"samplers": [{
                "input": self.add(np.array([0.0, 0.5, 1.0]), FLOAT, "SCALAR"),
                "output": self.add(_rotations_z([0.0, 0.6, 0.0]), FLOAT, "VEC4")}],
                "channels": [{"sampler": 0, "target": {"node": 2, "path": "rotation"}}]}],
        })

    def add(self, array, ctype: int, atype: str, *, normalized: bool = False) -> int:
        """Append `array` as a tightly packed bufferView and an accessor -> accessor index."""
        raw = np.ascontiguousarray(array, dtype=DTYPE[ctype]).tobytes()
        self.doc["bufferViews"].append({"buffer": 0, "byteOffset": len(self.bin),
                                        "byteLength": len(raw)})
        self.bin += raw + b"\0" * (-len(raw) % 4)
        acc = {"bufferView": len(self.doc["bufferViews"]) - 1, "componentType": ctype,
               "count": len(array), "type": atype}
        if normalized:
            acc["normalized"] = True
        self.doc["accessors"].append(acc)
        return len(self.doc["accessors"]) - 1

    def accessor(self, attribute: str) -> dict:
        return self.doc["accessors"][self.attributes[attribute]]

    def write(self, folder: Path, name: str = "model.gltf", bin_name: str | None = None) -> Path:
        """Write the .gltf, its buffer as a data: URI or, with bin_name, a file beside it."""
        doc = copy.deepcopy(self.doc)
        data = bytes(self.bin)
        if bin_name is None:
            uri = "data:application/octet-stream;base64," + base64.b64encode(data).decode()
        else:
            (folder / bin_name).parent.mkdir(parents=True, exist_ok=True)
            (folder / bin_name).write_bytes(data)
            uri = urllib.parse.quote(bin_name)
        doc.setdefault("buffers", [{}])[0].update({"byteLength": len(data), "uri": uri})
        path = folder / name
        path.write_text(json.dumps(doc))
        return path


def _error(tmp_path: Path, model: Gltf, **kwargs) -> GltfError:
    path = model.write(tmp_path)
    with pytest.raises(GltfError) as info:
        load(path, **kwargs)
    assert str(path) in str(info.value)
    return info.value


def _rest_skin_matrices(t) -> np.ndarray:
    """(J, 4, 4) joint world (rest TRS, parents first) @ inverse bind."""
    local = trs_matrix(t.node_translations, t.node_rotations, t.node_scales)
    world = np.zeros_like(local)
    for i, parent in enumerate(t.node_parents):
        world[i] = local[i] if parent < 0 else world[parent] @ local[i]
    return world[t.skin_joints] @ t.inverse_bind


# --- the sample models ---------------------------------------------------------------------

# vertices, triangles, joints, kept nodes, clip duration (s), vertices whose weights are off 1
SAMPLES = {
    "khronos/SimpleSkin.gltf": (10, 8, 2, 2, 5.5, 0),
    "khronos/RiggedSimple.glb": (96, 188, 2, 4, 2.083333, 0),
    "khronos/RiggedFigure.glb": (370, 256, 19, 21, 1.25, 31),
    "khronos/CesiumMan.glb": (3273, 4672, 19, 21, 2.0, 210),
    "makehuman/makehuman_female.glb": (13380, 26756, 53, 53, 1.0, 0),
    "makehuman/makehuman_male.glb": (13380, 26756, 53, 53, 1.0, 0),
}


def _load_quietly(path: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GltfWarning)
        return load(path)


@pytest.mark.parametrize("name", list(SAMPLES))
def test_sample_counts_and_invariants(models_dir, name):
    vertices, triangles, joints, nodes, duration, _ = SAMPLES[name]
    t = _load_quietly(models_dir / name)
    assert (t.num_vertices, t.triangles.shape[0], t.num_joints, t.num_nodes) == \
        (vertices, triangles, joints, nodes)
    t.check()
    assert len(t.clips) == 1 and t.clips[0].duration == pytest.approx(duration, rel=F32)
    assert np.allclose(t.weights.sum(axis=1), 1.0, atol=F32)
    assert np.allclose(np.linalg.norm(t.normals, axis=1), 1.0, atol=F32)
    assert np.all(t.node_parents < np.arange(t.num_nodes))
    # These files are exported in their bind pose: every joint's rest world @ inverse bind is
    # one and the same rigid transform (identity, or the root node's axis change).
    skin = _rest_skin_matrices(t)
    assert np.abs(skin - skin[0]).max() < 1e-5


@pytest.mark.parametrize("name", [n for n, facts in SAMPLES.items() if facts[5]])
def test_unnormalised_weights_warn_once_or_fail_strict(models_dir, name):
    _, _, _, _, _, off = SAMPLES[name]
    with pytest.warns(GltfWarning) as record:
        load(models_dir / name)
    assert len(record) == 1
    message = str(record[0].message)
    assert f"{off} of {SAMPLES[name][0]} vertices" in message and "max |sum - 1|" in message
    with pytest.raises(GltfError) as info:
        load(models_dir / name, strict=True)
    assert info.value.field == "meshes[0].primitives[0].attributes.WEIGHTS_0"


@pytest.mark.parametrize("name", [n for n, facts in SAMPLES.items() if not facts[5]])
def test_normalised_samples_load_without_warning(models_dir, name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load(models_dir / name, strict=True)


def test_cesium_man_keeps_the_non_joint_root(models_dir):
    """CesiumMan's mesh is Z-up under a root node (a `matrix`) that turns it Y-up; the root is
    no joint but part of every joint's global transform, so it must be kept."""
    t = _load_quietly(models_dir / "khronos/CesiumMan.glb")
    roots = np.nonzero(t.node_parents == -1)[0]
    assert roots.tolist() == [0] and 0 not in t.skin_joints
    assert t.node_names == [""] * t.num_nodes  # these 2018 files carry no node names
    assert np.allclose(t.node_rotations[0], [-np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=F32)
    # The file binds a Z-up mesh; the rest pose turns it up as a whole, and the loader applies
    # that move, so the positions are the man standing along +Y, 1.5065 m tall ...
    assert np.ptp(t.positions[:, 1]) == pytest.approx(1.50655, abs=1e-4)
    # ... and skinning the rest pose changes nothing.
    np.testing.assert_allclose(_rest_skin_matrices(t), np.eye(4)[None].repeat(t.num_joints, 0),
                               atol=1e-5)


@pytest.mark.parametrize("name, height", [("makehuman/makehuman_male.glb", 1.7304),
                                          ("makehuman/makehuman_female.glb", 1.5898)])
def test_makehuman_facts(models_dir, name, height):
    t = load(models_dir / name)
    assert t.positions[:, 1].min() == pytest.approx(0.0, abs=1e-6)
    assert t.positions[:, 1].max() == pytest.approx(height, abs=1e-4)
    names = t.joint_names()
    assert names[:3] == ["Root", "pelvis", "thigh_l"]
    assert {"spine_01", "spine_03", "neck_01", "head", "hand_r", "ball_l"} <= set(names)
    assert t.clips[0].name == "walk_synthetic" and len(t.clips[0].channels) == 11
    assert t.clips[0].channels[0].times.shape == (31,)


@pytest.mark.parametrize("name", list(SAMPLES))
def test_sample_round_trip(models_dir, tmp_path, name):
    t = _load_quietly(models_dir / name)
    save(t, tmp_path / "out.glb")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        u = load(tmp_path / "out.glb", strict=True)
    _assert_same(t, u)
    # pygltflib is an independent reader: it must find the mesh and the spec's POSITION bounds.
    g = pygltflib.GLTF2().load(str(tmp_path / "out.glb"))
    position = g.accessors[g.meshes[0].primitives[0].attributes.POSITION]
    assert position.count == t.num_vertices
    assert np.array_equal(position.min, t.positions.min(axis=0).tolist())
    assert np.array_equal(position.max, t.positions.max(axis=0).tolist())
    assert len(g.binary_blob()) % 4 == 0
    # It wears a plain dielectric, not the spec's default (metallic 1: a dark silhouette).
    material = g.materials[g.meshes[0].primitives[0].material].pbrMetallicRoughness
    assert material.metallicFactor == 0.0 and 0.3 <= material.roughnessFactor <= 0.9
    assert min(material.baseColorFactor[:3]) > 0.3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.glb"]  # no temporary left


def _assert_same(t, u):
    for field in ("positions", "normals", "weights", "node_translations", "node_rotations",
                  "node_scales", "inverse_bind"):
        a, b = getattr(t, field), getattr(u, field)
        assert a.shape == b.shape and a.dtype == b.dtype, field
        assert np.allclose(a, b, rtol=F32, atol=F32), field
    for field in ("triangles", "joints", "node_parents", "skin_joints"):
        assert np.array_equal(getattr(t, field), getattr(u, field)), field
    assert u.node_names == t.node_names
    assert u.extras == t.extras
    assert [c.name for c in u.clips] == [c.name for c in t.clips]
    for ct, cu in zip(t.clips, u.clips, strict=True):
        for a, b in zip(ct.channels, cu.channels, strict=True):
            assert (a.node, a.path, a.interpolation) == (b.node, b.path, b.interpolation)
            assert np.array_equal(a.times, b.times) and np.array_equal(a.values, b.values)


# --- files written by the test -------------------------------------------------------------

def test_synthetic_model_loads(tmp_path):
    t = load(Gltf().write(tmp_path))
    assert t.node_names == ["root", "tip"] and t.node_parents.tolist() == [-1, 0]
    assert t.skin_joints.tolist() == [0, 1] and t.name == "model.gltf"
    assert np.array_equal(t.positions, Gltf.POSITIONS)
    assert np.array_equal(t.triangles, Gltf.TRIANGLES.astype(np.uint32))
    # A flat strip facing +Z, normals computed because the file has none.
    assert np.allclose(t.normals, [0, 0, 1])
    clip = t.clips[0]
    assert clip.name == "animation_0"
    (ch,) = clip.channels
    assert (ch.node, ch.path, ch.interpolation) == (1, "rotation", "LINEAR")
    assert ch.values.shape == (3, 4) and ch.times.tolist() == [0.0, 0.5, 1.0]


@pytest.mark.parametrize("q", [[0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 2.0], [0.0, 0.0, 0.5, 0.5]])
def test_a_node_rotation_that_is_no_unit_quaternion(tmp_path, q):
    m = Gltf()
    m.doc["nodes"][2]["rotation"] = q
    err = _error(tmp_path, m)
    assert err.field == "nodes[2].rotation" and "unit quaternion" in str(err)


def test_rotation_keys_that_are_no_unit_quaternions(tmp_path):
    m = Gltf()
    keys = _rotations_z([0.0, 0.6, 0.0])
    keys[1] *= 3.0
    m.doc["animations"][0]["samplers"][0]["output"] = m.add(keys, FLOAT, "VEC4")
    err = _error(tmp_path, m)
    assert err.field == "animations[0].samplers[0].output"
    assert "1 of 3 rotation keys" in str(err) and "key 1 has length 3" in str(err)
    keys[1] /= 3.0
    keys[1] *= 1.01                       # an exporter's rounding: normalised, accepted
    m.doc["animations"][0]["samplers"][0]["output"] = m.add(keys, FLOAT, "VEC4")
    load(m.write(tmp_path))


def test_a_large_data_uri_is_read_in_about_twice_its_size(tmp_path):
    """A .gltf whose buffer is a 30 MB data URI: its bytes are let go once decoded and the
    base64 is decoded a slice at a time into the result, so reading it peaks (tracemalloc)
    near twice the file, not four times (file, text, parsed URI, decoded copy) plus a
    buffer the size of MAX_FILE_BYTES."""
    import tracemalloc

    m = Gltf()
    m.bin += bytes(30 << 20)          # unused bytes after the model's, as padding
    path = m.write(tmp_path)
    size = path.stat().st_size
    tracemalloc.start()
    try:
        t = load(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert t.num_vertices == len(Gltf.POSITIONS)
    assert peak < 2.3 * size, f"{peak / size:.2f}x the file"


def test_bad_base64_in_a_data_uri(tmp_path):
    m = Gltf()
    path = m.write(tmp_path)
    doc = json.loads(path.read_text())
    uri = doc["buffers"][0]["uri"]
    doc["buffers"][0]["uri"] = uri[:-8] + "!!!!" + uri[-4:]
    path.write_text(json.dumps(doc))
    with pytest.raises(GltfError, match="not valid base64") as err:
        load(path)
    assert err.value.field == "buffers[0].uri"
    doc["buffers"][0]["uri"] = doc["buffers"][0]["uri"][:-1]      # not a multiple of 4
    path.write_text(json.dumps(doc))
    with pytest.raises(GltfError, match="multiple of 4"):
        load(path)


def test_no_skin(tmp_path):
    m = Gltf()
    del m.doc["nodes"][0]["skin"]
    assert _error(tmp_path, m).field == "nodes"
    del m.doc["skins"]
    err = _error(tmp_path, m)
    assert err.field == "skins" and "no skin" in str(err)


def test_non_triangle_primitive(tmp_path):
    m = Gltf()
    m.doc["meshes"][0]["primitives"].append(dict(m.primitive, mode=5))
    err = _error(tmp_path, m)
    assert err.field == "meshes[0].primitives[1].mode" and "TRIANGLE_STRIP" in str(err)


def test_accessor_past_its_buffer_view(tmp_path):
    m = Gltf()
    m.accessor("POSITION")["count"] = 7
    err = _error(tmp_path, m)
    assert err.field == f"accessors[{m.attributes['POSITION']}].count" and "need" in str(err)


def test_buffer_view_past_its_buffer(tmp_path):
    m = Gltf()
    m.doc["bufferViews"][0]["byteLength"] = 10**9
    err = _error(tmp_path, m)
    assert err.field == "bufferViews[0].byteLength" and "past the end" in str(err)


def test_buffer_shorter_than_declared(tmp_path):
    m = Gltf()
    path = m.write(tmp_path)
    doc = json.loads(path.read_text())
    doc["buffers"][0]["byteLength"] += 4
    path.write_text(json.dumps(doc))
    with pytest.raises(GltfError) as info:
        load(path)
    assert info.value.field == "buffers[0].byteLength"


def test_absurd_count_without_buffer_view(tmp_path):
    m = Gltf()
    del m.accessor("POSITION")["bufferView"]
    m.accessor("POSITION")["count"] = 10**12
    assert _error(tmp_path, m).field == f"accessors[{m.attributes['POSITION']}].count"


def test_joint_index_outside_the_skin(tmp_path):
    m = Gltf()
    m.attributes["JOINTS_0"] = m.add(np.tile([0, 2, 0, 0], (6, 1)), UNSIGNED_SHORT, "VEC4")
    err = _error(tmp_path, m)
    assert err.field == "meshes[0].primitives[0].attributes.JOINTS_0"
    assert "skins[0].joints has 2" in str(err)


@pytest.mark.parametrize("bad", [np.nan, -0.25])
def test_nan_or_negative_weight(tmp_path, bad):
    m = Gltf()
    weights = np.tile([0.5, 0.5, 0.0, 0.0], (6, 1))
    weights[4, 1] = bad
    m.attributes["WEIGHTS_0"] = m.add(weights, FLOAT, "VEC4")
    err = _error(tmp_path, m)
    assert err.field == "meshes[0].primitives[0].attributes.WEIGHTS_0" and "vertex 4" in str(err)


def test_vertex_with_all_weights_zero(tmp_path):
    m = Gltf()
    weights = np.tile([0.5, 0.5, 0.0, 0.0], (6, 1))
    weights[[2, 5]] = 0
    m.attributes["WEIGHTS_0"] = m.add(weights, FLOAT, "VEC4")
    err = _error(tmp_path, m)
    assert err.field == "meshes[0].primitives[0].attributes.WEIGHTS_0"
    assert "2 vertices" in str(err) and "first: vertex 2" in str(err)


def test_missing_attribute(tmp_path):
    m = Gltf()
    del m.attributes["JOINTS_0"]
    assert _error(tmp_path, m).field == "meshes[0].primitives[0].attributes.JOINTS_0"


def test_unknown_or_wrong_accessor_type(tmp_path):
    m = Gltf()
    m.accessor("POSITION")["type"] = "VEC5"
    err = _error(tmp_path, m)
    assert err.field == f"accessors[{m.attributes['POSITION']}].type" and "'VEC5'" in str(err)
    m.accessor("POSITION")["type"] = "VEC2"
    err = _error(tmp_path, m)
    assert err.field.endswith(".type") and "POSITION needs VEC3" in str(err)
    m.accessor("POSITION")["type"] = "VEC3"
    m.accessor("WEIGHTS_0")["componentType"] = UNSIGNED_SHORT  # u16 weights must be normalised
    err = _error(tmp_path, m)
    assert err.field == f"accessors[{m.attributes['WEIGHTS_0']}].componentType"
    assert "normalised unsigned short" in str(err)


@pytest.mark.parametrize("uri", ["../model.bin", "sub/../../model.bin", "%2E%2E/model.bin",
                                 "/etc/passwd", "file:///etc/passwd", "http://example.com/a.bin",
                                 "//example.com/a.bin", "C:/a.bin"])
def test_uri_outside_the_folder_is_refused(tmp_path, uri):
    m = Gltf()
    (tmp_path / "model.bin").write_bytes(bytes(m.bin))
    inner = tmp_path / "inner"
    inner.mkdir()
    path = m.write(inner)
    doc = json.loads(path.read_text())
    doc["buffers"][0]["uri"] = uri
    path.write_text(json.dumps(doc))
    with pytest.raises(GltfError) as info:
        load(path)
    assert info.value.field == "buffers[0].uri"


def test_symlink_out_of_the_folder_is_refused(tmp_path):
    m = Gltf()
    (tmp_path / "outside.bin").write_bytes(bytes(m.bin))
    inner = tmp_path / "inner"
    inner.mkdir()
    m.write(inner, bin_name="model.bin")
    (inner / "model.bin").unlink()
    os.symlink(tmp_path / "outside.bin", inner / "model.bin")
    with pytest.raises(GltfError) as info:
        load(inner / "model.gltf")
    assert info.value.field == "buffers[0].uri" and "symbolic link" in str(info.value)


@pytest.mark.parametrize("bin_name", ["model.bin", "data/my model.bin"])
def test_external_buffer_beside_the_file(tmp_path, bin_name):
    path = Gltf().write(tmp_path, bin_name=bin_name)
    assert "base64" not in path.read_text()
    t = load(path)
    assert np.array_equal(t.positions, Gltf.POSITIONS)


def test_required_extension_is_refused(tmp_path):
    m = Gltf()
    m.doc["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    assert _error(tmp_path, m).field == "extensionsRequired"


def test_glb_container_is_checked(tmp_path):
    t = load(Gltf().write(tmp_path))
    save(t, tmp_path / "a.glb")
    data = (tmp_path / "a.glb").read_bytes()
    (tmp_path / "cut.glb").write_bytes(data[:-8])
    with pytest.raises(GltfError) as info:
        load(tmp_path / "cut.glb")
    assert info.value.field == "GLB header" and "declares" in str(info.value)


def test_weights_off_one_warn_with_count_and_size(tmp_path):
    m = Gltf()
    weights = np.tile([0.5, 0.5, 0.0, 0.0], (6, 1))
    weights[1] = [0.3, 0.3, 0.0, 0.0]
    weights[3] = [0.6, 0.5, 0.0, 0.0]
    m.attributes["WEIGHTS_0"] = m.add(weights, FLOAT, "VEC4")
    path = m.write(tmp_path)
    with pytest.warns(GltfWarning, match=r"2 of 6 vertices .* = 0\.4\)"):
        t = load(path)
    assert np.allclose(t.weights[1], [0.5, 0.5, 0, 0]) and np.allclose(t.weights.sum(1), 1)
    with pytest.raises(GltfError, match="do not sum to 1"):
        load(path, strict=True)


def test_second_influence_set_folds_into_the_four_largest(tmp_path):
    m = Gltf()
    m.doc["skins"][0]["joints"] = [1, 2, 3, 4, 5, 6, 7, 8]
    m.doc["nodes"][2]["children"] = [3, 4, 5, 6, 7, 8]
    m.doc["nodes"] += [{"name": f"j{k}"} for k in range(3, 9)]
    del m.doc["skins"][0]["inverseBindMatrices"]
    j0 = np.tile([0, 1, 2, 3], (6, 1))
    j1 = np.tile([4, 5, 6, 7], (6, 1))
    w0 = np.tile([0.05, 0.30, 0.00, 0.10], (6, 1))
    w1 = np.tile([0.15, 0.02, 0.28, 0.10], (6, 1))  # ties at 0.10: the first set's comes first
    m.attributes.update(JOINTS_0=m.add(j0, UNSIGNED_BYTE, "VEC4"),
                        WEIGHTS_0=m.add(w0, FLOAT, "VEC4"),
                        JOINTS_1=m.add(j1, UNSIGNED_SHORT, "VEC4"),
                        WEIGHTS_1=m.add(w1, FLOAT, "VEC4"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the weights sum to 1 before folding: no warning
        t = load(m.write(tmp_path))
    assert t.joints.dtype == np.uint16
    assert np.array_equal(t.joints, np.tile([1, 6, 4, 3], (6, 1)))
    assert np.allclose(t.weights, np.tile([0.30, 0.28, 0.15, 0.10], (6, 1)) / 0.83, atol=F32)
    # No inverseBindMatrices: identity for every joint, as the spec says.
    assert np.array_equal(t.inverse_bind, np.tile(np.eye(4, dtype=np.float32), (8, 1, 1)))


def test_unpaired_influence_set(tmp_path):
    m = Gltf()
    m.attributes["JOINTS_1"] = m.attributes["JOINTS_0"]
    assert _error(tmp_path, m).field == "meshes[0].primitives[0].attributes.WEIGHTS_1"


@pytest.mark.parametrize("ctype, scale", [(UNSIGNED_BYTE, 255), (UNSIGNED_SHORT, 65535)])
def test_normalised_integer_weights(tmp_path, ctype, scale):
    m = Gltf()
    quanta = np.tile([scale - scale // 3, scale // 3, 0, 0], (6, 1))
    m.attributes["WEIGHTS_0"] = m.add(quanta, ctype, "VEC4", normalized=True)
    m.attributes["JOINTS_0"] = m.add(np.tile([1, 0, 0, 0], (6, 1)), UNSIGNED_BYTE, "VEC4")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t = load(m.write(tmp_path), strict=True)
    assert np.allclose(t.weights, quanta / scale, atol=F32)
    assert t.joints[:, 0].tolist() == [1] * 6


def test_node_matrix_is_decomposed(tmp_path):
    m = Gltf()
    q = quat_from_axis_angle(np.array([1.0, 2.0, -0.5]), 0.7)
    tip = trs_matrix([0.1, 1.0, -0.2], q, [1.0, 2.0, 0.5])
    m.doc["nodes"][2] = {"name": "tip", "matrix": to_gltf(tip).tolist()}
    t = load(m.write(tmp_path))
    assert np.allclose(t.node_translations[1], [0.1, 1.0, -0.2], atol=F32)
    assert np.allclose(t.node_scales[1], [1.0, 2.0, 0.5], atol=F32)
    assert np.allclose(quat_to_matrix(t.node_rotations[1]), quat_to_matrix(q), atol=F32)
    shear = np.eye(4)
    shear[0, 1] = 0.5
    m.doc["nodes"][2]["matrix"] = to_gltf(shear).tolist()
    assert _error(tmp_path, m).field == "nodes[2].matrix"
    m.doc["nodes"][2] = {"matrix": to_gltf(np.eye(4)).tolist(), "translation": [0, 1, 0]}
    assert _error(tmp_path, m).field == "nodes[2].matrix"


def test_interleaved_strided_accessors(tmp_path):
    m = Gltf()
    normals = np.tile(np.float32([0, 0, 1]), (6, 1))
    interleaved = np.concatenate([Gltf.POSITIONS, normals], axis=1)  # (6, 6): 24-byte stride
    m.attributes["POSITION"] = m.add(interleaved, FLOAT, "VEC3")
    view = m.accessor("POSITION")["bufferView"]
    m.doc["bufferViews"][view]["byteStride"] = 24
    m.attributes["NORMAL"] = len(m.doc["accessors"])
    m.doc["accessors"].append({"bufferView": view, "byteOffset": 12, "componentType": FLOAT,
                               "count": 6, "type": "VEC3"})
    t = load(m.write(tmp_path))
    assert np.array_equal(t.positions, Gltf.POSITIONS) and np.array_equal(t.normals, normals)
    m.doc["bufferViews"][view]["byteStride"] = 8  # shorter than a VEC3 of floats
    assert _error(tmp_path, m).field == f"bufferViews[{view}].byteStride"


def test_sparse_accessor(tmp_path):
    m = Gltf()
    moved = np.float32([[-0.5, 0.0, 0.25], [0.5, 2.0, 0.25]])
    acc = m.accessor("POSITION")
    acc["sparse"] = {"count": 2,
                     "indices": {"bufferView": m.doc["accessors"][m.add(np.array([0, 5]),
                                                                         UNSIGNED_SHORT,
                                                                         "SCALAR")]["bufferView"],
                                 "componentType": UNSIGNED_SHORT},
                     "values": {"bufferView": m.doc["accessors"][m.add(moved, FLOAT, "VEC3")]
                                ["bufferView"]}}
    t = load(m.write(tmp_path))
    expect = Gltf.POSITIONS.copy()
    expect[[0, 5]] = moved
    assert np.array_equal(t.positions, expect)
    acc["sparse"]["count"] = 7
    assert _error(tmp_path, m).field == f"accessors[{m.attributes['POSITION']}].sparse.count"


def test_primitives_and_meshes_of_one_skin_merge(tmp_path):
    m = Gltf()
    flat = {k: v for k, v in m.primitive.items() if k != "indices"}  # non-indexed: 2 triangles
    m.doc["meshes"][0]["primitives"].append(flat)
    m.doc["meshes"].append({"primitives": [m.primitive]})
    m.doc["nodes"].append({"mesh": 1, "skin": 0, "translation": [5.0, 0.0, 0.0]})
    m.doc["skins"].append({"joints": [1]})
    m.doc["meshes"].append({"primitives": [m.primitive]})
    m.doc["nodes"].append({"mesh": 2, "skin": 1})  # another skin: left out
    t = load(m.write(tmp_path))
    assert t.num_vertices == 18 and t.num_joints == 2
    assert np.array_equal(t.triangles[:4], Gltf.TRIANGLES)
    assert t.triangles[4:6].tolist() == [[6, 7, 8], [9, 10, 11]]
    assert np.array_equal(t.triangles[6:], Gltf.TRIANGLES + 12)
    # The skinned mesh node's translation is ignored (glTF spec).
    assert np.array_equal(t.positions[12:], Gltf.POSITIONS)


def test_hierarchy_is_reordered_parents_first(tmp_path):
    m = Gltf()
    # File order: mesh node, tip, an unused node, a non-joint group, root (parent listed last).
    m.doc["nodes"] = [{"mesh": 0, "skin": 0}, {"name": "tip", "translation": [0.0, 1.0, 0.0]},
                      {"name": "unused"}, {"name": "group", "children": [4]},
                      {"name": "root", "children": [1]}]
    m.doc["skins"][0]["joints"] = [4, 1]
    m.doc["animations"][0]["channels"][0]["target"]["node"] = 1
    m.doc["animations"][0]["channels"].append({"sampler": 0,
                                               "target": {"node": 2, "path": "rotation"}})
    t = load(m.write(tmp_path))
    assert t.node_names == ["group", "root", "tip"]
    assert t.node_parents.tolist() == [-1, 0, 1]
    assert t.skin_joints.tolist() == [1, 2]
    (ch,) = t.clips[0].channels  # the channel on the dropped node is gone
    assert ch.node == 2
    m.doc["nodes"][1]["children"] = [3]  # tip -> group -> root -> tip
    assert _error(tmp_path, m).field.endswith(".children")


def test_animation_paths_and_interpolations(tmp_path):
    m = Gltf()
    times = m.add(np.array([0.25, 1.0]), FLOAT, "SCALAR")
    cubic = np.arange(2 * 3 * 3, dtype=np.float32).reshape(6, 3)
    m.doc["animations"].append({"name": "hop", "samplers": [
        {"input": times, "output": m.add(cubic, FLOAT, "VEC3"), "interpolation": "CUBICSPLINE"},
        {"input": times, "output": m.add(np.float32([[1, 1, 1], [2, 2, 2]]), FLOAT, "VEC3"),
         "interpolation": "STEP"},
        {"input": times, "output": m.add(np.float32([0, 1]), FLOAT, "SCALAR")},
        {"input": times, "output": m.add(np.int16([[0, 0, 0, 32767], [0, 0, 32767, 0]]), SHORT,
                                         "VEC4", normalized=True)},
    ], "channels": [
        {"sampler": 0, "target": {"node": 1, "path": "translation"}},
        {"sampler": 1, "target": {"node": 2, "path": "scale"}},
        {"sampler": 2, "target": {"node": 2, "path": "weights"}},
        {"sampler": 3, "target": {"node": 1, "path": "rotation"}},
    ]})
    path = m.write(tmp_path)
    with pytest.warns(GltfWarning, match=r"ignored 1 animation channel\(s\) on morph-target"):
        t = load(path)
    hop = t.clip("hop")
    translation, scale, rotation = hop.channels
    assert translation.interpolation == "CUBICSPLINE" and translation.values.shape == (2, 3, 3)
    assert np.array_equal(translation.values.reshape(6, 3), cubic)
    assert translation.times.tolist() == [0.25, 1.0]  # kept as in the file, not shifted to 0
    assert scale.interpolation == "STEP" and scale.values.shape == (2, 3)
    assert np.allclose(rotation.values, [[0, 0, 0, 1], [0, 0, 1, 0]])
    m.doc["animations"][1]["samplers"][0]["output"] = m.add(cubic[:4], FLOAT, "VEC3")
    assert _error(tmp_path, m).field == "animations[1].samplers[0].output"


def test_save_round_trips_a_synthetic_model_with_extras(tmp_path):
    t = load(Gltf().write(tmp_path))
    t.extras = {"generator": {"height_mm": 1750, "seed": 7}}
    save(t, tmp_path / "a.glb")
    u = load(tmp_path / "a.glb")
    _assert_same(t, u)
    assert u.extras == {"generator": {"height_mm": 1750, "seed": 7}}


def test_failed_save_leaves_the_old_file(tmp_path):
    t = load(Gltf().write(tmp_path))
    save(t, tmp_path / "a.glb")
    before = (tmp_path / "a.glb").read_bytes()
    t.extras = {"not json": object()}
    with pytest.raises(ValueError, match="extras"):
        save(t, tmp_path / "a.glb")
    assert (tmp_path / "a.glb").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.glb", "model.gltf"]
    with pytest.raises(ValueError, match=r"\.glb"):
        save(t, tmp_path / "a.gltf")


def _paths(obj, prefix=()):
    """Every key/index path into a JSON value, parents before children."""
    if isinstance(obj, dict):
        items = obj.items()
    else:
        items = enumerate(obj) if isinstance(obj, list) else ()
    for key, value in items:
        yield prefix + (key,)
        yield from _paths(value, prefix + (key,))


def test_any_wrongly_typed_field_is_a_gltf_error(tmp_path):
    """Untrusted input: whatever one JSON value is replaced by, load returns or raises
    GltfError, never a TypeError/IndexError from deep inside."""
    doc = json.loads(Gltf().write(tmp_path).read_text())
    path = tmp_path / "fuzz.gltf"
    wrong = [None, "x", -1, 2**40, 0.5, True, [0], {"a": 1}]
    for where in _paths(doc):
        for value in wrong:
            changed = copy.deepcopy(doc)
            parent = changed
            for key in where[:-1]:
                parent = parent[key]
            parent[where[-1]] = value
            path.write_text(json.dumps(changed))
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", GltfWarning)
                try:
                    load(path)
                except GltfError:
                    pass


# --- crowd.mesh ----------------------------------------------------------------------------

def _split_cube(tilt: float) -> tuple[np.ndarray, np.ndarray]:
    """A unit cube with every face's 4 corners its own vertices (24 vertices, 12 triangles, as
    an exporter writes a cube with hard edges), rotated by an odd angle about an odd axis."""
    corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4],
             [1, 5, 7, 3]]  # counter-clockwise seen from outside
    positions = corners[np.array(quads).reshape(-1)]
    tris = np.array([[4 * f, 4 * f + 1, 4 * f + 2] for f in range(6)]
                    + [[4 * f, 4 * f + 2, 4 * f + 3] for f in range(6)])
    rot = quat_to_matrix(quat_from_axis_angle(np.array([0.3, -0.8, 0.5]), tilt))
    return positions @ rot.T + np.array([0.2, 1.1, -0.7]), tris


def test_weld_map_groups_seam_copies():
    positions, _ = _split_cube(0.37)
    rep = weld_map(positions)
    assert rep.shape == (24,) and len(np.unique(rep)) == 8
    assert np.array_equal(rep[rep], rep) and np.all(rep <= np.arange(24))
    same = np.linalg.norm(positions[:, None] - positions[None], axis=-1) < 1e-9
    assert np.array_equal(rep[:, None] == rep[None], same)


def test_weld_map_joins_a_pair_that_straddles_a_cell_boundary():
    diag = np.sqrt(3.0)
    cell = 2 * 1e-6 * diag  # weld_map's grid for tol = 1e-6 on the unit cube
    edge = 7 * cell  # a cell boundary of the unshifted grid
    pair = np.array([[edge - 0.2 * cell, 0.5, 0.5], [edge + 0.2 * cell, 0.5, 0.5]])
    positions = np.vstack([[0, 0, 0], [1, 1, 1], pair])
    assert weld_map(positions, 1e-6).tolist() == [0, 1, 2, 2]
    far = pair + np.array([[0, 0, 0], [3 * cell, 0, 0]])
    assert weld_map(np.vstack([[0, 0, 0], [1, 1, 1], far]), 1e-6).tolist() == [0, 1, 2, 3]


def test_weld_map_at_a_tolerance_finer_than_an_integer_per_cell():
    """Below tol ~ 1e-7 the cells of a grid outnumber int64 and weld_map sorts (V, 3) keys
    instead: the same groups."""
    positions, _ = _split_cube(0.37)
    coarse = weld_map(positions)
    assert np.array_equal(weld_map(positions, 1e-9), coarse)
    copies = np.nonzero(coarse == coarse[1])[0]
    assert copies.size > 1
    moved = positions.copy()
    moved[1] += 1e-7                      # apart at tol 1e-9, together at the default tol
    assert (weld_map(moved, 1e-9)[copies[copies != 1]] != 1).all()
    assert np.array_equal(weld_map(moved), coarse)


def test_vertex_normals_are_welded_and_area_weighted():
    positions, tris = _split_cube(0.37)
    n = vertex_normals(positions, tris)
    assert n.shape == (24, 3) and n.dtype == np.float32
    # Brute force: sum the cross products of every triangle with a corner at the same point.
    expect = np.zeros((24, 3))
    for i, p in enumerate(positions):
        for tri in tris:
            a, b, c = positions[tri]
            if np.min(np.linalg.norm(positions[tri] - p, axis=1)) < 1e-9:
                expect[i] += np.cross(b - a, c - a)
    expect /= np.linalg.norm(expect, axis=1, keepdims=True)
    assert np.allclose(n, expect, atol=F32)
    assert np.allclose(n, n[weld_map(positions)], atol=F32)  # seam copies agree
    outward = positions - positions.mean(axis=0)
    assert np.all(np.sum(n * outward, axis=1) > 0.5 * np.linalg.norm(outward, axis=1))
    lonely = vertex_normals(np.vstack([positions, [[9, 9, 9]]]), tris)
    assert np.array_equal(lonely[-1], [0, 1, 0])


def test_file_normals_are_kept_and_renormalised(tmp_path):
    m = Gltf()
    normals = np.tile(np.float32([0, 0, 2]), (6, 1))
    normals[2] = 0  # unusable: replaced by the computed normal
    normals[3] = [0, 3, 4]
    m.attributes["NORMAL"] = m.add(normals, FLOAT, "VEC3")
    t = load(m.write(tmp_path))
    expect = np.tile([0, 0, 1.0], (6, 1))
    expect[3] = [0, 0.6, 0.8]
    assert np.allclose(t.normals, expect, atol=F32)



def test_shipped_mannequins_read_back_with_pygltflib():
    """Another reader agrees with ours on what the shipped mannequin files hold."""
    import pygltflib

    from crowd.exchange.resources import scenes_dir

    for name in ("mannequin_female.glb", "mannequin_male_tpose.glb"):
        ours = load(scenes_dir() / name)
        g = pygltflib.GLTF2().load(str(scenes_dir() / name))
        prim = g.meshes[0].primitives[0]
        assert g.accessors[prim.attributes.POSITION].count == ours.num_vertices
        assert g.accessors[prim.indices].count == ours.triangles.size
        assert len(g.skins[0].joints) == ours.num_joints
        assert sorted(a.name for a in g.animations) == sorted(c.name for c in ours.clips)


def _raw_channel(path, clip_name, node):
    """(times, values) of a node's translation channel as pygltflib reads the file."""
    g = pygltflib.GLTF2().load(str(path))
    blob = g.binary_blob()

    def read(index, width):
        acc = g.accessors[index]
        view = g.bufferViews[acc.bufferView]
        start = (view.byteOffset or 0) + (acc.byteOffset or 0)
        return np.frombuffer(blob, np.float32, acc.count * width, start).reshape(acc.count,
                                                                                width)

    anim = next(a for a in g.animations if a.name == clip_name)
    ch = next(c for c in anim.channels if c.target.node == node and c.target.path ==
              "translation")
    sampler = anim.samplers[ch.sampler]
    return read(sampler.input, 1)[:, 0], read(sampler.output, 3), anim.extras


def test_a_walk_is_written_to_loop_in_place_and_read_back_with_its_stride(tmp_path):
    """glTF players loop clips: a walk's root motion would jump the walker back a stride
    each loop. Written, the root's translation ends where it starts (pygltflib reads it so)
    and the stride rides in the animation's extras; read by us, the clip is the template's
    again (the crowd walks on). With root_motion=True the file keeps it as it is."""
    from crowd.exchange.resources import default_template_path
    from crowd.motion.pose import bake_clips, root_motion_node

    t = load(default_template_path("female"))
    walk = t.clip("walk")
    root = root_motion_node(t, walk)
    stride = bake_clips(t, ["walk"]).stride[0]
    assert np.linalg.norm(stride) > 0.5
    save(t, tmp_path / "a.glb")
    times, values, extras = _raw_channel(tmp_path / "a.glb", "walk", root)
    np.testing.assert_allclose(values[-1], values[0], atol=1e-6)
    np.testing.assert_allclose(extras["crowd_root_motion"]["stride"], stride, atol=1e-6)
    assert extras["crowd_root_motion"]["node"] == root
    u = load(tmp_path / "a.glb")
    mine = next(c for c in walk.channels if c.node == root and c.path == "translation")
    back = next(c for c in u.clip("walk").channels if c.node == root and c.path ==
                "translation")
    np.testing.assert_allclose(back.values, mine.values, atol=2e-6)
    np.testing.assert_allclose(bake_clips(u, ["walk"]).stride[0], stride, atol=2e-6)
    idle = next(a for a in pygltflib.GLTF2().load(str(tmp_path / "a.glb")).animations
                if a.name == "idle")
    assert not idle.extras                       # a clip in place carries nothing
    save(t, tmp_path / "b.glb", root_motion=True)
    times, values, extras = _raw_channel(tmp_path / "b.glb", "walk", root)
    np.testing.assert_allclose(values[-1] - values[0], stride, atol=1e-6)
    assert not extras


@pytest.mark.parametrize("motion", [{"node": 99, "stride": [1, 0, 0]}, {"node": 1},
                                    {"node": 1, "stride": [1e9, 0, 0]}, "fast"])
def test_root_motion_extras_that_cannot_be_put_back(tmp_path, motion):
    m = Gltf()
    m.doc["animations"][0]["extras"] = {"crowd_root_motion": motion}
    err = _error(tmp_path, m)
    assert err.field.startswith("animations[0].extras.crowd_root_motion")


def _glb_parts(path):
    data = path.read_bytes()
    n = int.from_bytes(data[12:16], "little")
    return json.loads(data[20:20 + n]), bytearray(data[20 + n + 8:])


def _glb(path, doc, blob):
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    blob = bytes(blob) + b"\0" * (-len(blob) % 4)
    body = (len(text).to_bytes(4, "little") + b"JSON" + text
            + len(blob).to_bytes(4, "little") + b"BIN\0" + blob)
    path.write_bytes(b"glTF" + (2).to_bytes(4, "little") + (12 + len(body)).to_bytes(4, "little")
                     + body)
    return path


def test_a_quantized_template_reads_as_the_original(tmp_path):
    """KHR_mesh_quantization as glTF optimisers write it for a skinned mesh: positions as
    normalised unsigned shorts over the body's box, the dequantization folded into the
    inverse binds. Read, the body is where the float original has it (within one step of
    the quantization grid) and skins the same."""
    from crowd.exchange.resources import default_template_path
    from crowd.motion.skinning import pose_template
    from crowd.transforms import trs_matrix

    t = load(default_template_path("female"))
    lo, hi = t.positions.min(axis=0).astype(np.float64), t.positions.max(axis=0)
    extent = hi - lo
    q = np.round((t.positions - lo) / extent * 65535).astype(np.uint16)
    d = trs_matrix(lo, np.array([0.0, 0.0, 0.0, 1.0]), extent)     # unit box -> metres
    u = copy.copy(t)
    u.positions = (q / 65535.0).astype(np.float32)
    u.inverse_bind = (t.inverse_bind.astype(np.float64) @ d).astype(np.float32)
    save(u, tmp_path / "f.glb")
    doc, blob = _glb_parts(tmp_path / "f.glb")
    start = len(blob)
    blob += q.tobytes() + b"\0" * (-q.nbytes % 4)
    doc["bufferViews"].append({"buffer": 0, "byteOffset": start, "byteLength": q.nbytes,
                               "target": 34962})
    prim = doc["meshes"][0]["primitives"][0]
    prim["attributes"]["POSITION"] = len(doc["accessors"])
    doc["accessors"].append({"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5123,
                             "normalized": True, "count": int(q.shape[0]), "type": "VEC3",
                             "min": q.min(axis=0).tolist(), "max": q.max(axis=0).tolist()})
    doc["buffers"][0]["byteLength"] = len(blob) + (-len(blob) % 4)
    plain = dict(doc)
    doc["extensionsUsed"] = doc["extensionsRequired"] = ["KHR_mesh_quantization"]
    got = load(_glb(tmp_path / "q.glb", doc, blob))
    step = float(extent.max()) / 65535
    assert np.abs(got.positions - t.positions).max() <= step
    a = pose_template(t, "walk", np.array([0.4])).positions
    b = pose_template(got, "walk", np.array([0.4])).positions
    assert np.abs(a - b).max() <= 2 * step
    with pytest.raises(GltfError, match="POSITION needs float; got normalised unsigned short"):
        load(_glb(tmp_path / "p.glb", plain, blob))      # integers without the extension
