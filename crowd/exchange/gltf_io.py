"""glTF 2.0 skinned characters in and out: `load` a .glb/.gltf into a Template, `save` a .glb.

Files are untrusted input. The GLB container and the buffers are read here rather than by
pygltflib, whose reader neither bounds-checks GLB chunks nor restricts buffer URIs: only data:
URIs and files inside the glTF file's folder are read (no network, no `..`, no symbolic link
out of the folder), and every byte range an accessor names is checked against the bytes that
are really there before an array is made. The JSON is read as plain dicts and each field used
is type-checked, so a bad file raises GltfError naming the file, the glTF field
(``meshes[0].primitives[1].mode``) and what was expected, instead of an IndexError deep inside.
"""

from __future__ import annotations

import base64
import binascii
import contextlib
import heapq
import json
import os
import struct
import urllib.parse
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from crowd import __version__
from crowd.errors import GltfError
from crowd.exchange.io_util import atomic_write_bytes, read_regular
from crowd.mesh import vertex_normals
from crowd.motion.animation import rest_pose
from crowd.motion.pose import STILL_STRIDE, root_motion_node
from crowd.motion.skinning import cofactor3, global_matrices, local_matrices
from crowd.template import INTERPOLATIONS, PATH_WIDTH, PATHS, Channel, Clip, Template
from crowd.transforms import decompose_trs, from_gltf, to_gltf, transform_points, trs_matrix

# How far from 1 a rotation's length may be (the spec asks for unit quaternions; exporters
# and normalised-integer keys are off by up to ~1e-2): it is normalised, anything else refused.
UNIT_QUATERNION_TOL = 0.05
# What a written avatar wears: without a material glTF players use metallic 1, roughness 1,
# a dark flat silhouette under image-based light. A plain dielectric of a light skin tone
# (linear base colour), as rough as skin looks.
SKIN_MATERIAL = {"name": "skin", "pbrMetallicRoughness": {
    "baseColorFactor": [0.80, 0.58, 0.47, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.6}}
ROOT_MOTION_EXTRA = "crowd_root_motion"  # an animation's extras: the stride taken out of it
MAX_FILE_BYTES = 1 << 30  # bytes; a .glb, .gltf or .bin file larger than this is refused unread
MAX_ELEMENTS = 1 << 26  # elements of an accessor with no bufferView (zeros plus sparse values)
WEIGHT_SUM_TOL = 1e-5  # |sum of a vertex's weights - 1| above which it counts as unnormalised
MATRIX_TOL = 1e-5  # residual of a node matrix re-built from its TRS, relative to its largest entry
MAX_METRES = 1e4  # a node's rest translation farther than this from its parent is not a body's
MIN_SCALE = 1e-6  # a node scale axis smaller than this (or larger than its inverse) is singular
REST_BAKE_TOL = 1e-5  # how far joints' rest-world @ inverse-bind may differ and still be one move

BYTE, UNSIGNED_BYTE, SHORT, UNSIGNED_SHORT, UNSIGNED_INT, FLOAT = 5120, 5121, 5122, 5123, 5125, 5126
ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963
TRIANGLES = 4

_DTYPES = {BYTE: "<i1", UNSIGNED_BYTE: "<u1", SHORT: "<i2", UNSIGNED_SHORT: "<u2",
           UNSIGNED_INT: "<u4", FLOAT: "<f4"}
_COMPONENT_NAMES = {BYTE: "byte", UNSIGNED_BYTE: "unsigned byte", SHORT: "short",
                    UNSIGNED_SHORT: "unsigned short", UNSIGNED_INT: "unsigned int", FLOAT: "float"}
# MAT2/MAT3 of 1- and 2-byte components have padded columns; no accessor read here is of those
# types, so they are recognised (for the message) but never laid out.
_WIDTHS = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_MODE_NAMES = ["POINTS", "LINES", "LINE_LOOP", "LINE_STRIP", "TRIANGLES", "TRIANGLE_STRIP",
               "TRIANGLE_FAN"]

# Allowed (componentType, normalized) pairs for each use, from the glTF 2.0 specification.
_FLOAT = {(FLOAT, False)}
_INDEX = {(UNSIGNED_BYTE, False), (UNSIGNED_SHORT, False), (UNSIGNED_INT, False)}
_JOINT = {(UNSIGNED_BYTE, False), (UNSIGNED_SHORT, False)}
_WEIGHT = {(FLOAT, False), (UNSIGNED_BYTE, True), (UNSIGNED_SHORT, True)}
_ROTATION = {(FLOAT, False), (BYTE, True), (UNSIGNED_BYTE, True), (SHORT, True),
             (UNSIGNED_SHORT, True)}
# KHR_mesh_quantization (what glTF optimisers such as gltf-transform's `quantize` write):
# integer positions, normalised or not, and normalised integer normals. A skinned mesh's
# dequantization rides in its inverse binds, which `_bake_rest_transform` then takes out.
QUANTIZATION = "KHR_mesh_quantization"
_QUANTIZED_POSITION = _FLOAT | {(c, n) for c in (BYTE, UNSIGNED_BYTE, SHORT, UNSIGNED_SHORT)
                                for n in (False, True)}
_QUANTIZED_NORMAL = _FLOAT | {(BYTE, True), (SHORT, True)}
IMPLEMENTED_EXTENSIONS = {QUANTIZATION}


class GltfWarning(UserWarning):
    """A file that loads, but not exactly as written (weights renormalised, channels dropped)."""


_MISSING = object()


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _kind(ctype: int, normalized: bool) -> str:
    name = _COMPONENT_NAMES.get(ctype, str(ctype))
    return f"normalised {name}" if normalized else name


class _Reader:
    """The JSON of one glTF file and lazy, checked access to its buffers and accessors."""

    def __init__(self, path: Path):
        self.path = path
        self._bin: memoryview | None = None
        self._buffers: dict[int, memoryview] = {}
        data = read_regular(path, MAX_FILE_BYTES, lambda why: self.fail("file", why))
        try:
            if data[:4] == b"glTF":
                text = bytes(self._split_glb(data)).decode("utf-8-sig")
            else:
                # A .gltf's bytes are let go once decoded: with a large data URI in it, the
                # file, its text and the parsed URI would otherwise all be held at once.
                text = data.decode("utf-8-sig")
                del data
            doc = json.loads(text)
            del text
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            raise self.fail("JSON", f"not valid UTF-8 JSON ({exc})") from None
        if not isinstance(doc, dict):
            raise self.fail("JSON", f"top level is {type(doc).__name__}, expected an object")
        self.doc = doc
        asset = doc.get("asset")
        version = asset.get("version") if isinstance(asset, dict) else None
        if not (isinstance(version, str) and version.startswith("2.")):
            raise self.fail("asset.version", f"{version!r}, expected '2.0'")
        required = doc.get("extensionsRequired", [])
        if not isinstance(required, list):
            raise self.fail("extensionsRequired", f"expected an array, got {required!r:.60}")
        missing = [e for e in required if e not in IMPLEMENTED_EXTENSIONS]
        if missing:
            raise self.fail("extensionsRequired", f"{missing}: not implemented (only "
                                                  f"{', '.join(sorted(IMPLEMENTED_EXTENSIONS))}"
                                                  "), and the file cannot be read without "
                                                  "these")
        used = doc.get("extensionsUsed", [])
        self.quantized = QUANTIZATION in required or (isinstance(used, list)
                                                       and QUANTIZATION in used)

    def fail(self, field: str, message: str) -> GltfError:
        return GltfError(self.path, field, message)

    def _split_glb(self, data: bytes) -> memoryview:
        """Check the GLB header and chunks; keep the BIN chunk; return the JSON chunk."""
        if len(data) < 12:
            raise self.fail("GLB header", f"{len(data)} bytes, a header is 12")
        _, version, length = struct.unpack_from("<4sII", data)
        if version != 2:
            raise self.fail("GLB header", f"container version {version}, expected 2")
        if length != len(data):
            raise self.fail("GLB header", f"declares {length} bytes, the file has {len(data)}")
        chunks = []
        pos = 12
        while pos < len(data):
            if pos + 8 > len(data):
                raise self.fail(f"GLB chunk {len(chunks)}", f"header truncated at byte {pos}")
            size, ctype = struct.unpack_from("<I4s", data, pos)
            start, end = pos + 8, pos + 8 + size
            if end > len(data):
                raise self.fail(f"GLB chunk {len(chunks)}", f"{size} bytes from byte {start} "
                                f"run past the end of the file ({len(data)} bytes)")
            chunks.append((ctype, memoryview(data)[start:end]))
            pos = end
        if not chunks or chunks[0][0] != b"JSON":
            raise self.fail("GLB chunk 0", "the first chunk must be JSON")
        # The spec puts the BIN chunk second; chunks of other types are to be ignored.
        if len(chunks) > 1 and chunks[1][0] == b"BIN\0":
            self._bin = chunks[1][1]
        return chunks[0][1]

    # JSON access ---------------------------------------------------------------------------

    def array(self, key: str) -> list:
        items = self.doc.get(key, [])
        if not isinstance(items, list):
            raise self.fail(key, f"expected an array, got {type(items).__name__}")
        return items

    def item(self, kind: str, index, ref: str) -> dict:
        """doc[kind][index] for an index found at field `ref`."""
        items = self.array(kind)
        if not _is_int(index) or not 0 <= index < len(items):
            raise self.fail(ref, f"{index!r} is not an index into {kind} ({len(items)} there)")
        obj = items[index]
        if not isinstance(obj, dict):
            raise self.fail(f"{kind}[{index}]", "expected a JSON object")
        return obj

    def integer(self, obj: dict, key: str, field: str, default=_MISSING, minimum: int = 0) -> int:
        value = obj.get(key, default)
        if value is _MISSING:
            raise self.fail(f"{field}.{key}", "missing")
        if not _is_int(value) or value < minimum:
            raise self.fail(f"{field}.{key}", f"{value!r}, expected an integer >= {minimum}")
        return value

    def numbers(self, obj: dict, key: str, field: str, n: int, default) -> np.ndarray:
        """A length-n array of finite numbers at obj[key] -> (n,) float64."""
        value = obj.get(key, default)
        if (isinstance(value, list) and len(value) == n
                and all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)):
            with contextlib.suppress(OverflowError):  # a JSON integer beyond float range
                arr = np.asarray(value, dtype=np.float64)
                if np.all(np.isfinite(arr)):
                    return arr
        raise self.fail(f"{field}.{key}", f"expected {n} finite numbers, got {value!r:.80}")

    # Binary data ---------------------------------------------------------------------------

    def buffer(self, index, ref: str) -> memoryview:
        """The first byteLength bytes of buffers[index], read once."""
        buf = self.item("buffers", index, ref)
        if index in self._buffers:
            return self._buffers[index]
        field = f"buffers[{index}]"
        length = self.integer(buf, "byteLength", field, minimum=1)
        uri = buf.get("uri")
        if uri is None:
            if index != 0 or self._bin is None:
                raise self.fail(f"{field}.uri", "missing; only buffers[0] of a .glb with a BIN "
                                                "chunk may leave it out")
            data = self._bin
        elif not isinstance(uri, str):
            raise self.fail(f"{field}.uri", f"expected a string, got {type(uri).__name__}")
        elif uri[:5].lower() == "data:":
            data = memoryview(self._data_uri(uri, f"{field}.uri"))
            del buf["uri"], uri     # the text is decoded: let it go
        else:
            data = memoryview(self._file_beside(uri, length, f"{field}.uri"))
        if len(data) < length:
            raise self.fail(f"{field}.byteLength", f"{length}, but the data has {len(data)} bytes")
        self._buffers[index] = data[:length]
        return self._buffers[index]

    def _data_uri(self, uri: str, field: str) -> bytearray:
        comma = uri.find(",", 0, 1024)
        if comma < 0 or not uri[:comma].lower().endswith(";base64"):
            raise self.fail(field, f"{uri[:40]!r}...: only base64 data URIs are supported")
        # Decoded a slice at a time into the result, so no copy of the whole payload is made
        # (a slice of a str is a copy).
        size = len(uri) - comma - 1
        if size % 4:
            raise self.fail(field, f"data URI is not valid base64 (its {size} characters are "
                                   "not a multiple of 4)")
        out = bytearray(size // 4 * 3 - len(uri[-2:]) + len(uri[-2:].rstrip("=")))
        step, pos = 4 << 20, 0
        try:
            for at in range(comma + 1, len(uri), step):
                part = base64.b64decode(uri[at:at + step], validate=True)
                out[pos:pos + len(part)] = part
                pos += len(part)
        except (binascii.Error, ValueError) as exc:
            raise self.fail(field, f"data URI is not valid base64 ({exc})") from None
        if pos != len(out):
            raise self.fail(field, "data URI is not valid base64 (padding inside it)")
        return out

    def _file_beside(self, uri: str, length: int, field: str) -> bytes:
        """Read `length` bytes of a relative URI, which must stay inside the file's folder."""
        try:
            split = urllib.parse.urlsplit(uri)
        except ValueError as exc:
            raise self.fail(field, f"{uri!r} is not a URI ({exc})") from None
        if split.scheme or split.netloc:
            raise self.fail(field, f"{uri!r}: only data: URIs and relative file paths are read "
                                   "(never the network)")
        rel = urllib.parse.unquote(split.path)
        if not rel:
            raise self.fail(field, f"{uri!r} names no file")
        if (rel.startswith("/") or "\\" in rel or "\0" in rel
                or ".." in rel.split("/")):
            raise self.fail(field, f"{uri!r} leaves the folder of {self.path.name}; only files "
                                   "in that folder or below it are read")
        folder = self.path.parent.resolve()
        try:
            target = (folder / rel).resolve()
        except (OSError, RuntimeError) as exc:
            raise self.fail(field, f"{uri!r} cannot be resolved ({exc})") from None
        if not target.is_relative_to(folder):
            raise self.fail(field, f"{uri!r} resolves to {target}, outside {folder} (through a "
                                   "symbolic link); only files in that folder are read")
        if not target.is_file():
            raise self.fail(field, f"{uri!r}: no such file in {folder}")
        if length > MAX_FILE_BYTES:
            raise self.fail(field, f"byteLength {length}; files over {MAX_FILE_BYTES} bytes are "
                                   "refused")
        data = read_regular(target, length, lambda why: self.fail(field, f"{uri!r}: {why}"),
                            longer_ok=True)
        if len(data) < length:
            raise self.fail(field, f"{uri!r} has {len(data)} bytes, byteLength says {length}")
        return data

    def _elements(self, ref: dict, field: str, count: int, dtype: np.dtype, width: int, *,
                  strided: bool) -> np.ndarray:
        """count elements of `width` components from the bufferView and byteOffset named in
        `ref` (an accessor, or sparse indices/values) -> (count, width), native byte order."""
        view_index = ref.get("bufferView")
        view = self.item("bufferViews", view_index, f"{field}.bufferView")
        byte_offset = self.integer(ref, "byteOffset", field, default=0)
        vfield = f"bufferViews[{view_index}]"
        data = self.buffer(view.get("buffer"), f"{vfield}.buffer")
        start = self.integer(view, "byteOffset", vfield, default=0)
        length = self.integer(view, "byteLength", vfield, minimum=1)
        if start + length > len(data):
            raise self.fail(f"{vfield}.byteLength", f"bytes {start}..{start + length} run past "
                            f"the end of buffers[{view['buffer']}] ({len(data)} bytes)")
        elem = dtype.itemsize * width
        stride = elem
        if "byteStride" in view:
            if not strided:
                raise self.fail(f"{vfield}.byteStride", f"must not be set: {field} is packed")
            stride = self.integer(view, "byteStride", vfield, minimum=4)
            if stride > 252 or stride % 4 or stride < elem:
                raise self.fail(f"{vfield}.byteStride", f"{stride}; expected a multiple of 4 in "
                                f"[{max(4, elem)}, 252] for elements of {elem} bytes")
        need = byte_offset + stride * (count - 1) + elem
        if need > length:
            raise self.fail(f"{field}.count", f"{count} elements of {elem} bytes, {stride} apart, "
                            f"from byteOffset {byte_offset} need {need} bytes; {vfield} has "
                            f"{length}")
        arr = np.ndarray((count, width), dtype=dtype, buffer=data[start:start + length],
                         offset=byte_offset, strides=(stride, dtype.itemsize))
        return arr.astype(dtype.newbyteorder("="))

    def accessor(self, index, ref: str, types: tuple[str, ...],
                 allowed: set[tuple[int, bool]]) -> np.ndarray:
        """Read the accessor that field `ref` points at, for a use that takes `types` and
        `allowed` (componentType, normalized) pairs.

        Returns (count, width): float64 for float and normalised components (normalisation
        applied: c / (2^n - 1) unsigned, max(c / (2^(n-1) - 1), -1) signed), otherwise the
        file's integer dtype. Sparse substitution is applied.
        """
        acc = self.item("accessors", index, ref)
        field = f"accessors[{index}]"
        ctype = acc.get("componentType")
        if not _is_int(ctype) or ctype not in _DTYPES:
            raise self.fail(f"{field}.componentType",
                            f"{ctype!r} is not a glTF component type ({sorted(_DTYPES)})")
        atype = acc.get("type")
        if not isinstance(atype, str) or atype not in _WIDTHS:
            raise self.fail(f"{field}.type", f"{atype!r} is not a glTF accessor type "
                                             f"({', '.join(_WIDTHS)})")
        if atype not in types:
            raise self.fail(f"{field}.type", f"{ref} needs {' or '.join(types)}, got {atype}")
        normalized = acc.get("normalized", False)
        if not isinstance(normalized, bool):
            raise self.fail(f"{field}.normalized", f"{normalized!r}, expected true or false")
        if (ctype, normalized) not in allowed:
            want = ", ".join(_kind(c, n) for c, n in sorted(allowed))
            raise self.fail(f"{field}.componentType",
                            f"{ref} needs {want}; got {_kind(ctype, normalized)}")
        count = self.integer(acc, "count", field, minimum=1)
        width = _WIDTHS[atype]
        dtype = np.dtype(_DTYPES[ctype])
        if "bufferView" in acc:
            arr = self._elements(acc, field, count, dtype, width, strided=True)
        else:
            if count * width > MAX_ELEMENTS:
                raise self.fail(f"{field}.count", f"{count} x {width} components without a "
                                f"bufferView; more than {MAX_ELEMENTS} are refused")
            arr = np.zeros((count, width), dtype=dtype.newbyteorder("="))
        if "sparse" in acc:
            self._apply_sparse(acc["sparse"], arr, dtype, f"{field}.sparse")
        if ctype == FLOAT:
            return arr.astype(np.float64)
        if normalized:
            top = float(np.iinfo(dtype).max)
            return np.maximum(arr / top, -1.0)
        return arr

    def _apply_sparse(self, sparse, arr: np.ndarray, dtype: np.dtype, field: str) -> None:
        if not isinstance(sparse, dict):
            raise self.fail(field, "expected a JSON object")
        count = arr.shape[0]
        n = self.integer(sparse, "count", field, minimum=1)
        if n > count:
            raise self.fail(f"{field}.count", f"{n} substitutions for {count} elements")
        idx, vals = sparse.get("indices"), sparse.get("values")
        if not isinstance(idx, dict) or not isinstance(vals, dict):
            raise self.fail(field, "needs indices and values objects")
        ictype = idx.get("componentType")
        if not _is_int(ictype) or (ictype, False) not in _INDEX:
            raise self.fail(f"{field}.indices.componentType",
                            f"{ictype!r}, expected unsigned byte, short or int")
        where = self._elements(idx, f"{field}.indices", n, np.dtype(_DTYPES[ictype]), 1,
                               strided=False)[:, 0].astype(np.int64)
        if np.any(np.diff(where) <= 0) or where[-1] >= count:
            raise self.fail(f"{field}.indices", f"must be strictly increasing and below {count}")
        arr[where] = self._elements(vals, f"{field}.values", n, dtype, arr.shape[1],
                                    strided=False)


class _Part(NamedTuple):
    """One primitive's vertices, checked and reduced to four influences."""

    positions: np.ndarray  # (V, 3) float64
    normals: np.ndarray | None  # (V, 3) float64, or None when the file has none
    triangles: np.ndarray  # (T, 3) int64, local to this primitive
    joints: np.ndarray  # (V, 4) int64, skin joint indices
    weights: np.ndarray  # (V, 4) float64, rows sum to 1
    off: int  # vertices whose file weights did not sum to 1 within WEIGHT_SUM_TOL
    worst: float  # max |sum - 1| over this primitive's vertices
    weights_field: str


def _finite(r: _Reader, arr: np.ndarray, field: str, what: str) -> None:
    bad = np.nonzero(~np.isfinite(arr).all(axis=tuple(range(1, arr.ndim))))[0]
    if bad.size:
        raise r.fail(field, f"{bad.size} {what} with NaN or infinite values (first: {bad[0]})")


def _primitive(r: _Reader, prim, field: str, num_joints: int, skin_field: str) -> _Part:
    if not isinstance(prim, dict):
        raise r.fail(field, "expected a JSON object")
    mode = prim.get("mode", TRIANGLES)
    if mode != TRIANGLES:
        name = _MODE_NAMES[mode] if _is_int(mode) and 0 <= mode < len(_MODE_NAMES) else "unknown"
        raise r.fail(f"{field}.mode", f"{mode!r} ({name}); only 4 (TRIANGLES) is supported")
    attrs = prim.get("attributes")
    if not isinstance(attrs, dict):
        raise r.fail(f"{field}.attributes", "expected a JSON object")
    afield = f"{field}.attributes"
    for name in ("POSITION", "JOINTS_0", "WEIGHTS_0"):
        if name not in attrs:
            raise r.fail(f"{afield}.{name}", "missing; a skinned primitive needs POSITION, "
                                             "JOINTS_0 and WEIGHTS_0")
    positions = r.accessor(attrs["POSITION"], f"{afield}.POSITION", ("VEC3",),
                           _QUANTIZED_POSITION if r.quantized else _FLOAT)
    _finite(r, positions, f"{afield}.POSITION", "vertices")
    # Quantized units are no metres until the inverse binds scale them (checked in load).
    far = np.nonzero(np.abs(positions).max(axis=1) > MAX_METRES)[0] if positions.size else []
    if len(far) and not r.quantized:
        raise r.fail(f"{afield}.POSITION", f"{len(far)} vertices lie farther than "
                                           f"{MAX_METRES:g} from the origin (first: {far[0]}, "
                                           f"{positions[far[0]].tolist()}); not a body's")
    v = positions.shape[0]

    def attribute(name: str, types, allowed) -> np.ndarray:
        arr = r.accessor(attrs[name], f"{afield}.{name}", types, allowed)
        if arr.shape[0] != v:
            raise r.fail(f"{afield}.{name}", f"accessors[{attrs[name]}] has {arr.shape[0]} "
                                             f"elements; POSITION has {v}")
        return arr

    normals = None
    if "NORMAL" in attrs:
        normals = attribute("NORMAL", ("VEC3",), _QUANTIZED_NORMAL if r.quantized else _FLOAT)
        _finite(r, normals, f"{afield}.NORMAL", "normals")

    joint_sets, weight_sets = [], []
    while f"JOINTS_{len(joint_sets)}" in attrs or f"WEIGHTS_{len(joint_sets)}" in attrs:
        s = len(joint_sets)
        for name in (f"JOINTS_{s}", f"WEIGHTS_{s}"):
            if name not in attrs:
                raise r.fail(f"{afield}.{name}", f"missing; JOINTS_{s} and WEIGHTS_{s} come "
                                                 "in pairs")
        joint_sets.append(attribute(f"JOINTS_{s}", ("VEC4",), _JOINT).astype(np.int64))
        weight_sets.append(attribute(f"WEIGHTS_{s}", ("VEC4",), _WEIGHT))
    joints = np.concatenate(joint_sets, axis=1)  # (V, 4S): set s in columns 4s..4s+3
    weights = np.concatenate(weight_sets, axis=1)

    bad = ~np.isfinite(weights) | (weights < 0)
    if bad.any():
        k, c = np.argwhere(bad)[0]
        raise r.fail(f"{afield}.WEIGHTS_{c // 4}",
                     f"{int(bad.any(axis=1).sum())} vertices have NaN or negative weights "
                     f"(first: vertex {k}, weight {weights[k, c]}); weights must be >= 0")
    oob = joints >= num_joints
    if oob.any():
        k, c = np.argwhere(oob)[0]
        raise r.fail(f"{afield}.JOINTS_{c // 4}",
                     f"vertex {k} uses joint {joints[k, c]}, but {skin_field} has {num_joints}")
    sums = weights.sum(axis=1)
    zero = np.nonzero(sums == 0)[0]
    if zero.size:
        raise r.fail(f"{afield}.WEIGHTS_0", f"{zero.size} vertices have all weights zero "
                                            f"(first: vertex {zero[0]}); each needs an influence")
    deviation = np.abs(sums - 1.0)
    if weights.shape[1] > 4:
        # Keep the four largest influences; the stable sort keeps file order among ties.
        top = np.argsort(-weights, axis=1, kind="stable")[:, :4]
        weights = np.take_along_axis(weights, top, axis=1)
        joints = np.take_along_axis(joints, top, axis=1)
    weights = weights / weights.sum(axis=1, keepdims=True)

    if "indices" in prim:
        flat = r.accessor(prim["indices"], f"{field}.indices", ("SCALAR",), _INDEX)[:, 0]
        ifield = f"{field}.indices"
    else:
        flat = np.arange(v)
        ifield = f"{afield}.POSITION"
    flat = flat.astype(np.int64)
    if flat.size % 3:
        raise r.fail(ifield, f"{flat.size} vertices of TRIANGLES is not a multiple of 3")
    if flat.size and flat.max() >= v:
        raise r.fail(ifield, f"index {flat.max()} >= vertex count {v}")
    return _Part(positions, normals, flat.reshape(-1, 3), joints, weights,
                 int((deviation > WEIGHT_SUM_TOL).sum()), float(deviation.max()),
                 f"{afield}.WEIGHTS_0")


def _skinned_meshes(r: _Reader) -> tuple[int, list[int]]:
    """(skin index, mesh indices merged into the template), as `load` describes."""
    nodes = r.array("nodes")
    chosen = None
    for i, node in enumerate(nodes):
        if isinstance(node, dict) and "mesh" in node and "skin" in node:
            chosen = i
            break
    if chosen is None:
        if not r.array("skins"):
            raise r.fail("skins", "the file has no skin; crowd needs a skinned mesh")
        raise r.fail("nodes", "no node has both `mesh` and `skin`; crowd needs a skinned mesh")
    skin = nodes[chosen]["skin"]
    r.item("skins", skin, f"nodes[{chosen}].skin")
    meshes = []
    for i, node in enumerate(nodes):
        if isinstance(node, dict) and "mesh" in node and node.get("skin") == skin:
            r.item("meshes", node["mesh"], f"nodes[{i}].mesh")
            if node["mesh"] not in meshes:
                meshes.append(node["mesh"])
    return skin, meshes


def _skin(r: _Reader, index: int, num_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """-> (joints (J,) int64 file node indices, inverse bind (J, 4, 4) float64)."""
    skin = r.item("skins", index, "skins")
    field = f"skins[{index}]"
    joints = skin.get("joints")
    if (not isinstance(joints, list) or not joints
            or not all(_is_int(j) and 0 <= j < num_nodes for j in joints)):
        raise r.fail(f"{field}.joints", f"expected a non-empty array of node indices below "
                                        f"{num_nodes}, got {joints!r:.80}")
    if len(set(joints)) != len(joints):
        raise r.fail(f"{field}.joints", "lists a node twice")
    j = len(joints)
    if "inverseBindMatrices" not in skin:
        return np.asarray(joints, dtype=np.int64), np.tile(np.eye(4), (j, 1, 1))
    ref = f"{field}.inverseBindMatrices"
    flat = r.accessor(skin["inverseBindMatrices"], ref, ("MAT4",), _FLOAT)
    if flat.shape[0] < j:
        raise r.fail(ref, f"{flat.shape[0]} matrices for {j} joints")
    _finite(r, flat, ref, "matrices")
    ibm = from_gltf(flat[:j])
    # An inverse bind matrix is a joint's inverse rest placement: its rotation-scale part is
    # as well conditioned as the node scales (MIN_SCALE) allow, its translation within reach.
    lin = ibm[:, :3, :3]
    sv = np.linalg.svd(lin, compute_uv=False)                       # (J, 3)
    bad = np.nonzero((sv[:, -1] < MIN_SCALE) | (sv[:, 0] > 1.0 / MIN_SCALE)
                     | (np.abs(ibm[:, :3, 3]).max(axis=1) > MAX_METRES / MIN_SCALE))[0]
    if bad.size:
        raise r.fail(ref, f"{bad.size} matrices are singular or scaled past "
                          f"{1 / MIN_SCALE:g} (first: joint {bad[0]}); expected a joint's "
                          "inverse rest placement")
    return np.asarray(joints, dtype=np.int64), ibm


def _hierarchy(r: _Reader, nodes: list, joints: np.ndarray) -> tuple[list[int], np.ndarray]:
    """Keep the joints and their ancestors, parents first.

    Returns (order, parents): order[i] is the file node index of template node i; parents
    (M,) int32 in template indices. Among the orders that put parents first, this is the one
    closest to the file's (a heap pops the lowest ready file index), so a file that already
    lists parents first keeps its numbering.
    """
    parent = [-1] * len(nodes)
    for i, node in enumerate(nodes):
        if not isinstance(node, dict):
            raise r.fail(f"nodes[{i}]", "expected a JSON object")
        children = node.get("children", [])
        if not isinstance(children, list):
            raise r.fail(f"nodes[{i}].children", "expected an array of node indices")
        for c in children:
            if not _is_int(c) or not 0 <= c < len(nodes) or c == i:
                raise r.fail(f"nodes[{i}].children", f"{c!r} is not another node's index")
            if parent[c] != -1:
                raise r.fail(f"nodes[{i}].children", f"node {c} is already a child of node "
                                                     f"{parent[c]}; a node has one parent")
            parent[c] = i
    keep: set[int] = set()
    for j in joints.tolist():
        chain: list[int] = []
        on_chain: set[int] = set()      # a set beside the list: the cycle test stays O(1)
        k = j
        while k != -1 and k not in keep:
            if k in on_chain:
                raise r.fail(f"nodes[{k}].children", "the children form a cycle")
            chain.append(k)
            on_chain.add(k)
            k = parent[k]
        keep.update(chain)
    kids: dict[int, list[int]] = {k: [] for k in keep}
    ready = []
    for k in keep:
        if parent[k] == -1:
            ready.append(k)
        else:
            kids[parent[k]].append(k)
    heapq.heapify(ready)
    order = []
    while ready:
        k = heapq.heappop(ready)
        order.append(k)
        for c in kids[k]:
            heapq.heappush(ready, c)
    new = {k: i for i, k in enumerate(order)}
    parents = np.array([new[parent[k]] if parent[k] != -1 else -1 for k in order],
                       dtype=np.int32)
    return order, parents


def _rest_trs(r: _Reader, i: int, node: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rest (translation (3,), rotation xyzw (4,), scale (3,)) of nodes[i], float64, each
    checked to be one a Template can hold and a skeleton can invert (`_check_trs`)."""
    field = f"nodes[{i}]"
    if "matrix" not in node:
        trs = (r.numbers(node, "translation", field, 3, [0.0, 0.0, 0.0]),
               r.numbers(node, "rotation", field, 4, [0.0, 0.0, 0.0, 1.0]),
               r.numbers(node, "scale", field, 3, [1.0, 1.0, 1.0]))
        _check_trs(r, field, ("translation", "rotation", "scale"), *trs)
        return trs[0], trs[1] / np.linalg.norm(trs[1]), trs[2]
    if any(k in node for k in ("translation", "rotation", "scale")):
        raise r.fail(f"{field}.matrix", "set together with translation/rotation/scale; a node "
                                        "has one or the other")
    m = from_gltf(r.numbers(node, "matrix", field, 16, None))
    t, q, s = decompose_trs(m)
    if np.abs(trs_matrix(t, q, s) - m).max() > MATRIX_TOL * max(1.0, np.abs(m).max()):
        raise r.fail(f"{field}.matrix", "is not translation * rotation * scale (it has shear "
                                        "or a projective row), which a Template cannot hold")
    _check_trs(r, field, ("matrix",) * 3, t, q, s)
    return t, q, s


def _check_trs(r: _Reader, field: str, names: tuple[str, str, str], t: np.ndarray,
               q: np.ndarray, s: np.ndarray) -> None:
    """A node's rest transform must survive float32 (a Template's precision), keep its
    translation within MAX_METRES, have a rotation that normalises and a scale no axis of
    which is (nearly) zero, which would make the skeleton's transforms singular."""
    with np.errstate(over="ignore"):
        t32 = t.astype(np.float32)
    if not np.isfinite(t32).all() or np.abs(t).max() > MAX_METRES:
        raise r.fail(f"{field}.{names[0]}", f"{t.tolist()} is not a position: expected finite "
                                            f"metres within {MAX_METRES:g} of the origin")
    n = float(np.linalg.norm(q))
    if not abs(n - 1.0) <= UNIT_QUATERNION_TOL:
        raise r.fail(f"{field}.{names[1]}", f"{q.tolist()} is not a rotation: expected a unit "
                                            f"quaternion (length {n:.6g})")
    if np.abs(s).min() < MIN_SCALE or np.abs(s).max() > 1.0 / MIN_SCALE:
        raise r.fail(f"{field}.{names[2]}", f"{s.tolist()} makes the node's transform "
                                            f"singular: expected scales within {MIN_SCALE:g} "
                                            f"and {1 / MIN_SCALE:g} in size")


def _clips(r: _Reader, new_index: dict[int, int], num_nodes: int) -> tuple[list[Clip], int]:
    """Every animation as a Clip over the kept nodes -> (clips, channels left out).

    Channels on nodes that are not kept are dropped silently: they cannot move the skin.
    Channels on morph-target weights (or paths an extension defines) are counted, for a warning.
    """
    clips = []
    ignored = 0
    for a, anim in enumerate(r.array("animations")):
        afield = f"animations[{a}]"
        if not isinstance(anim, dict):
            raise r.fail(afield, "expected a JSON object")
        samplers, channels = anim.get("samplers", []), anim.get("channels", [])
        if not isinstance(samplers, list) or not isinstance(channels, list):
            raise r.fail(afield, "samplers and channels must be arrays")
        out = []
        for c, ch in enumerate(channels):
            cfield = f"{afield}.channels[{c}]"
            target = ch.get("target") if isinstance(ch, dict) else None
            if not isinstance(target, dict):
                raise r.fail(f"{cfield}.target", "expected a JSON object")
            path = target.get("path")
            if path not in PATHS or "node" not in target:
                ignored += 1
                continue
            node = target["node"]
            if not _is_int(node) or not 0 <= node < num_nodes:
                raise r.fail(f"{cfield}.target.node", f"{node!r} is not a node index")
            if node not in new_index:
                continue
            s = ch.get("sampler")
            if not _is_int(s) or not 0 <= s < len(samplers) or not isinstance(samplers[s], dict):
                raise r.fail(f"{cfield}.sampler", f"{s!r} is not an index into "
                                                  f"{afield}.samplers ({len(samplers)} there)")
            sfield = f"{afield}.samplers[{s}]"
            sampler = samplers[s]
            interpolation = sampler.get("interpolation", "LINEAR")
            if interpolation not in INTERPOLATIONS:
                raise r.fail(f"{sfield}.interpolation",
                             f"{interpolation!r}, expected one of {', '.join(INTERPOLATIONS)}")
            times = r.accessor(sampler.get("input"), f"{sfield}.input", ("SCALAR",), _FLOAT)
            times = times[:, 0]
            if not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
                raise r.fail(f"{sfield}.input", "key times must be finite and strictly "
                                                "increasing")
            width = PATH_WIDTH[path]
            values = r.accessor(sampler.get("output"), f"{sfield}.output",
                                (f"VEC{width}",), _ROTATION if path == "rotation" else _FLOAT)
            per_key = 3 if interpolation == "CUBICSPLINE" else 1
            if values.shape[0] != per_key * times.size:
                raise r.fail(f"{sfield}.output", f"{values.shape[0]} values for {times.size} "
                                                 f"keys; {interpolation} needs {per_key} per key")
            _finite(r, values, f"{sfield}.output", "values")
            if path == "rotation":
                # CUBICSPLINE tangents are no rotations; keys are every third value from 1.
                keys = values[1::3] if per_key == 3 else values
                lengths = np.linalg.norm(keys.astype(np.float64), axis=1)
                off = np.nonzero(np.abs(lengths - 1.0) > UNIT_QUATERNION_TOL)[0]
                if off.size:
                    raise r.fail(f"{sfield}.output", f"{off.size} of {keys.shape[0]} rotation "
                                                     f"keys are no unit quaternions (key "
                                                     f"{int(off[0])} has length "
                                                     f"{lengths[off[0]]:.6g})")
            if per_key == 3:
                values = values.reshape(times.size, 3, width)
            out.append(Channel(new_index[node], path, interpolation, times.astype(np.float32),
                               values.astype(np.float32)))
        _restore_root_motion(r, anim, afield, out, new_index)
        name = anim.get("name")
        clips.append(Clip(name if isinstance(name, str) and name else f"animation_{a}", out))
    return clips, ignored


def _ramp(channel: Channel, stride: np.ndarray, sign: float) -> Channel:
    """The channel with sign * stride * (t - t0) / (t1 - t0) added over its keys (and its
    rate to CUBICSPLINE tangents): root motion taken out (-1) or put back (+1)."""
    t = channel.times.astype(np.float64)
    span = float(t[-1] - t[0])
    ramp = sign * np.outer((t - t[0]) / span, stride)
    values = channel.values.astype(np.float64)
    if channel.interpolation == "CUBICSPLINE":
        values[:, 1] += ramp
        values[:, 0] += sign * stride / span
        values[:, 2] += sign * stride / span
    else:
        values += ramp
    return Channel(channel.node, channel.path, channel.interpolation, channel.times,
                   values.astype(np.float32))


def _restore_root_motion(r: _Reader, anim: dict, afield: str, channels: list[Channel],
                         new_index: dict[int, int]) -> None:
    """A clip written to loop in place (`save`) carries its root motion in its extras:
    {"crowd_root_motion": {"node": n, "stride": [x, y, z]}}; put it back on n's translation."""
    extras = anim.get("extras")
    motion = extras.get(ROOT_MOTION_EXTRA) if isinstance(extras, dict) else None
    if motion is None:
        return
    field = f"{afield}.extras.{ROOT_MOTION_EXTRA}"
    node = motion.get("node") if isinstance(motion, dict) else None
    stride = r.numbers(motion, "stride", field, 3, None) if isinstance(motion, dict) else None
    if not _is_int(node) or node not in new_index:
        raise r.fail(field, f"expected {{'node': a kept node's index, 'stride': [x, y, z]}}, "
                            f"got {motion!r:.80}")
    if np.abs(stride).max() > MAX_METRES:
        raise r.fail(f"{field}.stride", f"{stride.tolist()}: more than {MAX_METRES:g} m a loop")
    k = next((i for i, ch in enumerate(channels)
              if ch.node == new_index[node] and ch.path == "translation"), None)
    if k is None or channels[k].times.size < 2:
        raise r.fail(field, f"node {node} has no translation channel with two keys or more "
                            "to carry the stride")
    channels[k] = _ramp(channels[k], stride, +1.0)


def load(path: str | os.PathLike, *, strict: bool = False) -> Template:
    """Read a skinned character from a .glb or .gltf file.

    The skin is the one of the first node (in file order) that has both `mesh` and `skin`; the
    meshes of every node with that same skin are merged into one template (vertices
    concatenated in node then primitive order, indices offset). Other skins and their meshes
    are left out. A skinned mesh ignores its node's transform (glTF spec), so positions are
    taken as they are in the file: the skin's joints and inverse bind matrices place them.

    The nodes kept are the skin's joints and all their ancestors (a non-joint node above the
    skeleton is part of every joint's global transform), ordered parents first; node `matrix`
    is decomposed into TRS. Absent normals are computed with `crowd.mesh.vertex_normals`;
    file normals are renormalised. JOINTS_n/WEIGHTS_n sets beyond the first are folded into
    the four largest influences. Weights are always renormalised; where a vertex's weights as
    written are off 1 by more than WEIGHT_SUM_TOL a GltfWarning says how many and how far, or,
    with `strict`, a GltfError is raised instead. Every animation becomes a Clip (named
    `animation_<i>` when unnamed) with its key times as written, so a clip whose first key is
    after 0 s holds that key's value before it (glTF clamps); channels on morph-target weights
    are dropped with a GltfWarning. Morph targets themselves are not read: the base mesh is used.

    Raises GltfError (naming the file and the glTF field) for anything the Template cannot
    represent faithfully or the file gets wrong: no skinned mesh, non-TRIANGLES primitives,
    byte ranges past their bufferView or buffer, URIs outside the file's folder or with a
    scheme other than data:, joint indices outside the skin, NaN/negative/all-zero weights,
    required extensions. Template.extras is the file's root `extras` object.
    """
    path = Path(path)
    r = _Reader(path)
    nodes = r.array("nodes")
    skin_index, mesh_indices = _skinned_meshes(r)
    skin_joints, inverse_bind = _skin(r, skin_index, len(nodes))
    parts = []
    for m in mesh_indices:
        prims = r.doc["meshes"][m].get("primitives")
        if not isinstance(prims, list) or not prims:
            raise r.fail(f"meshes[{m}].primitives", "expected a non-empty array")
        parts.extend(_primitive(r, prim, f"meshes[{m}].primitives[{p}]", len(skin_joints),
                                f"skins[{skin_index}].joints") for p, prim in enumerate(prims))

    off = sum(p.off for p in parts)
    if off:
        worst = max(p.worst for p in parts)
        first = next(p for p in parts if p.off)
        message = (f"{off} of {sum(len(p.positions) for p in parts)} vertices have weights "
                   f"that do not sum to 1 (max |sum - 1| = {worst:.3g})")
        if strict:
            raise r.fail(first.weights_field, message)
        warnings.warn(f"{path}: {message}; renormalised", GltfWarning, stacklevel=2)

    starts = np.cumsum([0] + [len(p.positions) for p in parts])
    positions = np.concatenate([p.positions for p in parts])
    triangles = np.concatenate([p.triangles + s for p, s in zip(parts, starts[:-1], strict=True)])
    normals = np.zeros_like(positions)
    have = np.zeros(len(positions), dtype=bool)
    for p, s in zip(parts, starts[:-1], strict=True):
        if p.normals is not None:
            length = np.linalg.norm(p.normals, axis=1, keepdims=True)
            normals[s:s + len(p.normals)] = p.normals / np.where(length > 0, length, 1.0)
            have[s:s + len(p.normals)] = length[:, 0] > 0
    if not have.all():
        normals[~have] = vertex_normals(positions, triangles)[~have]

    order, parents = _hierarchy(r, nodes, skin_joints)
    new_index = {k: i for i, k in enumerate(order)}
    trs = [_rest_trs(r, k, nodes[k]) for k in order]
    clips, ignored = _clips(r, new_index, len(nodes))
    if ignored:
        warnings.warn(f"{path}: ignored {ignored} animation channel(s) on morph-target weights "
                      "or on targets other than a node's translation/rotation/scale",
                      GltfWarning, stacklevel=2)
    extras = r.doc.get("extras")
    names = [nodes[k].get("name", "") for k in order]
    template = Template(
        positions=positions.astype(np.float32),
        normals=normals.astype(np.float32),
        triangles=triangles.astype(np.uint32),
        joints=np.concatenate([p.joints for p in parts]).astype(np.uint16),
        weights=np.concatenate([p.weights for p in parts]).astype(np.float32),
        node_names=[n if isinstance(n, str) else "" for n in names],
        node_parents=parents,
        node_translations=np.array([t for t, _, _ in trs], dtype=np.float32).reshape(-1, 3),
        node_rotations=np.array([q for _, q, _ in trs], dtype=np.float32).reshape(-1, 4),
        node_scales=np.array([s for _, _, s in trs], dtype=np.float32).reshape(-1, 3),
        skin_joints=np.array([new_index[j] for j in skin_joints.tolist()], dtype=np.int32),
        inverse_bind=inverse_bind.astype(np.float32),
        clips=clips,
        name=path.name,
        extras=dict(extras) if isinstance(extras, dict) else {},
    )
    _bake_rest_transform(template)
    if r.quantized and template.positions.size and \
            float(np.abs(template.positions).max()) > MAX_METRES:
        raise r.fail("meshes", f"dequantized, vertices lie farther than {MAX_METRES:g} m from "
                               "the origin; not a body's")
    template.check()
    return template


def _bake_rest_transform(t: Template) -> None:
    """Put the mesh where the skeleton's rest pose shows it, when that is one rigid move.

    Files often bind a mesh in one frame and pose the skeleton under a root node that moves it
    (the Cesium samples: a Z-up mesh under a -90° X root `matrix`). Then every joint's
    rest-world @ inverse-bind is the same matrix C; applying C to the vertices and C⁻¹ to the
    inverse binds leaves every skinned pose unchanged, and makes `positions` the +Y-up rest
    body that analysis expects. A rest pose that differs from the bind pose joint by joint is
    left alone.
    """
    world = global_matrices(local_matrices(rest_pose(t)), t.node_parents)[0]
    c = world[t.skin_joints] @ t.inverse_bind.astype(np.float64)       # (J, 4, 4)
    scale = max(float(np.abs(t.positions).max()), 1e-9)
    if np.abs(c - c[:1]).max() > REST_BAKE_TOL * max(1.0, scale) or np.allclose(c[0], np.eye(4)):
        return
    m = c[0]
    t.positions = transform_points(m, t.positions.astype(np.float64)).astype(np.float32)
    n = t.normals.astype(np.float64) @ cofactor3(m[:3, :3]).T
    t.normals = (n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
                 ).astype(np.float32)
    t.inverse_bind = (t.inverse_bind.astype(np.float64) @ np.linalg.inv(m)).astype(np.float32)


class _BinWriter:
    """Accumulates one GLB BIN chunk with a bufferView and an accessor per array."""

    def __init__(self):
        self.blob = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, ctype: int, atype: str, *, target: int | None = None,
            bounds: bool = False) -> int:
        """Append array (count, width) or (count,) as one accessor -> its index.

        bounds : write min/max, which the spec requires for POSITION and animation inputs.
        """
        arr = np.ascontiguousarray(array, dtype=np.dtype(_DTYPES[ctype]))
        flat = arr.reshape(arr.shape[0], _WIDTHS[atype])
        view = {"buffer": 0, "byteOffset": len(self.blob), "byteLength": arr.nbytes}
        if target is not None:
            view["target"] = target
        self.blob += arr.tobytes()
        # 4-byte alignment keeps every following accessor aligned to its component size.
        self.blob += b"\0" * (-len(self.blob) % 4)
        acc = {"bufferView": len(self.views), "componentType": ctype,
               "count": int(flat.shape[0]), "type": atype}
        if bounds:
            acc["min"] = flat.min(axis=0).tolist()
            acc["max"] = flat.max(axis=0).tolist()
        self.views.append(view)
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _root_motion_channel(t: Template, clip: Clip) -> tuple[int, np.ndarray] | None:
    """(index in clip.channels, stride (3,)) of the clip's root-motion translation, or None
    when it loops in place (the stride under STILL_STRIDE) or has none."""
    root = root_motion_node(t, clip)
    k = next((i for i, ch in enumerate(clip.channels)
              if ch.node == root and ch.path == "translation"), None)
    if k is None or clip.channels[k].times.size < 2:
        return None
    values = clip.channels[k].values.astype(np.float64)
    keys = values[:, 1] if clip.channels[k].interpolation == "CUBICSPLINE" else values
    stride = keys[-1] - keys[0]
    return (k, stride) if np.linalg.norm(stride) >= STILL_STRIDE else None


def _document(t: Template, root_motion: bool = False) -> tuple[dict, bytes]:
    """The glTF JSON and BIN chunk for a checked template (clips in place unless
    `root_motion`: see `save`)."""
    b = _BinWriter()
    nodes = []
    for i in range(t.num_nodes):
        node: dict = {}
        if t.node_names[i]:
            node["name"] = t.node_names[i]
        children = np.nonzero(t.node_parents == i)[0]
        if children.size:
            node["children"] = children.tolist()
        for key, value, default in (("translation", t.node_translations[i], (0, 0, 0)),
                                    ("rotation", t.node_rotations[i], (0, 0, 0, 1)),
                                    ("scale", t.node_scales[i], (1, 1, 1))):
            if not np.array_equal(value, default):
                node[key] = value.tolist()
        nodes.append(node)
    nodes.append({"name": t.name, "mesh": 0, "skin": 0})
    attributes = {
        "POSITION": b.add(t.positions, FLOAT, "VEC3", target=ARRAY_BUFFER, bounds=True),
        "NORMAL": b.add(t.normals, FLOAT, "VEC3", target=ARRAY_BUFFER),
        "JOINTS_0": b.add(t.joints, UNSIGNED_SHORT, "VEC4", target=ARRAY_BUFFER),
        "WEIGHTS_0": b.add(t.weights, FLOAT, "VEC4", target=ARRAY_BUFFER),
    }
    primitive = {"attributes": attributes, "mode": TRIANGLES, "material": 0,
                 "indices": b.add(t.triangles.reshape(-1), UNSIGNED_INT, "SCALAR",
                                  target=ELEMENT_ARRAY_BUFFER)}
    skin = {"joints": t.skin_joints.tolist(),
            "inverseBindMatrices": b.add(to_gltf(t.inverse_bind), FLOAT, "MAT4")}
    animations = []
    for clip in t.clips:
        if not clip.channels:
            warnings.warn(f"{t.name}: clip {clip.name!r} has no channels; glTF cannot hold an "
                          "empty animation, so it is not written", GltfWarning, stacklevel=3)
            continue
        samplers, channels, extras = [], [], {}
        moving = None if root_motion else _root_motion_channel(t, clip)
        for k, ch in enumerate(clip.channels):
            if moving is not None and k == moving[0]:
                ch = _ramp(ch, moving[1], -1.0)
                extras = {ROOT_MOTION_EXTRA: {"node": int(ch.node),
                                              "stride": [float(x) for x in moving[1]]}}
            width = PATH_WIDTH[ch.path]
            samplers.append({
                "input": b.add(ch.times, FLOAT, "SCALAR", bounds=True),
                "output": b.add(ch.values.reshape(-1, width), FLOAT, f"VEC{width}"),
                "interpolation": ch.interpolation,
            })
            channels.append({"sampler": len(samplers) - 1,
                             "target": {"node": ch.node, "path": ch.path}})
        animations.append({"name": clip.name, "samplers": samplers, "channels": channels,
                           **({"extras": extras} if extras else {})})
    doc = {
        "asset": {"version": "2.0", "generator": f"crowd {__version__}"},
        "scene": 0,
        "scenes": [{"nodes": np.nonzero(t.node_parents == -1)[0].tolist() + [t.num_nodes]}],
        "nodes": nodes,
        "meshes": [{"name": t.name, "primitives": [primitive]}],
        "materials": [SKIN_MATERIAL],
        "skins": [skin],
        "accessors": b.accessors,
        "bufferViews": b.views,
        "buffers": [{"byteLength": len(b.blob)}],
    }
    if animations:
        doc["animations"] = animations
    if t.extras:
        doc["extras"] = t.extras
    return doc, bytes(b.blob)


def _check_savable(t: Template) -> None:
    t.check()
    if t.num_vertices == 0 or t.triangles.shape[0] == 0:
        raise ValueError(f"{t.name}: a glTF mesh needs at least one triangle")
    arrays = {"positions": t.positions, "normals": t.normals, "weights": t.weights,
              "node_translations": t.node_translations, "node_rotations": t.node_rotations,
              "node_scales": t.node_scales, "inverse_bind": t.inverse_bind}
    for clip in t.clips:
        for c, ch in enumerate(clip.channels):
            arrays[f"clip {clip.name!r} channel {c} times"] = ch.times
            arrays[f"clip {clip.name!r} channel {c} values"] = ch.values
    for what, arr in arrays.items():
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{t.name}: {what} has NaN or infinite values")


def save(template: Template, path: str | os.PathLike, root_motion: bool = False) -> None:
    """Write `template` as a binary glTF (.glb) that `load` reads back unchanged.

    A clip with root motion (its shallowest translated node gains a stride per loop, as
    `crowd.motion.pose` finds it) is written to loop in place, as glTF players loop clips:
    the stride taken out of that translation, key by key in proportion to time, and kept in
    the animation's extras ({"crowd_root_motion": {"node", "stride"}}), from which `load` puts
    it back. With `root_motion`, clips are written as they are.

    One mesh node carries the skin; the scene's roots are the template's root nodes and that
    node. POSITION gets its min/max, joints are unsigned short, weights float, indices unsigned
    int, inverse bind matrices float in glTF column-major order; every clip is one animation
    with its interpolation (clips without channels are skipped with a GltfWarning, glTF has no
    empty animation). Template.extras goes to the root `extras`. The file is written to a
    temporary file in the same folder and moved over `path`, so a reader never sees half a
    file and a failed save leaves any old file as it was.

    Raises ValueError for a template that fails `Template.check`, has no triangle, holds
    non-finite numbers or extras that are not JSON, or a path not ending in .glb.
    """
    path = Path(path)
    if path.suffix.lower() != ".glb":
        raise ValueError(f"{path}: save writes binary glTF; the name must end in .glb")
    _check_savable(template)
    doc, blob = _document(template, root_motion)
    try:
        text = json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8")
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{template.name}: Template.extras is not plain JSON ({exc})") from None
    text += b" " * (-len(text) % 4)  # the spec pads the JSON chunk with spaces
    data = b"".join([
        struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(text) + 8 + len(blob)),
        struct.pack("<I4s", len(text), b"JSON"), text,
        struct.pack("<I4s", len(blob), b"BIN\0"), blob,
    ])
    atomic_write_bytes(path, data)
