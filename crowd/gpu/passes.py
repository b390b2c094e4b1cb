"""The per-frame GPU passes for a crowd of one template: pose (palettes), cull (visibility,
level of detail and a compacted list of the people kept), skin (only those), draw.

Template data (vertices, baked clips, nodes, inverse binds and, for sized bodies, the sparse
deformation basis that `template_basis` builds once) is uploaded once; per-person data
(instances, palettes, skinned output) lives in buffers sized for the crowd. A storage block
may only see GL_MAX_SHADER_STORAGE_BLOCK_SIZE bytes (128 MiB on llvmpipe), so the people are
processed in chunks whose per-person ranges fit that limit; each pass binds the chunk's
ranges, and the shaders index relative to them. On a driver with large blocks this is one
dispatch per pass.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import moderngl
import numpy as np

from .. import memory
from ..motion.pose import BakedClips, Crowd
from ..sizing.body import LENGTH_CHAINS, vertex_terms
from ..template import Template
from ..transforms import to_gl
from ..view import culling, lod
from ..view.camera import Camera
from . import context, layout, shaders
from .offscreen import BACKGROUND

SKIN_PEOPLE = 8   # people per skin.comp invocation: its vertex's data is read once for them
MAX_GROUPS = 65535  # GL's guaranteed minimum of GL_MAX_COMPUTE_WORK_GROUP_COUNT per axis
# GL_SHADER_STORAGE_BUFFER_OFFSET_ALIGNMENT is at most 256 bytes by the GL 4.3 spec (moderngl
# does not report it), so 256-aligned range offsets are valid on every driver.
SSBO_OFFSET_ALIGN = 256
LOD_MAX = 4  # levels of detail the cull pass can choose from
# The most people of one pipeline skinned at level 0 and at level 1 at once (coarser levels
# have room for everyone). At 1920x1080 a level-0 person stands at least ~140 px tall and a
# level-1 one ~55 px, so a frame shows a few hundred and a few thousand of them at most; the
# caps bound the skinned output of a large crowd (100,000 people of two templates: 12 GB of
# output instead of 119). Someone past a full level takes the next one.
LEVEL_PEOPLE = (1024, 8192)
# The most bytes of one output buffer: llvmpipe crashes drawing from a vertex buffer past
# 2 GiB (seen at 2.5 GB), so a large crowd's output is split into banks of chunks, one buffer
# and one indirect multi-draw each.
OUTPUT_BANK_BYTES = 1 << 30
NO_LEVEL = 0xFFFFFFFF  # a person's last level before any was chosen: their size alone decides


@dataclass
class Chunk:
    """People [start, start + count) processed by one dispatch of each pass."""

    start: int
    count: int
    slots: tuple[int, ...] = ()      # people it may skin at each level at once
    out_base: tuple[int, ...] = ()   # first entry of its slots at each level in its bank
    bank: int = 0                    # the output buffers its slots are in


class CrowdGPU:
    """Buffers and passes for N people of one template.

    After `set_crowd`, each frame is `pose(time)`, `cull(camera)`, `skin()` and `draw(camera)`:
    the cull pass keeps the people in view, each in the next slot of its chunk, and the skin
    pass deforms and skins only those, by an indirect dispatch the cull pass sized (the CPU
    reads nothing back). `compact = False` skins everyone, seen or not (the path before
    culling moved ahead of skinning, kept as the benchmarks' baseline); `skin()` with no cull
    since the last pose keeps everyone too. `positions()` and `normals()` read the skinned
    output back per person as (N, V, 3) float32 (tests, screenshots), NaN for people not
    skinned.
    """

    def __init__(self, template: Template, baked: BakedClips,
                 ctx: moderngl.Context | None = None, max_block_bytes: int | None = None,
                 model=None, level_people: tuple[int, ...] = LEVEL_PEOPLE):
        """model : a crowd.sizing.body.BodyModel of the template, to give every person its own body
        (set_crowd then takes each person's adapted skeleton and coefficient row); None
        draws everyone with the template's body.
        level_people : the most people skinned at once at each of the finest levels
        (LEVEL_PEOPLE); the others have room for everyone."""
        self.ctx = ctx or context.headless()
        self.model = model
        self.template = template
        self.baked = baked
        self.num_vertices = template.num_vertices
        self.num_joints = template.num_joints
        self.num_nodes = template.num_nodes
        self.max_block = max_block_bytes or context.max_storage_block_bytes(self.ctx)
        self.level_people = tuple(int(x) for x in level_people)
        if any(x < 1 for x in self.level_people):
            raise ValueError(f"level_people must be positive, got {level_people}")
        self.align = SSBO_OFFSET_ALIGN
        self.root_joint = culling.root_joint(template)
        self.root_bind = culling.bind_joint_positions(template)[self.root_joint]
        self.radius = culling.reach_radius(template)
        self.levels = lod.levels_for(template)
        self.switch = lod.switch_pixels(self.levels, self.radius)
        if len(self.levels.count) > LOD_MAX:
            raise ValueError(f"{template.name}: {len(self.levels.count)} levels of detail, "
                             f"the cull pass chooses from at most {LOD_MAX}")
        # Output entries per person at each level, padded so every range starts aligned; a
        # chunk's output holds each level's slots in turn (`Chunk.slots` of them).
        per = self.align // math.gcd(self.align, 16)
        self.strides = [-(-v.size // per) * per for v in self.levels.vertices]
        self.stride = self.strides[0]
        defines = {"MAX_NODES": self.num_nodes}
        skin_defines: dict[str, object] = {"SKIN_PEOPLE": SKIN_PEOPLE}
        if model is not None:
            defines["USE_BODIES"] = 1
            self.coef_stride = int(deform_defines(model)["COEF_STRIDE"])
            skin_defines.update(USE_DEFORM=1, COEF_STRIDE=self.coef_stride)
        self.pose_prog = shaders.compute(self.ctx, "pose.comp", defines)
        self.skin_prog = shaders.compute(self.ctx, "skin.comp", skin_defines)
        self.cull_prog = shaders.compute(self.ctx, "cull.comp", {
            "LOD_MAX": LOD_MAX, "SKIN_PEOPLE": SKIN_PEOPLE, "NO_LEVEL": f"{NO_LEVEL:#x}u",
            "HYSTERESIS": f"{lod.HYSTERESIS:.6f}"})
        self.draw_prog = shaders.program(self.ctx, "crowd.vert", "mesh.frag")
        self.use_lod = True
        self.compact = True
        self._culled = False
        self.indices = self.ctx.buffer(np.concatenate(
            [self.levels.local_indices(k) for k in range(len(self.levels.count))]).tobytes())
        self.vertex_colors = self.ctx.buffer(reserve=layout.VEC4_BYTES * self.num_vertices)
        self.vertex_colors.clear()
        self.use_vertex_colors = False
        self._upload_template()
        self.count = 0
        self._chunks: list[Chunk] = []
        self._people: list[moderngl.Buffer] = []
        self._bodies: dict[str, moderngl.Buffer] = {}

    # -- set-up -------------------------------------------------------------------------------

    def _upload_template(self) -> None:
        t = self.template
        v = layout.VERTEX.zeros(t.num_vertices)
        v["position"][:, :3] = t.positions
        # The template vertex it is, which the skin pass passes on to the draw (its colour in
        # segment pictures, at any level).
        v["position"][:, 3] = np.arange(t.num_vertices)
        v["normal"][:, :3] = t.normals
        v["joints"] = t.joints
        v["weights"] = t.weights
        b = self.baked
        frames = layout.NODE_TRS.zeros(b.translations.shape[0] * self.num_nodes)
        frames["translation"][:, :3] = b.translations.reshape(-1, 3)
        frames["rotation"] = b.rotations.reshape(-1, 4)
        frames["scale"][:, :3] = b.scales.reshape(-1, 3)
        clips = layout.CLIP_INFO.zeros(len(b.names))
        clips["frames"][:, 0] = b.first * self.num_nodes
        clips["frames"][:, 1] = b.count
        clips["frames"][:, 2] = b.root + 1
        clips["timing"][:, 0] = b.rate
        clips["timing"][:, 1] = b.duration
        clips["stride"][:, :3] = b.stride
        clips["root_rest"][:, :3] = b.root_rest
        nodes = np.zeros((max(self.num_nodes, self.num_joints), 4), np.int32)
        nodes[:self.num_nodes, 0] = t.node_parents
        nodes[:self.num_joints, 1] = t.skin_joints
        ibm = to_gl(t.inverse_bind)
        static = [("CLIP_FRAMES", frames), ("CLIPS", clips), ("NODES", nodes),
                  ("INVERSE_BIND", ibm)]
        # Each level's vertices (and their basis rows, whose terms all levels share) apart.
        per_level = [{"VERTICES": v[ids]} for ids in self.levels.vertices]
        if self.model is not None:
            bv, terms = template_basis(self.ctx, self.model, self.max_block)
            static += [("BASIS_TERMS", terms)]
            for data, ids in zip(per_level, self.levels.vertices, strict=True):
                data["BASIS_VERTICES"] = bv[ids]
        for name, data in static + [item for level in per_level for item in level.items()]:
            if data.nbytes > self.max_block:
                raise ValueError(f"{t.name}: {name.lower()} need {data.nbytes} bytes, more than "
                                 f"one storage block may hold here ({self.max_block})")
        self._static = {name: self.ctx.buffer(data.tobytes()) for name, data in static}
        self._level_static = [{name: self.ctx.buffer(data.tobytes())
                               for name, data in level.items()} for level in per_level]

    def _per_person_bytes(self) -> dict[str, int]:
        return {"INSTANCES": layout.INSTANCE.dtype.itemsize,
                "PALETTE": layout.VEC4_BYTES * layout.PALETTE_ROWS * self.num_joints,
                "COMMANDS": layout.DRAW_COMMAND.dtype.itemsize,
                "SKIN_LIST": layout.FLOAT_BYTES * len(self.strides),
                "LAST_LEVELS": layout.FLOAT_BYTES,
                **({"COEFFICIENTS": layout.FLOAT_BYTES * self.coef_stride,
                    "BODY_NODES": layout.VEC4_BYTES * self.num_nodes,
                    "BODY_INVERSE_BIND": layout.MAT4_BYTES * self.num_joints}
                   if self.model is not None else {})}

    def level_share(self) -> list[float]:
        """The share of the people that may be skinned at each level at once (the coarsest:
        everyone)."""
        n, last = max(self.count, 1), len(self.strides) - 1
        return [min(1.0, self.level_people[k] / n) if k < min(len(self.level_people), last)
                else 1.0 for k in range(len(self.strides))]

    def chunks(self) -> list[Chunk]:
        """The people's chunks, as set_crowd split them."""
        return self._chunks

    def _split(self) -> list[Chunk]:
        """Split the people so every per-person range of a chunk, and each level's slots of
        its output, fit a storage block, every range starting at an aligned offset, and the
        output of a bank of chunks fits OUTPUT_BANK_BYTES."""
        per = self._per_person_bytes()
        size = min(self.max_block // b for b in per.values())
        share = self.level_share()
        for k, stride in enumerate(self.strides):   # ceil(share * size) slots of stride
            size = min(size, int((self.max_block // (layout.VEC4_BYTES * stride) - 1)
                                 / share[k]))
        size = min(size, MAX_GROUPS)  # the pose and cull passes run one invocation per person
        bank = OUTPUT_BANK_BYTES // layout.VEC4_BYTES - sum(self.strides)   # ceil's slack
        size = min(size, int(bank / sum(sh * st for sh, st in zip(share, self.strides,
                                                                   strict=True))))
        # Chunk starts must be aligned in every per-person buffer.
        step = 1
        for b in per.values():
            need = self.align // math.gcd(self.align, b)
            step = step * need // math.gcd(step, need)
        size = max(step, size // step * step)
        out, bank, base = [], 0, 0
        for s in range(0, self.count, size):
            count = min(size, self.count - s)
            slots = tuple(min(count, math.ceil(share[k] * count))
                          for k in range(len(self.strides)))
            entries = sum(c * st for c, st in zip(slots, self.strides, strict=True))
            if base and (base + entries) * layout.VEC4_BYTES > OUTPUT_BANK_BYTES:
                bank, base = bank + 1, 0
            starts = tuple(base + sum(slots[j] * self.strides[j] for j in range(k))
                           for k in range(len(self.strides)))
            base += entries
            out.append(Chunk(s, count, slots, starts, bank))
        return out

    def banks(self) -> list[tuple[int, int, int]]:
        """(first person, people, vec4 entries of each of its output buffers) per bank."""
        out: dict[int, list[int]] = {}
        for ch in self.chunks():
            entries = sum(c * st for c, st in zip(ch.slots, self.strides, strict=True))
            b = out.setdefault(ch.bank, [ch.start, 0, 0])
            b[1] += ch.count
            b[2] += entries
        return [tuple(b) for _, b in sorted(out.items())]

    def output_entries(self) -> int:
        """vec4 entries of the output (positions, and as many normals): every chunk's slots."""
        return sum(b[2] for b in self.banks())

    @staticmethod
    def _instance_records(crowd: Crowd, colors: np.ndarray | None) -> np.ndarray:
        n = len(crowd)
        inst = layout.INSTANCE.zeros(n)
        inst["placement"][:, :3] = crowd.position
        inst["placement"][:, 3] = crowd.heading
        inst["timing"][:, 0] = crowd.phase
        inst["timing"][:, 1] = crowd.speed
        inst["timing"][:, 2] = crowd.clip
        inst["extra"][:, 0] = crowd.lanes()
        inst["extra"][:, 1] = crowd.root_scale if crowd.has_bodies else 1.0
        inst["color"][:, :3] = colors if colors is not None else 0.6
        inst["color"][:, 3] = 1.0
        return inst

    def update_instances(self, crowd: Crowd, colors: np.ndarray | None = None) -> None:
        """Rewrite the same people's places, headings, timing and colours (one buffer write;
        their bodies and buffers stay)."""
        if len(crowd) != self.count:
            raise ValueError(f"update_instances takes the {self.count} people set_crowd "
                             f"uploaded, got {len(crowd)}")
        self.instances.write(self._instance_records(crowd, colors).tobytes())

    def set_crowd(self, crowd: Crowd, colors: np.ndarray | None = None,
                  coefficients: np.ndarray | None = None) -> None:
        """Upload N people (replacing any before) and size the per-person buffers.

        With a body model: crowd carries each person's adapted skeleton (node_delta,
        root_scale, inverse_bind) and coefficients (N, C) are their deformation rows
        (crowd.sizing.body.coefficients)."""
        n = len(crowd)
        if (self.model is not None) != crowd.has_bodies or \
                (self.model is not None) != (coefficients is not None):
            raise ValueError("a CrowdGPU with a body model needs people with bodies and their "
                             "coefficients; one without takes neither")
        inst = self._instance_records(crowd, colors)
        for buf in self._people:
            buf.release()
        per = self._per_person_bytes()
        self.count = n
        self._chunks = self._split()
        need = n * sum(per.values()) + 2 * layout.VEC4_BYTES * self.output_entries()
        if context.is_software(self.ctx):    # its buffers are this machine's memory
            memory.require(need, f"{n:,} people of {self.template.name} on "
                                 f"{context.renderer_name(self.ctx)}")
        self.instances = self.ctx.buffer(inst.tobytes())
        # Cleared on creation: uninitialised GPU memory must never be read back.
        self.palette = self.ctx.buffer(reserve=max(per["PALETTE"] * n, 16))
        banks = self.banks() or [(0, 0, 0)]
        self.out_positions = [self.ctx.buffer(reserve=max(layout.VEC4_BYTES * e, 16))
                              for _, _, e in banks]
        self.out_normals = [self.ctx.buffer(reserve=max(layout.VEC4_BYTES * e, 16))
                            for _, _, e in banks]
        self._bank_people = [(first, people) for first, people, _ in banks]
        self.commands = self.ctx.buffer(reserve=max(per["COMMANDS"] * n, 16))
        self.skin_list = self.ctx.buffer(reserve=max(per["SKIN_LIST"] * n, 16))
        self.last_levels = self.ctx.buffer(np.full(max(n, 4), NO_LEVEL, np.uint32).tobytes())
        self.batches = self.ctx.buffer(reserve=layout.SKIN_BATCH.dtype.itemsize * LOD_MAX
                                       * max(len(self.chunks()), 1))
        for buf in (self.palette, *self.out_positions, *self.out_normals, self.commands,
                    self.skin_list, self.batches):
            buf.clear()
        self._culled = False
        self._people = [self.instances, self.palette, *self.out_positions, *self.out_normals,
                        self.commands, self.skin_list, self.batches, self.last_levels]
        self._bodies = {}
        if self.model is not None:
            coef = np.zeros((n, self.coef_stride), np.float32)
            coef[:, :coefficients.shape[1]] = coefficients
            delta = np.zeros((n, self.num_nodes, 4), np.float32)
            delta[..., :3] = crowd.node_delta
            ibm = to_gl(crowd.inverse_bind)
            self._bodies = {"COEFFICIENTS": self.ctx.buffer(coef.tobytes()),
                            "BODY_NODES": self.ctx.buffer(delta.tobytes()),
                            "BODY_INVERSE_BIND": self.ctx.buffer(ibm.tobytes())}
            self._people += list(self._bodies.values())
        color = (self.instances, layout.INSTANCE.attribute("color"), "a_color")
        self.vaos = [self.ctx.vertex_array(
            self.draw_prog, [(pos, "4f", "a_position"), (nrm, "4f", "a_normal"), color],
            index_buffer=self.indices, index_element_size=4)
            for pos, nrm in zip(self.out_positions, self.out_normals, strict=True)]
        self._people += self.vaos

    # -- passes -------------------------------------------------------------------------------

    def _bind_static(self, *names: str) -> None:
        for name in names:
            self._static[name].bind_to_storage_buffer(layout.BINDINGS[name])

    def _bind_output(self, chunk: Chunk, level: int) -> None:
        for buf, name in ((self.out_positions[chunk.bank], "OUT_POSITIONS"),
                          (self.out_normals[chunk.bank], "OUT_NORMALS")):
            buf.bind_to_storage_buffer(layout.BINDINGS[name],
                                       offset=chunk.out_base[level] * layout.VEC4_BYTES,
                                       size=chunk.slots[level] * self.strides[level]
                                       * layout.VEC4_BYTES)

    def _bind_chunk(self, chunk: Chunk, *names: str) -> None:
        per = self._per_person_bytes()
        bufs = {"INSTANCES": self.instances, "PALETTE": self.palette,
                "COMMANDS": self.commands, "SKIN_LIST": self.skin_list,
                "LAST_LEVELS": self.last_levels, **self._bodies}
        for name in names:
            bufs[name].bind_to_storage_buffer(layout.BINDINGS[name], offset=chunk.start *
                                              per[name], size=chunk.count * per[name])

    def pose(self, time: float) -> None:
        """Pose pass: every person's palette at world time `time` (s)."""
        self._bind_static("CLIP_FRAMES", "CLIPS", "NODES", "INVERSE_BIND")
        prog = self.pose_prog
        prog["u_time"].value = float(time)
        prog["u_joints"].value = self.num_joints
        bodies = ("BODY_NODES", "BODY_INVERSE_BIND") if self.model is not None else ()
        for chunk in self.chunks():
            self._bind_chunk(chunk, "INSTANCES", "PALETTE", *bodies)
            prog["u_count"].value = chunk.count
            prog.run(group_x=-(-chunk.count // layout.POSE_GROUP))
        self.ctx.memory_barrier(moderngl.SHADER_STORAGE_BARRIER_BIT)
        self._culled = False

    def skin(self) -> None:
        """Skin pass: the vertices and normals of the people the last cull pass kept (everyone,
        when none ran since the last pose) into their slots of the output buffers."""
        if not self._culled:
            self.cull(None)
        prog = self.skin_prog
        deform = ()
        if self.model is not None:
            self._bind_static("BASIS_TERMS")
            deform = ("COEFFICIENTS",)
        prog["u_joints"].value = self.num_joints
        self.batches.bind_to_storage_buffer(layout.BINDINGS["SKIN_BATCHES"])
        size = layout.SKIN_BATCH.dtype.itemsize
        # One dispatch per chunk and level, each as large as the cull pass made it (none for a
        # level nobody got).
        for c, chunk in enumerate(self.chunks()):
            self._bind_chunk(chunk, "PALETTE", "SKIN_LIST", *deform)
            for k, stride in enumerate(self.strides):
                for name, buf in self._level_static[k].items():
                    buf.bind_to_storage_buffer(layout.BINDINGS[name])
                self._bind_output(chunk, k)
                prog["u_vertices"].value = int(self.levels.vertices[k].size)
                prog["u_stride"].value = stride
                prog["u_list_base"].value = k * chunk.count
                prog["u_chunk"].value = c * LOD_MAX + k
                prog.run_indirect(self.batches, offset=(c * LOD_MAX + k) * size)
        self.ctx.memory_barrier(moderngl.SHADER_STORAGE_BARRIER_BIT
                                | moderngl.VERTEX_ATTRIB_ARRAY_BARRIER_BIT)

    def cull(self, camera: Camera | None) -> None:
        """Cull pass: one indirect draw command per person, with no instance when its
        bounding sphere is outside the camera's frustum, and the people kept for the skin
        pass (those in view; everyone with `compact` off or no camera, level 0 then)."""
        prog = self.cull_prog
        keep_all = camera is None or not self.compact
        chunks = self.chunks()
        if (keep_all or not self.use_lod) and any(c.slots[0] < c.count for c in chunks):
            raise ValueError(
                f"{self.template.name}: skinning {'everyone' if keep_all else 'everyone in view'}"
                f" at level 0 needs room for {self.count} people there; this pipeline holds "
                f"{self.level_people[0]} (level_people)")
        batch = layout.SKIN_BATCH.zeros((max(len(chunks), 1), LOD_MAX))
        sizes = [v.size for v in self.levels.vertices]
        batch["dispatch"][:, :len(sizes), 0] = -(-np.array(sizes) // layout.SKIN_GROUP)
        batch["dispatch"][..., 2] = 1
        if keep_all:   # everyone at level 0, in their own slot
            counts = np.array([c.count for c in chunks], dtype=np.int64)
            batch["dispatch"][:len(chunks), 0, 1] = -(-counts // SKIN_PEOPLE)
            batch["kept"][:len(chunks), 0, 0] = counts
        self.batches.write(batch.tobytes())
        self.batches.bind_to_storage_buffer(layout.BINDINGS["SKIN_BATCHES"])
        prog["u_keep_all"].value = keep_all
        if camera is None:   # no frustum: every plane passes everything, at level 0
            planes = np.tile(np.float32([0.0, 0.0, 0.0, 1.0]), (6, 1))
            eye, ppr = (0.0, 0.0, 0.0), 1e30
        else:
            planes = culling.frustum_planes(camera.view_proj).astype(np.float32)
            eye, ppr = tuple(float(x) for x in camera.eye), pixels_per_radian(camera)
        prog["u_planes"].write(planes.tobytes())
        prog["u_joints"].value = self.num_joints
        prog["u_root_joint"].value = self.root_joint
        prog["u_root_bind"].value = tuple(float(x) for x in self.root_bind)
        prog["u_radius"].value = self.radius
        prog["u_eye"].value = eye
        prog["u_pixels_per_radian"].value = ppr
        levels = len(self.levels.count) if self.use_lod else 1
        pad = LOD_MAX - len(self.levels.count)
        prog["u_levels"].value = levels
        prog["u_lod_first"].value = tuple(int(x) for x in self.levels.first) + (0,) * pad
        prog["u_lod_count"].value = tuple(int(x) for x in self.levels.count) + (0,) * pad
        prog["u_lod_pixels"].value = self.switch + (0.0,) * (LOD_MAX - len(self.switch))
        prog["u_lod_stride"].value = tuple(self.strides) + (0,) * pad
        for c, chunk in enumerate(chunks):
            self._bind_chunk(chunk, "PALETTE", "COMMANDS", "SKIN_LIST", "LAST_LEVELS")
            prog["u_count"].value = chunk.count
            prog["u_first"].value = chunk.start
            prog["u_chunk"].value = c
            prog["u_output_base"].value = chunk.out_base + (0,) * pad
            prog["u_lod_slots"].value = chunk.slots + (0,) * pad
            prog.run(group_x=-(-chunk.count // layout.POSE_GROUP))
        self.ctx.memory_barrier(moderngl.SHADER_STORAGE_BARRIER_BIT
                                | moderngl.COMMAND_BARRIER_BIT)
        self._culled = True

    def forget_levels(self) -> None:
        """Let the next cull pass choose everyone's level by size alone (no hysteresis from
        the last frame): after a change of switch sizes, say."""
        self.last_levels.write(np.full(max(self.count, 4), NO_LEVEL, np.uint32).tobytes())

    def set_vertex_colors(self, colors: np.ndarray | None) -> None:
        """Colour every person per template vertex ((V, 3) linear RGB), or None for each
        person's own colour."""
        self.use_vertex_colors = colors is not None
        if colors is not None:
            c = np.ones((self.num_vertices, 4), np.float32)
            c[:, :3] = colors
            self.vertex_colors.write(c.tobytes())

    def draw(self, camera: Camera) -> None:
        """Draw every person's command into the bound framebuffer (one indirect multi-draw per
        output bank; culled people have no instance and cost nothing)."""
        prog = self.draw_prog
        prog["u_view_proj"].write(to_gl(camera.view_proj).tobytes())
        prog["u_eye"].value = tuple(float(x) for x in camera.eye)
        prog["u_vertex_colors"].value = self.use_vertex_colors
        self.vertex_colors.bind_to_storage_buffer(layout.BINDINGS["VERTEX_COLORS"])
        for vao, (first, people) in zip(self.vaos, self._bank_people, strict=True):
            if people:
                vao.render_indirect(self.commands, moderngl.TRIANGLES, count=people,
                                    first=first)

    def commands_array(self) -> np.ndarray:
        """(N,) layout.DRAW_COMMAND records the last cull pass wrote."""
        return np.frombuffer(self.commands.read(), layout.DRAW_COMMAND.dtype)[:self.count].copy()

    def visible(self) -> np.ndarray:
        """(N,) bool: which people the last cull pass kept."""
        return self.commands_array()["instance_count"] > 0

    # -- read-back ----------------------------------------------------------------------------

    def _read(self, bufs: list[moderngl.Buffer], first: int, count: int | None) -> np.ndarray:
        count = self.count - first if count is None else count
        cmd = self.commands_array()[first:first + count]
        level = self.level_of(cmd)
        starts = [f for f, _ in self._bank_people]
        out = np.full((count, self.num_vertices, 3), np.nan, np.float32)
        for i in np.nonzero(cmd["base_vertex"] >= 0)[0]:
            ids = self.levels.vertices[level[i]]
            buf = bufs[int(np.searchsorted(starts, first + i, side="right")) - 1]
            raw = buf.read(size=ids.size * layout.VEC4_BYTES,
                           offset=int(cmd["base_vertex"][i]) * layout.VEC4_BYTES)
            out[i, ids] = np.frombuffer(raw, np.float32).reshape(ids.size, 4)[:, :3]
        return out

    def level_of(self, commands: np.ndarray | None = None) -> np.ndarray:
        """(N,) the level of detail of each person's command (the last cull pass's)."""
        cmd = self.commands_array() if commands is None else commands
        return np.searchsorted(self.levels.first, cmd["first_index"], side="right") - 1

    def skinned(self) -> np.ndarray:
        """(N,) bool: the people the last skin pass skinned (their slot's output)."""
        return self.commands_array()["base_vertex"] >= 0

    def positions(self, first: int = 0, count: int | None = None) -> np.ndarray:
        """(n, V, 3) float32 skinned positions of people [first, first + count) (default all)
        from the last skin pass, NaN for people it did not skin and, at a coarser level of
        detail, for the template vertices the level does not have."""
        return self._read(self.out_positions, first, count)

    def normals(self, first: int = 0, count: int | None = None) -> np.ndarray:
        """(n, V, 3) float32 skinned unit normals, as `positions`."""
        return self._read(self.out_normals, first, count)

    def palettes(self) -> np.ndarray:
        """(N, J, 4, 4) float32 palettes of the last pose pass (column-vector matrices)."""
        rows = np.frombuffer(self.palette.read(), np.float32).reshape(
            self.count, self.num_joints, layout.PALETTE_ROWS, 4)
        out = np.zeros((self.count, self.num_joints, 4, 4), np.float32)
        out[..., :layout.PALETTE_ROWS, :] = rows
        out[..., 3, 3] = 1.0
        return out

    def release(self) -> None:
        for buf in [self.indices, self.vertex_colors, *self._people, *self._static.values(),
                    *(b for level in self._level_static for b in level.values())]:
            buf.release()
        self._people = []
        self._static = {}


def deform_defines(model) -> dict[str, int]:
    """The coefficient layout of a crowd.sizing.body model as defines for common/deform.glsl."""
    lay = model.layout
    return {"COEF_ROOT": lay.root.start, "COEF_K": lay.k.start,
            "COEF_RADIAL": lay.radial.start, "COEF_HEAD": lay.head,
            "COEF_ALPHA": lay.alpha.start, "COEF_BETA": lay.beta.start,
            "COEF_LOWER": lay.lower.start, "COEF_CROSS": lay.cross.start,
            "COEF_FLOOR": lay.floor, "KNOTS": lay.knots, "TRUNK_KNOTS": lay.trunk,
            "DEFORM_BONES": lay.bones, "LENGTH_CHAINS": layout.LENGTH_CHAIN_COUNT,
            "COEF_STRIDE": -(-lay.size // 4) * 4}


def pack_deform_vertices(model) -> tuple[np.ndarray, np.ndarray]:
    """The body-independent deformation terms of every template vertex (crowd.sizing.body's
    vertex_terms) as DeformVertex records, and the DeformBone table."""
    b = model.bone_joint.shape[0]
    if b > layout.MAX_DEFORM_BONES or len(LENGTH_CHAINS) != layout.LENGTH_CHAIN_COUNT:
        raise ValueError(f"{model.name}: {b} deformation bones and {len(LENGTH_CHAINS)} length "
                         f"chains; the GPU layout holds {layout.MAX_DEFORM_BONES} and "
                         f"{layout.LENGTH_CHAIN_COUNT}")
    tm = vertex_terms(model, np.arange(model.template.num_vertices))
    v = model.template.num_vertices
    dv = layout.DEFORM_VERTEX.zeros(v)
    dv["limb"] = tm.limb + 1
    dv["knot"] = tm.lo
    dv["head"] = tm.head
    dv["grad_w"][..., :3], dv["grad_w"][..., 3] = tm.grad, tm.weight
    dv["d_sb"][..., :3], dv["d_sb"][..., 3] = tm.d, tm.sb
    dv["rho_dsb"][..., :3], dv["rho_dsb"][..., 3] = tm.rho, tm.dsb
    dv["axis"][..., :3] = tm.axis
    s = np.zeros((v, layout.MAX_DEFORM_BONES))
    ds = np.zeros((v, layout.MAX_DEFORM_BONES))
    s[:, :b], ds[:, :b] = tm.s, tm.ds
    dv["s"] = s.reshape(v, -1, 4)
    dv["ds"] = ds.reshape(v, -1, 4)
    dv["chain_w"][..., :3], dv["chain_w"][..., 3] = tm.gc, tm.wc
    dv["chain_beta"][..., :3], dv["chain_beta"][..., 3] = tm.dbeta, tm.beta
    dv["girdle"][:, 0], dv["girdle"][:, 1] = tm.gam, tm.dgam
    dv["trunk_w"][:, :3], dv["trunk_w"][:, 3] = tm.gt, tm.wt
    dv["huzt"] = np.stack([tm.h, tm.u, tm.z, tm.t], axis=1)
    dv["trunk_knot"][:, 0] = tm.tlo
    dv["trunk_prof"] = np.stack([tm.ts, tm.dts, tm.pi, tm.dpi], axis=1)
    dv["blend"] = np.stack([tm.sig, tm.big_sig, tm.psi, tm.psi_h], axis=1)
    dv["blend2"][:, 0], dv["blend2"][:, 1], dv["blend2"][:, 2] = tm.psi_u, tm.psi_z, tm.dpi_u
    # Sorted by chain so each chain's bones are one range; the girdle bones once more at the
    # end (they also widen the torso); bones of no chain left out.
    order = [i for c in range(len(LENGTH_CHAINS)) for i in np.nonzero(model.bone_chain == c)[0]]
    order += list(np.nonzero(model.bone_girdle)[0])
    bones = layout.DEFORM_BONE.zeros(len(order))
    bones["axis"][:, :3] = model.bone_axis[order]
    bones["info"][:, 0] = model.bone_chain[order] + 1
    bones["info"][:, 1] = model.bone_girdle[order]
    bones["info"][:, 2] = order
    return dv, bones


def tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit tangents t_a, t_b (V, 3) float64 with t_a x t_b = n for unit normals n (V, 3)."""
    n = np.asarray(normals, np.float64)
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    ta = np.cross(n, helper)
    ta /= np.maximum(np.linalg.norm(ta, axis=1, keepdims=True), 1e-30)
    return ta, np.cross(n, ta)


def template_basis(ctx: moderngl.Context, model, max_block: int
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The sparse deformation basis of a crowd.sizing.body model: BasisVertex records (V,) and the
    BasisTerm records they point at, evaluated on the GPU by deform_basis.comp (the closed
    form, one unit coefficient at a time) and kept where a coefficient moves the vertex or
    its tangents at all. Cached on the model: it depends on nothing else."""
    if "gpu_basis" in model.cache:
        return model.cache["gpu_basis"]
    t = model.template
    v = t.num_vertices
    defs = deform_defines(model)
    stride, size = int(defs["COEF_STRIDE"]), model.layout.size
    dv, bones = pack_deform_vertices(model)
    prog = shaders.compute(ctx, "deform_basis.comp", defs)
    tr = model.trunk
    prog["u_trunk_up"].value = tuple(float(x) for x in tr.up)
    prog["u_trunk_left"].value = tuple(float(x) for x in tr.left)
    prog["u_trunk_front"].value = tuple(float(x) for x in tr.front)
    prog["u_trunk_slope"].value = tuple(float(x) for x in tr.slope)
    for name, value in chain_ranges(model).items():
        prog[name].value = value
    prog["u_vertices"].value = v
    ta, tb = tangent_frames(t.normals)
    per_row = 4 * layout.VEC4_BYTES * v  # four vec4 per vertex
    if max(dv.nbytes, per_row) > max_block:
        raise ValueError(f"{t.name}: {v} vertices need {max(dv.nbytes, per_row)} bytes of "
                         f"deformation data in one storage block; this driver allows "
                         f"{max_block}")
    rows_per = max(1, min(size, max_block // per_row, MAX_GROUPS))
    bufs = [ctx.buffer(dv.tobytes()), ctx.buffer(bones.tobytes())]
    bufs[0].bind_to_storage_buffer(layout.BINDINGS["DEFORM_VERTICES"])
    bufs[1].bind_to_storage_buffer(layout.BINDINGS["DEFORM_BONES"])
    found = []  # per block: (vertex, coefficient, disp, J t_a - t_a, J t_b - t_b)
    try:
        for r0 in range(0, size, rows_per):
            n = min(rows_per, size - r0)
            eye = np.zeros((n, stride), np.float32)
            eye[np.arange(n), r0 + np.arange(n)] = 1.0
            coef, out = ctx.buffer(eye.tobytes()), ctx.buffer(reserve=n * per_row)
            bufs += [coef, out]
            coef.bind_to_storage_buffer(layout.BINDINGS["COEFFICIENTS"])
            out.bind_to_storage_buffer(layout.BINDINGS["BASIS_OUT"])
            prog["u_rows"].value = n
            prog.run(group_x=-(-v // layout.SKIN_GROUP), group_y=n)
            a = np.frombuffer(out.read(), np.float32).reshape(n, v, 4, 4)[..., :3]
            jac = np.swapaxes(a[:, :, 1:], -1, -2).astype(np.float64)   # (n, V, 3, 3) rows
            disp = a[:, :, 0]
            ja = np.einsum("rvij,vj->rvi", jac, ta)
            jb = np.einsum("rvij,vj->rvi", jac, tb)
            r, vi = np.nonzero((disp != 0).any(-1) | (ja != 0).any(-1) | (jb != 0).any(-1))
            found.append((vi, r + r0, disp[r, vi], ja[r, vi], jb[r, vi]))
    finally:
        for b in bufs:
            b.release()
    vi, ci, disp, ja, jb = (np.concatenate(x) for x in zip(*found, strict=True))
    order = np.lexsort((ci, vi))
    terms = layout.BASIS_TERM.zeros(order.size)
    terms["disp"][:, :3], terms["disp"][:, 3] = disp[order], ci[order]
    terms["ja"][:, :3], terms["jb"][:, :3] = ja[order], jb[order]
    count = np.bincount(vi, minlength=v)
    bv = layout.BASIS_VERTEX.zeros(v)
    bv["tangent_a"][:, :3], bv["tangent_b"][:, :3] = ta, tb
    bv["terms"][:, 0] = np.concatenate([[0], np.cumsum(count)[:-1]])
    bv["terms"][:, 1] = count
    model.cache["gpu_basis"] = bv, terms
    return bv, terms


def chain_ranges(model) -> dict[str, object]:
    """Uniforms of common/deform.glsl: each length chain's range in the sorted bone table,
    and the girdle copies' range (see pack_deform_vertices)."""

    count = [int((model.bone_chain == c).sum()) for c in range(len(LENGTH_CHAINS))]
    first = list(np.concatenate([[0], np.cumsum(count)[:-1]]).astype(int))
    return {"u_chain_first": tuple(first), "u_chain_count": tuple(count),
            "u_girdle_first": int(sum(count)), "u_girdle_count": int(model.bone_girdle.sum())}


def pixels_per_radian(camera: Camera) -> float:
    """Picture height / 2 / tan(fov_y / 2): a small angle's size in pixels."""
    return camera.height / 2 * float(camera.proj[1, 1])


def draw_floor(ctx: moderngl.Context, camera: Camera, centre: np.ndarray, half: float) -> None:
    """A square of floor at y = 0 (side 2 * half m around centre's xz), fading with distance."""
    prog = shaders.program(ctx, "floor.vert", "floor.frag")
    prog["u_view_proj"].write(to_gl(camera.view_proj).tobytes())
    prog["u_eye"].value = tuple(float(x) for x in camera.eye)
    prog["u_centre"].value = (float(centre[0]), float(centre[2]))
    prog["u_half"].value = float(half)
    prog["u_background"].value = BACKGROUND
    prog["u_fade"].value = 0.8 * float(half)
    vao = _floor_vao(ctx, prog)
    vao.render(moderngl.TRIANGLE_STRIP, vertices=4)


@functools.lru_cache(maxsize=2)
def _floor_vao(ctx: moderngl.Context, prog: moderngl.Program) -> moderngl.VertexArray:
    return ctx.vertex_array(prog, [])


def pipelines_for(groups, ctx: moderngl.Context | None = None,
                  level_people: tuple[int, ...] = LEVEL_PEOPLE) -> list[CrowdGPU]:
    """One pipeline per group of people on one template (`crowd.scene.people.build_groups`),
    its crowd, colours and bodies uploaded; `level_people` as CrowdGPU takes it."""
    out = []
    for g in groups:
        gpu = CrowdGPU(g.template, g.baked, ctx=ctx, model=g.model, level_people=level_people)
        gpu.set_crowd(g.crowd, g.colors, g.coefficients)
        out.append(gpu)
    return out


def draw_frame(pipelines: list[CrowdGPU], time: float, camera: Camera,
               fbo: moderngl.Framebuffer, floor: bool = True) -> None:
    """Pose, cull and skin every pipeline, then draw the floor and them all into `fbo` (an
    offscreen target or a window's screen)."""
    if not pipelines:
        raise ValueError("draw_frame needs at least one pipeline")
    for p in pipelines:
        p.pose(time)
        p.cull(camera)
        p.skin()
    draw_people(pipelines, camera, fbo, floor)


def draw_people(pipelines: list[CrowdGPU], camera: Camera, fbo: moderngl.Framebuffer,
                floor: bool = True) -> None:
    """The draw pass alone: the floor and every pipeline's people, as their last pose, skin
    and cull passes left them, into `fbo`."""
    ctx = pipelines[0].ctx
    fbo.use()
    ctx.enable(moderngl.DEPTH_TEST)
    ctx.disable(moderngl.CULL_FACE)
    fbo.clear(*BACKGROUND, 1.0, depth=1.0)
    if floor:
        ahead = camera.eye + np.linalg.inv(camera.view)[:3, :3] @ np.array([0.0, 0.0, -1.0])
        draw_floor(ctx, camera, ahead, half=max(150.0, 8.0 * float(camera.eye[1])))
    for p in pipelines:
        p.draw(camera)


def render_frame(pipelines: list[CrowdGPU], time: float, camera: Camera,
                 floor: bool = True) -> np.ndarray:
    """One whole frame offscreen -> (H, W, 3) uint8, row 0 at the top."""
    ctx = pipelines[0].ctx if pipelines else None
    if ctx is None:
        raise ValueError("render_frame needs at least one pipeline")
    fbo, resolve = frame_targets(ctx, camera.width, camera.height)
    draw_frame(pipelines, time, camera, fbo, floor)
    ctx.copy_framebuffer(resolve, fbo)
    h, w = camera.height, camera.width
    rgb = np.frombuffer(resolve.read(components=3, alignment=1), np.uint8).reshape(h, w, 3)
    context.check_gl_error(ctx, "crowd frame")
    return np.ascontiguousarray(rgb[::-1])


def frame_targets(ctx: moderngl.Context, w: int, h: int, samples: int | None = None
                  ) -> tuple[moderngl.Framebuffer, moderngl.Framebuffer]:
    """The frame a crowd is drawn into (multisampled on a GPU: `samples`, by default what
    `context.frame_samples` picks) and the plain one it resolves to, w x h, cached."""
    return _frame_targets(ctx, w, h, context.frame_samples(ctx)[0] if samples is None
                          else samples)


@functools.lru_cache(maxsize=4)
def _frame_targets(ctx: moderngl.Context, w: int, h: int, samples: int
                   ) -> tuple[moderngl.Framebuffer, moderngl.Framebuffer]:
    # Kept alive, as in offscreen.py: releasing a bound framebuffer trips the next one.
    ms = ctx.framebuffer([ctx.renderbuffer((w, h), 4, samples=samples)],
                         ctx.depth_renderbuffer((w, h), samples=samples))
    return ms, ctx.framebuffer([ctx.renderbuffer((w, h), 4)])
