"""Property-based probes (hypothesis) of the three readers of untrusted input: the glTF reader,
the `--targets` JSON and the scene parser. Whatever a file holds, reading it either works or
raises the project's own error naming the file (a CrowdError) — never another exception.

Bounded so that `make test` stays quick: a fixed number of examples each, no deadline (the
machine is shared), derandomised so that a run is repeatable. A case that once failed is kept
below as an explicit example.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
import warnings
from pathlib import Path

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from test_gltf_io import Gltf

from crowd.errors import CrowdError
from crowd.exchange.gltf_io import GltfWarning, load
from crowd.scene.files import load_scene
from crowd.sizing.export import read_request

ROOT = Path(__file__).resolve().parents[1]
FUZZ = settings(max_examples=120, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])

# JSON values of every kind a hostile file could hold where a number, list or object belongs.
SCALARS = (st.none() | st.booleans() | st.integers(-2**70, 2**70)
           | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=8)
           | st.sampled_from([0, -1, 1, 2**31, 2**32 + 1, 1e308, -1e308, 1e-320, 0.5]))
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=5)
                      | st.dictionaries(st.text(max_size=6), inner, max_size=4), max_leaves=12)


def _paths(doc, prefix=()):
    """Every (path, value) inside a JSON document."""
    yield prefix, doc
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            yield from _paths(v, (*prefix, i))


def _replace(doc, path, value):
    out = copy.deepcopy(doc)
    node = out
    for k in path[:-1]:
        node = node[k]
    node[path[-1]] = value
    return out


def _loads_or_names(file: Path) -> None:
    """load(file) works, or raises a CrowdError that names the file."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GltfWarning)
        try:
            load(file)
        except CrowdError as exc:
            assert str(file) in str(exc)


GLTF = Gltf()
GLTF_PATHS = [p for p, _ in _paths(GLTF.doc) if p and p[0] != "buffers"]


@FUZZ
@given(st.sampled_from(GLTF_PATHS), VALUES)
@example(("accessors", 0, "count"), 2**32 + 1)
@example(("nodes", 2, "rotation"), [0, 0, 0, 0])
def test_a_gltf_with_any_field_replaced_reads_or_fails_cleanly(tmp_path, path, value):
    m = copy.copy(GLTF)
    m.doc = _replace(GLTF.doc, path, value)
    _loads_or_names(m.write(tmp_path))


@FUZZ
@given(st.binary(min_size=1, max_size=64), st.integers(0, 10**6))
def test_a_glb_with_bytes_overwritten_reads_or_fails_cleanly(tmp_path, junk, where):
    from crowd.exchange.gltf_io import save

    src = tmp_path / "src.glb"
    if not src.exists():
        save(load(GLTF.write(tmp_path)), src)
    data = bytearray(src.read_bytes())
    at = where % len(data)
    data[at:at + len(junk)] = junk
    bad = tmp_path / "bad.glb"
    bad.write_bytes(bytes(data))
    _loads_or_names(bad)


KEYS = ["body_height", "hip_girth", "waist_girth", "inside_leg", "terms", "sex", ""]


@FUZZ
@given(st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=10), VALUES, max_size=5)
       | VALUES)
@example({"body_height": 1e308})
@example({"body_height": 10**400})
@example({"body_height": -1700.0, "terms": "survey"})
def test_any_targets_json_reads_or_fails_cleanly(tmp_path, doc):
    path = tmp_path / "t.json"
    path.write_text(json.dumps(doc))
    try:
        request = read_request(str(path))
    except CrowdError as exc:
        assert str(path) in str(exc)
        return
    for values in request.values.values():
        assert all(math.isfinite(float(v)) and float(v) > 0 for v in values)


SMALL = (ROOT / "scenes" / "small.toml").read_text()
SCENE = tomllib.loads(SMALL)
SCENE_PATHS = [p for p, _ in _paths(SCENE) if len(p) >= 2]
TOML_VALUES = st.recursive(
    st.booleans() | st.integers(-2**63, 2**63 - 1) | st.floats() | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=4), max_leaves=8)


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") \
            if math.isinf(value) else repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return str(value)


def _scene_text(doc) -> str:
    return "\n".join(f"[{table}]\n" + "".join(f"{k} = {_toml(v)}\n" for k, v in body.items())
                     for table, body in doc.items())


@FUZZ
@given(st.sampled_from(SCENE_PATHS), TOML_VALUES)
@example(("motion", "weights"), [math.inf, 1.0])
@example(("layout", "lanes"), [[0.0, 0.0, 0.0, 0.0]])
def test_a_scene_with_any_field_replaced_reads_or_fails_cleanly(tmp_path, path, value):
    import shutil

    for name in ("mannequin_female.glb", "mannequin_male.glb"):
        if not (tmp_path / name).exists():
            shutil.copy(ROOT / "scenes" / name, tmp_path / name)
    file = tmp_path / "s.toml"
    file.write_text(_scene_text(_replace(SCENE, path, value)))
    try:
        load_scene(file)
    except CrowdError as exc:
        assert str(file) in str(exc)


def test_the_scene_writer_of_these_probes_writes_the_scene_back():
    assert tomllib.loads(_scene_text(SCENE)) == SCENE


@pytest.mark.parametrize("junk", [b"", b"glTF", b"glTF\x02\x00\x00\x00"])
def test_truncated_glbs_fail_cleanly(tmp_path, junk):
    bad = tmp_path / "t.glb"
    bad.write_bytes(junk)
    with pytest.raises(CrowdError, match="t.glb"):
        load(bad)
