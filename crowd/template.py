"""The Template record: one skinned, animated character as plain numpy arrays.

A Template holds the bind-pose mesh, its skin (joints, inverse bind matrices, up to four
influences per vertex), the node hierarchy that drives the joints, and every animation clip.
It is what the glTF loader produces (`crowd.exchange.gltf_io.load`), what the mannequin generator
builds, and what every later stage (skinning, analysis, deformation, the GPU pipeline) reads.

Conventions (see DESIGN.md): metres, +Y up, the character faces +Z. Matrices use column
vectors (`M @ v`, translation in `M[:3, 3]`). Quaternions are glTF's `(x, y, z, w)`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import CrowdError

INTERPOLATIONS = ("STEP", "LINEAR", "CUBICSPLINE")
PATHS = ("translation", "rotation", "scale")
PATH_WIDTH = {"translation": 3, "rotation": 4, "scale": 3}


class ClipError(CrowdError, KeyError):
    """A clip asked for by a name the template does not have."""

    def __str__(self) -> str:          # KeyError's own would quote the message
        return str(self.args[0]) if self.args else ""


@dataclass
class Channel:
    """One animated property of one node.

    node : index into `Template.node_*` arrays.
    path : 'translation' | 'rotation' | 'scale'.
    interpolation : 'STEP' | 'LINEAR' | 'CUBICSPLINE'.
    times : (K,) float32, strictly increasing seconds.
    values : (K, C) float32 with C = 3 (translation, scale) or 4 (rotation, xyzw);
        for CUBICSPLINE (K, 3, C): in-tangent, value, out-tangent per key (glTF order).
    """

    node: int
    path: str
    interpolation: str
    times: np.ndarray
    values: np.ndarray


@dataclass
class Clip:
    """A named animation: channels sharing one timeline that starts at 0 s."""

    name: str
    channels: list[Channel]

    @property
    def duration(self) -> float:
        """Seconds from 0 to the last key of any channel."""
        if not self.channels:
            return 0.0
        return float(max(ch.times[-1] for ch in self.channels))


@dataclass
class Template:
    """A skinned character in its bind pose.

    positions : (V, 3) float32, bind-pose vertex positions (metres) in the space of the
        skeleton's roots. Where the file's rest pose is its bind pose moved rigidly as a whole
        (a Z-up mesh under a rotated root node), the loader applies that move, so positions
        are the rest body as it stands, +Y up.
    normals : (V, 3) float32, unit length.
    triangles : (T, 3) uint32, counter-clockwise seen from outside.
    joints : (V, 4) uint16, indices into `skin_joints` (not node indices).
    weights : (V, 4) float32, non-negative, each row sums to 1.
    node_names : M names ('' where the file has none).
    node_parents : (M,) int32, node_parents[i] < i, -1 for roots. Only the nodes that are joints
        or ancestors of joints are kept, parents before children.
    node_translations : (M, 3) float32, rest local translation.
    node_rotations : (M, 4) float32, rest local rotation quaternion (x, y, z, w).
    node_scales : (M, 3) float32, rest local scale.
    skin_joints : (J,) int32, node index of each skin joint.
    inverse_bind : (J, 4, 4) float32, column-vector inverse bind matrices.
    clips : animation clips over these nodes.
    name : a label for messages (usually the source file's name).
    extras : free-form JSON-able metadata carried through save/load (e.g. the generator's
        parameters); never read by the math.
    """

    positions: np.ndarray
    normals: np.ndarray
    triangles: np.ndarray
    joints: np.ndarray
    weights: np.ndarray
    node_names: list[str]
    node_parents: np.ndarray
    node_translations: np.ndarray
    node_rotations: np.ndarray
    node_scales: np.ndarray
    skin_joints: np.ndarray
    inverse_bind: np.ndarray
    clips: list[Clip] = field(default_factory=list)
    name: str = "template"
    extras: dict = field(default_factory=dict)

    @property
    def num_vertices(self) -> int:
        return int(self.positions.shape[0])

    @property
    def num_joints(self) -> int:
        return int(self.skin_joints.shape[0])

    @property
    def num_nodes(self) -> int:
        return int(self.node_parents.shape[0])

    def joint_names(self) -> list[str]:
        """Names of the skin joints, in skin order."""
        return [self.node_names[i] for i in self.skin_joints]

    def clip(self, name: str) -> Clip:
        """The clip called `name`; ClipError (a KeyError) listing the clips there are
        otherwise."""
        for c in self.clips:
            if c.name == name:
                return c
        raise ClipError(f"{self.name}: no clip {name!r}; clips: {[c.name for c in self.clips]}")

    def check(self) -> None:
        """Raise ValueError if the arrays disagree in shape, dtype or range.

        The loader checks file contents with messages naming the glTF field; this checks the
        record itself, for templates built in code.
        """
        v = self.num_vertices
        m = self.num_nodes
        j = self.num_joints
        expect = {
            "positions": (self.positions, (v, 3), np.float32),
            "normals": (self.normals, (v, 3), np.float32),
            "joints": (self.joints, (v, 4), np.uint16),
            "weights": (self.weights, (v, 4), np.float32),
            "node_parents": (self.node_parents, (m,), np.int32),
            "node_translations": (self.node_translations, (m, 3), np.float32),
            "node_rotations": (self.node_rotations, (m, 4), np.float32),
            "node_scales": (self.node_scales, (m, 3), np.float32),
            "skin_joints": (self.skin_joints, (j,), np.int32),
            "inverse_bind": (self.inverse_bind, (j, 4, 4), np.float32),
        }
        for fname, (arr, shape, dtype) in expect.items():
            if arr.shape != shape or arr.dtype != dtype:
                raise ValueError(
                    f"{self.name}: Template.{fname} is {arr.dtype}{arr.shape}, "
                    f"expected {np.dtype(dtype)}{shape}"
                )
        if self.triangles.ndim != 2 or self.triangles.shape[1] != 3:
            raise ValueError(f"{self.name}: Template.triangles is {self.triangles.shape}, "
                             "expected (T, 3)")
        if self.triangles.dtype != np.uint32:
            raise ValueError(f"{self.name}: Template.triangles is {self.triangles.dtype}, "
                             "expected uint32")
        if self.triangles.size and int(self.triangles.max()) >= v:
            raise ValueError(f"{self.name}: Template.triangles index {int(self.triangles.max())}"
                             f" >= vertex count {v}")
        if len(self.node_names) != m:
            raise ValueError(f"{self.name}: {len(self.node_names)} node names for {m} nodes")
        bad = np.nonzero(self.node_parents >= np.arange(m))[0]
        if bad.size:
            raise ValueError(f"{self.name}: node {int(bad[0])} has parent "
                             f"{int(self.node_parents[bad[0]])}; parents must come first")
        if j and (self.skin_joints.min() < 0 or self.skin_joints.max() >= m):
            raise ValueError(f"{self.name}: Template.skin_joints outside [0, {m})")
        if v and int(self.joints.max()) >= j:
            raise ValueError(f"{self.name}: Template.joints index {int(self.joints.max())} "
                             f">= joint count {j}")
        for clip in self.clips:
            for ch in clip.channels:
                if not 0 <= ch.node < m:
                    raise ValueError(f"{self.name}: clip {clip.name!r} animates node {ch.node},"
                                     f" outside [0, {m})")
