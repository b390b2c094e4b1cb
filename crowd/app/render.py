"""`crowd render`: one template, posed by the numpy reference at one time, drawn offscreen."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import CrowdError
from ..template import Template
from ..view.camera import Camera


@dataclass
class Frame:
    """A posed template and the picture of it.

    positions : (V, 3) float64 posed vertices; camera : the camera that drew them;
    rgb : (H, W, 3) uint8; coverage : (H, W) bool.
    """

    positions: np.ndarray
    camera: Camera
    rgb: np.ndarray
    coverage: np.ndarray


def pick_clip(template: Template, clip: str | None) -> str | None:
    """'none' -> bind pose; None -> 'walk' when present, else the first clip, else bind pose."""
    if clip == "none":
        return None
    if clip is not None:
        template.clip(clip)  # KeyError listing the clips if absent
        return clip
    names = [c.name for c in template.clips]
    if "walk" in names:
        return "walk"
    return names[0] if names else None


def render_frame(template: Template, clip: str | None, time: float,
                 size: tuple[int, int], view: str = "three_quarter") -> Frame:
    """Pose `template` with `clip` at `time` seconds and draw it framed in a picture."""
    from ..gpu.offscreen import render_meshes
    from ..motion.skinning import pose_template

    posed = pose_template(template, clip, np.array([time]))
    pos, nrm = posed.positions[0], posed.normals[0]
    cam = Camera.framing(pos, size[0], size[1], view=view)
    pic = render_meshes(pos, nrm, template.triangles, cam)
    return Frame(pos, cam, pic.rgb, pic.coverage)


def render_template(template: str | Path | None = None, clip: str | None = None,
                    time: float = 0.0, size: tuple[int, int] = (800, 1000),
                    view: str = "three_quarter", out: str | Path = "out/render.png") -> Path:
    """Load (or take the default mannequin), render, write the PNG atomically; returns its
    path."""
    from ..exchange import gltf_io
    from ..exchange.png import write_png
    from ..exchange.resources import default_template_path

    path = Path(template) if template is not None else default_template_path("female")
    tpl = gltf_io.load(path)
    frame = render_frame(tpl, pick_clip(tpl, clip), time, size, view)
    return write_png(out, frame.rgb)


def render_scene(scene: str | Path, instances: int | None = None, time: float = 0.0,
                 size: tuple[int, int] = (1280, 720), out: str | Path = "out/crowd.png",
                 log=print) -> tuple[Path, int]:
    """Render a scene's crowd at `time` on the GPU passes; returns (PNG path, people drawn)."""
    from ..exchange import gltf_io
    from ..exchange.png import write_png
    from ..gpu import context
    from ..gpu.passes import pipelines_for, render_frame
    from ..scene.files import load_scene
    from ..scene.people import build_groups, scene_camera

    sc = load_scene(scene)
    templates = {sex: gltf_io.load(path) for sex, path in sc.templates.items()}
    pipelines = pipelines_for(build_groups(sc, templates, instances))
    log(context.frame_samples(pipelines[0].ctx)[1])
    cam = scene_camera(sc, *size)
    rgb = render_frame(pipelines, time, cam)
    drawn = int(sum(p.visible().sum() for p in pipelines))
    people = sum(p.count for p in pipelines)
    for p in pipelines:
        p.release()
    if people and not drawn:   # a scene always has people (count >= 1): a blank frame is wrong
        raise CrowdError(f"{scene}: the camera sees none of the scene's {people} people at "
                         f"t = {time:g} s; nothing written (check [camera] and [layout])")
    return write_png(out, rgb), drawn
