"""Fitted bodies as rigged, animated glTF avatars, and the foot-skating check of their walk.

`avatar(model, params)` builds the Template of one deformed body: the deformed bind-pose
vertices and normals, the template's triangles and skin weights, the adapted skeleton (node
rest translations and inverse bind matrices, `crowd.body.adapt_skeleton`) and the template's
clips with their translation channels adapted, so any glTF viewer plays the template's own
joint rotations on the new body.

Root motion (beyond the paper, whose conclusion names foot skating as the open problem): a
longer-legged body covers more ground per step at the same joint angles. The translation
channel of the skeleton's root (the pelvis, or a node above it) is therefore scaled about its
rest value by the leg ratio rho (new / old hip-joint height above the floor): forward travel,
sway and the vertical bob alike, so stride and speed scale with the legs and the stance foot
stays put. Other nodes' translation channels keep their animated offsets from the new rest
translation. `stance_slide` measures what is left of the skating.

`write_avatar` is `crowd fit`: targets in, .glb and a JSON report out, every achieved value
measured by a fresh analysis of the file as written (`crowd.landmarks.analyse`, as `crowd
measure` does it).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import gltf_io
from .animation import sample_clip
from .anthropometry import ansur2_subject, relative_keys, survey_means, to_template
from .body import PARAMS, BodyModel, build_model, deform
from .errors import CrowdError
from .fit import ACCURACY_MM, KEY_ID, Fit, FitError, fit
from .io_util import atomic_write_text
from .landmarks import KEYS, analyse
from .skinning import global_matrices, joint_palette, linear_blend_skin, local_matrices
from .template import Channel, Clip, Template

CONTACT_MM = 8.0     # a foot is planted while its sole is within this of its lowest height
SOLE_MM = 10.0       # sole vertices: the foot's vertices within this of its lowest point
SLIDE_SAMPLES = 240  # frames per clip cycle when measuring foot slide
GAP_FRACTION = 0.08  # a lift shorter than this share of the cycle does not end a stance


def _root_motion_nodes(model: BodyModel) -> set[int]:
    """The pelvis node and the nodes above it: their translation channels carry root motion."""
    tpl = model.template
    node = int(tpl.skin_joints[model.rig.roles["pelvis"]])
    out = set()
    while node >= 0:
        out.add(node)
        node = int(tpl.node_parents[node])
    return out


def adapt_clips(model: BodyModel, translations: np.ndarray, leg_ratio: float,
                root_motion: bool = True) -> list[Clip]:
    """The template's clips for one adapted skeleton.

    translations : (M, 3) the body's rest node translations; leg_ratio : rho.
    root_motion : False keeps the root's animated offsets unscaled (to measure skating).
    Rotation and scale channels are kept as they are; a translation channel of node m becomes
    t'_m + s (v - t_m), s = rho for the root-motion nodes (1 with root_motion False) and 1
    elsewhere, with t the template's rest translation. CUBICSPLINE tangents scale with s.
    """
    tpl = model.template
    rest = tpl.node_translations.astype(np.float64)
    roots = _root_motion_nodes(model)
    out = []
    for clip in tpl.clips:
        channels = []
        for ch in clip.channels:
            if ch.path != "translation":
                channels.append(ch)
                continue
            s = leg_ratio if (root_motion and ch.node in roots) else 1.0
            v = np.asarray(ch.values, dtype=np.float64)
            t0, t1 = rest[ch.node], translations[ch.node]
            if ch.interpolation == "CUBICSPLINE":
                vals = v * s                                        # tangents scale alike
                vals[:, 1] = t1 + s * (v[:, 1] - t0)
            else:
                vals = t1 + s * (v - t0)
            channels.append(Channel(ch.node, ch.path, ch.interpolation, ch.times,
                                    vals.astype(np.float32)))
        out.append(Clip(clip.name, channels))
    return out


def _clip_extras(extras: dict, leg_ratio: float) -> dict:
    """Template.extras['clips'] with stride and speed scaled by the leg ratio."""
    clips = {}
    for name, meta in (extras.get("clips") or {}).items():
        meta = dict(meta)
        for k in ("stride_m", "speed_mps"):
            if isinstance(meta.get(k), (int, float)):
                meta[k] = round(float(meta[k]) * leg_ratio, 6)
        clips[name] = meta
    return clips


def avatar(model: BodyModel, params: np.ndarray, name: str | None = None,
           root_motion: bool = True) -> Template:
    """One deformed, rigged and animated body as a Template (float32 arrays, as glTF keeps).

    params : (P,) multipliers in `crowd.body.PARAMS` order.
    root_motion : scale the root's translation channels by the leg ratio (see the module
        docstring); False only to measure what that buys.
    """
    p = np.asarray(params, dtype=np.float64).reshape(1, -1)
    body = deform(model, p)
    tpl = model.template
    rho = float(body.leg_ratio[0])
    extras = {"generator": "crowd.export", "template": tpl.name,
              "params": {k: round(float(v), 6) for k, v in zip(PARAMS, p[0], strict=True)},
              "leg_ratio": round(rho, 6), "root_motion_scaled": bool(root_motion)}
    clips = _clip_extras(tpl.extras, rho if root_motion else 1.0)
    if clips:
        extras["clips"] = clips
    out = Template(
        positions=body.positions[0].astype(np.float32),
        normals=body.normals[0].astype(np.float32), triangles=tpl.triangles.copy(),
        joints=tpl.joints.copy(), weights=tpl.weights.copy(),
        node_names=list(tpl.node_names), node_parents=tpl.node_parents.copy(),
        node_translations=body.node_translations[0].astype(np.float32),
        node_rotations=tpl.node_rotations.copy(), node_scales=tpl.node_scales.copy(),
        skin_joints=tpl.skin_joints.copy(), inverse_bind=body.inverse_bind[0].astype(np.float32),
        clips=adapt_clips(model, body.node_translations[0], rho, root_motion),
        name=name or f"{tpl.name} (fitted)", extras=extras)
    out.check()
    return out


# --- foot skating -----------------------------------------------------------------------------

@dataclass
class Slide:
    """How the planted feet move during the stance of a clip, per foot (l, r), in mm.

    slide_mm : (2,) the skating the resizing added: the largest horizontal distance, during
        the template's stance, between the body's sole path (its vertices' mean) and the
        template's scaled by the leg ratio, the path of a geometrically similar walk. 0 for
        the template itself.
    clip_mm : (2,) the template's own sole travel over its stance (largest horizontal distance
        from where the stance began): what the clip does, which no resizing can fix.
    stance_s : (2,) the template's stance duration, s.
    """

    slide_mm: np.ndarray
    clip_mm: np.ndarray
    stance_s: np.ndarray


def _sole_track(model: BodyModel, tpl: Template, clip: str, samples: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Over two cycles of `clip` (the second one moved by the clip's root travel, so a stance
    spanning the clip's end stays whole): the horizontal mean sole position of each foot
    (2, 2T, 3) and whether the foot is planted (2, 2T) bool.

    A foot is planted while its lowest sole vertex is within CONTACT_MM of its lowest height
    over the cycle; lifts shorter than GAP_FRACTION of the cycle do not end a stance.
    """
    c = tpl.clip(clip)
    times = np.linspace(0.0, c.duration, samples, endpoint=False)
    palette = joint_palette(tpl, global_matrices(
        local_matrices(sample_clip(tpl, c, times, loop=False)), tpl.node_parents))
    end = global_matrices(local_matrices(sample_clip(tpl, c, np.array([0.0, c.duration]),
                                                     loop=False)), tpl.node_parents)
    root = min(_root_motion_nodes(model))
    travel = end[1, root, :3, 3] - end[0, root, :3, 3]
    up = model.trunk.up
    flat = np.eye(3) - np.outer(up, up)
    p0 = model.template.positions.astype(np.float64)
    gap = max(1, int(GAP_FRACTION * samples))
    track = np.zeros((2, 2 * samples, 3))
    planted = np.zeros((2, 2 * samples), dtype=bool)
    for k, s in enumerate(("l", "r")):
        foot = np.nonzero(model.segmentation.mask(f"foot_{s}"))[0]
        h = p0[foot] @ up
        sole = foot[h <= h.min() + SOLE_MM / 1000.0]
        pos, _ = linear_blend_skin(tpl.positions[sole], tpl.normals[sole], tpl.joints[sole],
                                   tpl.weights[sole], palette)                  # (T, S, 3)
        pos = np.concatenate([pos, pos + travel])
        low = (pos @ up).min(axis=1)
        down = low <= low.min() + CONTACT_MM / 1000.0
        runs = np.split(np.arange(down.size), np.nonzero(np.diff(down.astype(np.int64)))[0] + 1)
        for i, r in enumerate(runs):
            if not down[r[0]] and r.size < gap and 0 < i < len(runs) - 1:
                down[r] = True
        track[k], planted[k] = pos.mean(axis=1) @ flat, down
    return track, planted


def _stance(planted: np.ndarray) -> np.ndarray:
    """Frame indices of the longest planted run of a (2T,) bool mask."""
    runs = np.split(np.arange(planted.size), np.nonzero(np.diff(planted.astype(np.int64)))[0]
                    + 1)
    return max((r for r in runs if planted[r[0]]), key=len)


def stance_slide(model: BodyModel, avatar_template: Template, clip: str = "walk",
                 leg_ratio: float = 1.0, samples: int = SLIDE_SAMPLES) -> Slide:
    """Stance-foot slide of `avatar_template`, a body of `model`'s template with leg ratio
    `leg_ratio`, walking `clip` (see Slide). Body and template play the same rotations, so
    their frames correspond."""
    track, _ = _sole_track(model, avatar_template, clip, samples)
    ref, ref_planted = _sole_track(model, model.template, clip, samples)
    dt = avatar_template.clip(clip).duration / samples
    slide, own, stance = np.zeros(2), np.zeros(2), np.zeros(2)
    for k in range(2):
        r = _stance(ref_planted[k])
        stance[k] = r.size * dt
        moved = (track[k, r] - track[k, r[0]]) - leg_ratio * (ref[k, r] - ref[k, r[0]])
        slide[k] = float(np.linalg.norm(moved, axis=1).max())
        own[k] = float(np.linalg.norm(ref[k, r] - ref[k, r[0]], axis=1).max())
    return Slide(slide_mm=slide * 1000.0, clip_mm=own * 1000.0, stance_s=stance)


# --- targets, the report and `crowd fit` -------------------------------------------------------

def _ansur2_spec(spec: str) -> tuple[str, str] | None:
    """(sex, SubjectId) of an `ansur2:<female|male>:<SubjectId>` targets spec, None for a file."""
    if not spec.startswith("ansur2:"):
        return None
    parts = spec.split(":")
    if len(parts) != 3 or not parts[2]:
        raise CrowdError(f"--targets {spec!r}: expected ansur2:<female|male>:<SubjectId>")
    return parts[1], parts[2]


def survey_of(spec: str) -> str | None:
    """The sex whose ANSUR II survey a targets spec names (`write_avatar`'s survey), or None."""
    subject = _ansur2_spec(spec)
    return subject[0] if subject else None


def read_targets(spec: str) -> dict[str, float]:
    """Targets from a JSON file `{key: mm, ...}` or `ansur2:<female|male>:<SubjectId>`.

    CrowdError naming the file and the key for unreadable files, non-objects and non-numbers.
    """
    subject = _ansur2_spec(spec)
    if subject is not None:
        return ansur2_subject(*subject)
    path = Path(spec)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CrowdError(f"{path}: targets file not found") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CrowdError(f"{path}: not a JSON targets file ({exc})") from None
    if not isinstance(doc, dict) or not doc:
        raise CrowdError(f"{path}: expected a JSON object {{key: mm, ...}} with keys from "
                         + ", ".join(KEYS))
    out = {}
    for k, v in doc.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise CrowdError(f"{path}: {k}: expected a number of mm, got {v!r}")
        out[k] = float(v)
    return out


def report(fitted: Fit, achieved: np.ndarray, model: BodyModel, body: Template,
           extra: dict | None = None, survey: dict[str, float] | None = None) -> dict:
    """The JSON report of one fitted body: per key target, achieved (measured on the written
    mesh), error (mm) and whether it was requested, plus why a key is off its target (the
    fit's reason, `Fit.why`) and the survey's own value where a survey value was mapped to the
    target (`survey`, `to_template`); the parameters; notes."""
    meas = {}
    for j, k in enumerate(KEYS):
        t, a = float(fitted.target[0, j]), float(achieved[j])
        meas[k] = {"target": round(t, 3), "achieved": round(a, 3), "error": round(a - t, 3),
                   "requested": bool(fitted.requested[j])}
        if k in fitted.why[0]:
            meas[k]["why"] = fitted.why[0][k]
        if survey and k in survey:
            meas[k]["survey"] = round(float(survey[k]), 3)
    err = [abs(meas[k]["error"]) for k in KEYS if meas[k]["requested"]]
    out = {"template": model.name, "measurements": meas,
           "max_error_mm": round(max(err), 3) if err else 0.0,
           "converged": bool(fitted.converged[0]),
           "params": body.extras["params"], "leg_ratio": body.extras["leg_ratio"],
           "notes": list(model.notes)}
    out.update(extra or {})
    return out


def write_avatar(template: str | Path, targets: dict[str, float], out: str | Path,
                 report_path: str | Path | None = None, best_effort: bool = False,
                 survey: str | None = None) -> dict:
    """Fit the template at `template` to `targets` {key: mm}, write the avatar .glb at `out`
    (atomically) and, with report_path, the JSON report; returns the report.

    survey : 'female' | 'male' when `targets` are an ANSUR II person's measurements (the
        `ansur2:` targets): they are mapped to the template (`to_template`) before fitting,
        and the report keeps the survey's value of each key so mapped.

    Raises CrowdError when `out` (or the report) would overwrite the template, FitError for bad
    or unreachable targets (unless best_effort).
    """
    template, out = Path(template), Path(out)
    for what, path in (("--out", out), ("--report", report_path)):
        if path is not None and Path(path).resolve() == template.resolve():
            raise CrowdError(f"{what} {path} is the template itself; refusing to overwrite it")
    if report_path is not None and Path(report_path).resolve() == out.resolve():
        raise CrowdError(f"--report {report_path} is the avatar file --out")
    tpl = gltf_io.load(template)
    model = build_model(tpl)
    given = None
    if survey is not None:
        given = {k: v for k, v in targets.items() if k in relative_keys()}
        targets = to_template(targets, model.measurer.as_dict(model.measurer.values),
                              survey_means(survey))
    fitted = fit(model, targets, best_effort=best_effort)
    body = avatar(model, fitted.params[0], name=f"{tpl.name} fitted")
    gltf_io.save(body, out)
    written = gltf_io.load(out)
    if written.num_vertices != tpl.num_vertices:
        raise CrowdError(f"{out}: read back {written.num_vertices} vertices, wrote "
                         f"{tpl.num_vertices}")
    # The report is a fresh analysis of the file as written (its own rig, segments and
    # slices, knowing nothing of the template or the fit): what anyone measuring it finds.
    # A best-effort body can be too far from any person for that (a crotch above its waist);
    # its report then gives the template's rules evaluated on it, and says so.
    try:
        achieved = analyse(written).values
        measured = f"afresh on {out} (crowd measure)"
    except CrowdError as exc:
        if not best_effort:
            raise
        achieved = fitted.achieved[0]
        measured = (f"by the template's rules on the fitted body: a fresh analysis of {out} "
                    f"failed ({exc})")
    doc = report(fitted, achieved, model, body, {"out": str(out), "measured": measured},
                 survey=given)
    if not best_effort:
        miss = [k for k in KEYS if fitted.requested[KEY_ID[k]]
                and not abs(doc["measurements"][k]["error"]) <= ACCURACY_MM]
        if miss:
            raise FitError(f"{out}: measured afresh on the written file, {', '.join(miss)} "
                           f"missed the target by more than {ACCURACY_MM} mm", miss)
    if report_path is not None:
        atomic_write_text(report_path, json.dumps(doc, indent=2) + "\n")
    return doc
