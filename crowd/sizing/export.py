"""Fitted bodies as rigged, animated glTF avatars, and the foot-skating check of their walk.

`avatar(model, params)` builds the Template of one deformed body: the deformed bind-pose
vertices and normals, the template's triangles and skin weights, the adapted skeleton (node
rest translations and inverse bind matrices, `crowd.sizing.body.adapt_skeleton`) and the
template's clips with their translation channels adapted, so any glTF viewer plays the
template's own joint rotations on the new body.

The root's translation channel is scaled about its rest value by the leg ratio (new / old
hip-joint height), so stride and speed follow the legs and the stance foot stays put
(docs/sizing.md, "Root motion"); `stance_slide` measures what is left of the skating.

`write_avatar` is `crowd fit`: targets in, .glb and a JSON report out, every achieved value
measured by a fresh analysis of the file as written (`crowd.analysis.landmarks.analyse`, as
`crowd measure` does it).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..analysis.landmarks import KEYS, analyse
from ..errors import CrowdError
from ..exchange import gltf_io
from ..exchange.io_util import (
    atomic_write_text,
    check_output_path,
    make_folder,
    read_text_input,
)
from ..motion.animation import sample_clip
from ..motion.skinning import global_matrices, joint_palette, linear_blend_skin, local_matrices
from ..template import Channel, Clip, Template
from .anthropometry import (
    SEXES,
    TERMS,
    ansur2_subject,
    likelier_sex,
    read_people_csv,
    relative_keys,
    survey_warnings,
    template_targets,
)
from .body import PARAMS, BodyModel, build_model, deform
from .fit import ACCURACY_MM, KEY_ID, Fit, FitError, fit

CONTACT_MM = 8.0     # a foot is planted while its sole is within this of its lowest height
SOLE_MM = 10.0       # sole vertices: the foot's vertices within this of its lowest point
MAX_TARGET_MM = 5000.0  # no body measurement reaches 5 m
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

    params : (P,) multipliers in `crowd.sizing.body.PARAMS` order.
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


@dataclass
class Request:
    """People's measurements to fit, as read from a targets spec (`read_request`).

    values : {key: (N,) mm}; terms : 'survey' | 'template', the terms of its relative keys
        (`crowd.sizing.anthropometry.relative_keys`); sex : (N,) 'female' | 'male' per person, or
        None for the template's own; ids : (N,) names for the people (file names of a batch).
    """

    values: dict[str, np.ndarray]
    terms: str
    sex: np.ndarray | None
    ids: list[str]


def read_request(spec: str, sex: str | None = None) -> Request:
    """The request a `--targets` spec names: an ANSUR II subject (`ansur2:<sex>:<SubjectId>`,
    survey terms), a `crowd sample` CSV (one person a row, survey terms, each row's sex), or a
    JSON object `{key: mm, ...}` with optional fields "terms" ('survey': ANSUR II's
    definitions, or 'template': the template's own, as `crowd measure` reports them) and
    "sex" (whose survey predicts the keys not given). A JSON file with a relative key must say
    its terms. `sex` overrides the spec's.

    CrowdError naming the file, the field and what was expected for anything else.
    """
    subject = _ansur2_spec(spec)
    if subject is not None:
        values = {k: np.array([v]) for k, v in ansur2_subject(*subject).items()}
        return Request(values, "survey", np.array([sex or subject[0]]), [subject[1]])
    path = Path(spec)
    if path.suffix.lower() == ".csv":
        ids, sexes, values = read_people_csv(path)
        return Request(values, "survey", np.full(len(ids), sex) if sex else sexes, ids)
    if not path.exists():
        raise CrowdError(f"{path}: targets file not found")
    text = read_text_input(path, lambda why: CrowdError(f"{path}: targets file {why}"))
    try:
        doc = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise CrowdError(f"{path}: not a JSON targets file ({exc})") from None
    if not isinstance(doc, dict) or not doc:
        raise CrowdError(f"{path}: expected a JSON object {{key: mm, ...}} with keys from "
                         + ", ".join(KEYS))
    terms = doc.pop("terms", None)
    given_sex = doc.pop("sex", None)
    if terms is not None and terms not in TERMS:
        raise CrowdError(f"{path}: terms: expected one of {', '.join(map(repr, TERMS))}, got "
                         f"{terms!r}")
    if given_sex is not None and given_sex not in SEXES:
        raise CrowdError(f"{path}: sex: expected one of {', '.join(map(repr, SEXES))}, got "
                         f"{given_sex!r}")
    values = {}
    for k, v in doc.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise CrowdError(f"{path}: {k}: expected a number of mm, got {v!r}")
        try:
            mm = float(v)
        except OverflowError:                    # a JSON integer past float range
            mm = math.inf
        if not 0 < mm <= MAX_TARGET_MM:
            raise CrowdError(f"{path}: {k}: expected mm above 0 and up to {MAX_TARGET_MM:g}, "
                             f"got {v!r}")
        values[k] = np.array([mm])
    relative = sorted(k for k in values if k in relative_keys())
    if relative and terms is None:
        raise CrowdError(
            f"{path}: {', '.join(relative)}: relative key(s), measured otherwise than "
            "ANSUR II measured them: say which terms the file's values "
            'are in with "terms": "survey" (ANSUR II\'s, mapped to the template as ratios to '
            'the survey\'s mean) or "terms": "template" (the template\'s own, as crowd '
            "measure reports them)")
    chosen = sex or given_sex
    return Request(values, terms or "survey", None if chosen is None else np.array([chosen]),
                   [path.stem])


def template_warnings(values: dict[str, float]) -> list[str]:
    """`survey_warnings` for a template's measurements, in the survey of the sex it is
    likelier in."""
    rel = relative_keys()
    return survey_warnings(values, likelier_sex({k: v for k, v in values.items()
                                                 if k not in rel}))


def request_targets(model: BodyModel, request: Request) -> list:
    """The request completed for the template, person by person in one batch: requested
    {key: (N,) mm} and predicted {key: (N,) mm} in the template's terms, the survey terms of
    every key {key: (N,) mm}, the predicted keys' survey ranges (low, high), and each
    person's sex. People without a sex take the one whose survey the template looks like."""
    own = model.measurer.as_dict(model.measurer.values)
    n = len(request.ids)
    sexes = request.sex
    if sexes is None:
        rel = relative_keys()
        sexes = np.full(n, likelier_sex({k: v for k, v in own.items() if k not in rel}))
    requested = {k: np.zeros(n) for k in request.values}
    predicted: dict[str, np.ndarray] = {}
    survey: dict[str, np.ndarray] = {}
    low: dict[str, np.ndarray] = {}
    high: dict[str, np.ndarray] = {}
    for sex in np.unique(sexes):
        rows = np.nonzero(sexes == sex)[0]
        t = template_targets({k: v[rows] for k, v in request.values.items()}, own, str(sex),
                             request.terms)
        for src, dst in ((t.requested, requested), (t.predicted, predicted),
                         (t.survey, survey), (t.low, low), (t.high, high)):
            for k, v in src.items():
                dst.setdefault(k, np.full(n, np.nan))[rows] = v
    return [requested, predicted, survey, low, high, sexes]


def report(fitted: Fit, i: int, achieved: np.ndarray, model: BodyModel, body: Template,
           completed: list, measured: str, extra: dict | None = None) -> dict:
    """The JSON report of fitted body i: per key its target, achieved (`measured` says how:
    a fresh analysis of the written file), error (mm), whether it was requested or predicted
    (and for a predicted key, the survey's central 95% given the requested ones), the survey's
    own value where the survey has the key, why a key is off (`Fit.why`); the parameters."""
    _, predicted, survey, low, high, sexes = completed
    meas = {}
    for j, k in enumerate(KEYS):
        t, a = float(fitted.target[i, j]), float(achieved[j])
        src = "requested" if fitted.asked[i, j] else ("predicted" if k in predicted
                                                      else "template")
        meas[k] = {"target": round(t, 3), "achieved": round(a, 3), "error": round(a - t, 3),
                   "requested": bool(fitted.asked[i, j]), "source": src}
        if k in survey and np.isfinite(survey[k][i]):
            meas[k]["survey"] = round(float(survey[k][i]), 3)
        if k in low and np.isfinite(low[k][i]):
            meas[k]["survey_95"] = [round(float(low[k][i]), 1), round(float(high[k][i]), 1)]
        if k in fitted.why[i]:
            meas[k]["why"] = fitted.why[i][k]
    err = [abs(meas[k]["error"]) for k in KEYS if meas[k]["requested"]]
    out = {"template": model.name, "sex": str(sexes[i]), "measured": measured,
           "measurements": meas, "max_error_mm": round(max(err), 3) if err else 0.0,
           "converged": bool(fitted.converged[i]),
           "params": body.extras["params"], "leg_ratio": body.extras["leg_ratio"],
           "notes": list(model.notes) + template_warnings(
               model.measurer.as_dict(model.measurer.values))}
    out.update(extra or {})
    return out


def _written(model: BodyModel, fitted: Fit, i: int, out: Path, completed: list,
             best_effort: bool, extra: dict, stage: Path | None = None,
             root_motion: bool = False) -> dict:
    """Write body i of a fit as the avatar `out` (or, with `stage`, there, for the caller to
    move to `out` once everything else is written) and make its report: a fresh analysis of
    the file as written (its own rig, segments and slices, knowing nothing of the template or
    the fit), what anyone measuring it finds. A best-effort body can be too far from any
    person for that (a crotch above its waist); its report then gives the template's rules
    evaluated on it, and says so."""
    tpl = model.template
    body = avatar(model, fitted.params[i], name=f"{tpl.name} fitted")
    gltf_io.save(body, stage or out, root_motion=root_motion)
    written = gltf_io.load(stage or out)
    if written.num_vertices != tpl.num_vertices:
        raise CrowdError(f"{out}: read back {written.num_vertices} vertices, wrote "
                         f"{tpl.num_vertices}")
    try:
        achieved = analyse(written).values
        measured = f"afresh on {out} (crowd measure)"
    except CrowdError as exc:
        if not best_effort:
            raise
        achieved = fitted.achieved[i]
        measured = (f"by the template's rules on the fitted body: a fresh analysis of {out} "
                    f"failed ({exc})")
    doc = report(fitted, i, achieved, model, body, completed, measured,
                 {"out": str(out), **extra})
    if not best_effort:
        miss = [k for k in KEYS if fitted.asked[i, KEY_ID[k]]
                and not abs(doc["measurements"][k]["error"]) <= ACCURACY_MM]
        if miss:
            raise FitError(f"{out}: measured afresh on the written file, {', '.join(miss)} "
                           f"missed the target by more than {ACCURACY_MM} mm", miss)
    return doc


def _refuse_overwrite(template: Path, *paths) -> None:
    for what, path in paths:
        if path is not None and Path(path).resolve() == template.resolve():
            raise CrowdError(f"{what} {path} is the template itself; refusing to overwrite it")


def write_avatar(template: str | Path, request: Request, out: str | Path,
                 report_path: str | Path | None = None, best_effort: bool = False,
                 root_motion: bool = False) -> dict:
    """Fit the template at `template` to one person's `request` (the keys not given predicted
    from the survey, `request_targets`), write the avatar .glb at `out` (atomically) and,
    with report_path, the JSON report; returns the report. Its clips loop in place (the
    stride in their extras, `gltf_io.save`) unless `root_motion`.

    Raises CrowdError when `out` (or the report) would overwrite the template, FitError for bad
    or unreachable requested targets (unless best_effort).
    """
    template, out = Path(template), Path(out)
    _refuse_overwrite(template, ("--out", out), ("--report", report_path))
    if report_path is not None and Path(report_path).resolve() == out.resolve():
        raise CrowdError(f"--report {report_path} is the avatar file --out")
    if len(request.ids) != 1:
        raise CrowdError(f"{len(request.ids)} people to fit: give --out-dir for a batch")
    for path in (out, report_path):
        if path is not None:
            check_output_path(path)
    model = build_model(gltf_io.load(template))
    completed = request_targets(model, request)
    fitted = fit(model, completed[0], best_effort=best_effort, predicted=completed[1])
    # All or nothing: the avatar is written beside `out` under a hidden name, measured there,
    # and moved into place only once its report is written (a missed target or an unwritable
    # report leaves neither).
    make_folder(out.parent, out)
    stage = out.with_name(f".{out.stem}.pending.glb")
    try:
        doc = _written(model, fitted, 0, out, completed, best_effort, {}, stage=stage,
                       root_motion=root_motion)
        with contextlib.suppress(FileNotFoundError):
            os.chmod(stage, stat.S_IMODE(os.stat(out).st_mode))   # a file replaced keeps its mode
        if report_path is not None:
            atomic_write_text(report_path, json.dumps(doc, indent=2) + "\n")
        os.replace(stage, out)
    finally:
        with contextlib.suppress(FileNotFoundError):
            stage.unlink()
    return doc


def write_avatars(template: str | Path, request: Request, out_dir: str | Path,
                  best_effort: bool = False, root_motion: bool = False, log=print) -> Path:
    """Fit every person of `request` to the template in one batch and write, in `out_dir`,
    `<id>.glb` and `<id>.json` (its report, as `write_avatar`'s) per person and `index.csv`
    (id, sex, files, converged, the largest requested error); returns the index's path.
    People the fit cannot reach are written with best_effort, else the FitError names them
    before anything is written."""
    template, out_dir = Path(template), Path(out_dir)
    model = build_model(gltf_io.load(template))
    completed = request_targets(model, request)
    fitted = fit(model, completed[0], best_effort=best_effort, predicted=completed[1])
    make_folder(out_dir)
    lines = ["id,sex,avatar,report,converged,max_error_mm"]
    for i, pid in enumerate(request.ids):
        name = "".join(c if c.isalnum() or c in "-_." else "_" for c in str(pid)) or str(i)
        out, rep = out_dir / f"{name}.glb", out_dir / f"{name}.json"
        _refuse_overwrite(template, ("--out-dir", out), ("--out-dir", rep))
        doc = _written(model, fitted, i, out, completed, True, {"id": str(pid)},
                       root_motion=root_motion)
        atomic_write_text(rep, json.dumps(doc, indent=2) + "\n")
        lines.append(f"{pid},{doc['sex']},{out.name},{rep.name},{doc['converged']},"
                     f"{doc['max_error_mm']}")
        log(f"  {i + 1}/{len(request.ids)} {out.name}: max error {doc['max_error_mm']:.2f} mm"
            + ("" if doc["converged"] else " (best effort)"))
    return atomic_write_text(out_dir / "index.csv", "\n".join(lines) + "\n")
