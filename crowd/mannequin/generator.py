"""The project's default template: a procedural store mannequin sized to the ANSUR II means.

`build_mannequin(sex, pose)` builds, deterministically and with nothing but numpy, a skinned and
animated body:

1. a skeleton of 22 H-Anim-like joints placed from ANSUR II landmark heights and lengths
   (`crowd/data/ansur2_means.json`, written by `tools/ansur_means.py`);
2. a smooth implicit body around it (`crowd.mannequin.sdf`: swept super-ellipses for torso
   and limbs, ellipsoids for bust, buttocks, knees and head, round cones for thumb and nose,
   merged by smooth minimums), whose girths are calibrated on slices of the field to the
   survey means;
3. a closed manifold mesh of it (`crowd.mannequin.surface`: surface nets, projection onto the
   field, tangential relaxation);
4. skin weights from distances to the bones, restricted per body region, smoothed over the mesh,
   with a rig-like falloff at the shoulders: the torso below them follows the spine alone;
5. looping `walk` (with forward root motion and an arm swing opposite to the legs) and `idle`
   clips, in which the arms hang near the body, clear of torso and thighs (`ARM_HANG`).

The A-pose (arms 45 degrees down) is the body that is meshed; the T-pose template is the same
mesh with the arms raised by linear blend skinning, so vertex i is the same body point in both.

Regenerate the shipped files (`scenes/mannequin_{female,male}[_tpose].glb`) with

    python -c 'from crowd.mannequin.generator import write_mannequins; write_mannequins("scenes")'
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..mesh import vertex_normals
from ..motion.skinning import global_matrices, linear_blend_skin
from ..template import Channel, Clip, Template
from ..transforms import matrix_to_quat, quat_from_axis_angle, quat_multiply, trs_matrix
from . import sdf, surface

SEXES = ("female", "male")
POSES = ("a", "t")
VERSION = 3
MEANS_PATH = Path(__file__).resolve().parents[1] / "data" / "ansur2_means.json"

GRID_STEP = 0.0095          # metres; surface-nets cell, sets the vertex count (~1.5 area / h^2)
A_POSE_DEG = 45.0           # arms below horizontal in the bind pose
THIGH_BELOW_CROTCH = 0.03   # metres; the gluteal furrow, where ANSUR tapes the thigh
CALIBRATION_ROUNDS = 6
ACROMION_ABOVE_SHOULDER = 0.035  # metres; the humeral head's centre below the acromion's skin

JOINTS = (
    ("pelvis", -1), ("spine_1", 0), ("spine_2", 1), ("spine_3", 2), ("neck", 3), ("head", 4),
    ("clavicle_l", 3), ("upper_arm_l", 6), ("forearm_l", 7), ("hand_l", 8),
    ("clavicle_r", 3), ("upper_arm_r", 10), ("forearm_r", 11), ("hand_r", 12),
    ("thigh_l", 0), ("calf_l", 14), ("foot_l", 15), ("toe_l", 16),
    ("thigh_r", 0), ("calf_r", 18), ("foot_r", 19), ("toe_r", 20),
)
JOINT_NAMES = tuple(n for n, _ in JOINTS)
JOINT_PARENTS = np.array([p for _, p in JOINTS], dtype=np.int32)
J = {n: i for i, n in enumerate(JOINT_NAMES)}

# ANSUR variables the body is calibrated to (girths) and built from (heights), mm in the JSON.
GIRTHS = {
    "waist": "waistcircumference", "hip": "buttockcircumference",
    "chest": "chestcircumference", "thigh": "thighcircumference", "calf": "calfcircumference",
    "ankle": "anklecircumference", "upper_arm": "bicepscircumferenceflexed",
    "wrist": "wristcircumference",
}
HEIGHTS = {"stature": "stature", "crotch": "crotchheight", "waist": "waistheightomphalion"}


def ansur_means(sex: str) -> dict[str, float]:
    """ANSUR II mean of every measurement for `sex`, converted to metres (weightkg to kg)."""
    if sex not in SEXES:
        raise ValueError(f"sex must be one of {SEXES}, got {sex!r}")
    doc = json.loads(MEANS_PATH.read_text(encoding="utf-8"))
    mean = doc[sex]["mean"]
    return {k: (v / 10.0 if k == "weightkg" else v / 1000.0) for k, v in mean.items()}


# --------------------------------------------------------------------------- skeleton

def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def arm_direction(deg_below: float) -> np.ndarray:
    """(3,) unit direction of the left arm, `deg_below` degrees below +X in the frontal plane."""
    a = np.radians(deg_below)
    return np.array([np.cos(a), -np.sin(a), 0.0])


@dataclass(frozen=True)
class Skeleton:
    """Bind-pose joint positions (J, 3) float64 (world = skin space) plus the leaf tips used
    for skinning distances: `tips` maps a leaf joint name to the (3,) end of its bone."""

    positions: np.ndarray
    tips: dict[str, np.ndarray]


def _skeleton(m: dict[str, float]) -> Skeleton:
    """A-pose joints from ANSUR landmarks (left side; the right mirrors it)."""
    s = m["stature"]
    p = np.zeros((len(JOINTS), 3))
    hip_y = m["trochanterionheight"] - 0.012   # the femoral head sits just below the trochanter
    hip_x = 0.5 * (0.26 * m["hipbreadth"] + 0.055 * s)
    knee_y = m["tibialheight"] + 0.012
    ankle_y = m["lateralmalleolusheight"] + 0.005
    spread = np.tan(np.radians(3.5)) * (hip_y - ankle_y)  # feet a little apart, as on a stand
    p[J["pelvis"]] = (0.0, hip_y, 0.0)
    p[J["thigh_l"]] = (hip_x, hip_y, 0.0)
    knee_x = hip_x + spread * (hip_y - knee_y) / (hip_y - ankle_y)
    p[J["calf_l"]] = (knee_x, knee_y, 0.008)
    p[J["foot_l"]] = (hip_x + spread, ankle_y, 0.0)
    heel = 0.25 * m["footlength"]
    toe_dir = _unit([np.sin(np.radians(6.0)), 0.0, 1.0])  # slight toe-out
    ankle_floor = p[J["foot_l"]] * (1.0, 0.0, 1.0)
    p[J["toe_l"]] = ankle_floor + toe_dir * (m["balloffootlength"] - heel) + (0, 0.022, 0)
    toe_tip = ankle_floor + toe_dir * (m["footlength"] - heel) + (0, 0.015, 0)

    torso = m["cervicaleheight"] - hip_y
    p[J["spine_1"]] = (0.0, hip_y + 0.16 * torso, -0.012)
    p[J["spine_2"]] = (0.0, hip_y + 0.36 * torso, -0.018)
    p[J["spine_3"]] = (0.0, hip_y + 0.58 * torso, -0.015)
    p[J["neck"]] = (0.0, m["cervicaleheight"] - 0.015, -0.02)
    p[J["head"]] = (0.0, s - m["tragiontopofhead"] - 0.02, 0.0)
    head_top = np.array([0.0, s, 0.0])
    p[J["clavicle_l"]] = (0.02, m["suprasternaleheight"] - 0.01, 0.02)
    shoulder = np.array([0.5 * m["biacromialbreadth"] - 0.03,
                         m["acromialheight"] - ACROMION_ABOVE_SHOULDER, 0.0])
    d = arm_direction(A_POSE_DEG)
    p[J["upper_arm_l"]] = shoulder
    # With the arm hanging the elbow (at radiale) lies acromion-radiale length below the
    # acromion, which is above the shoulder joint.
    p[J["forearm_l"]] = shoulder + d * (m["acromionradialelength"] - ACROMION_ABOVE_SHOULDER)
    p[J["hand_l"]] = p[J["forearm_l"]] + d * m["radialestylionlength"]
    hand_tip = p[J["hand_l"]] + d * m["handlength"]
    for name in ("clavicle", "upper_arm", "forearm", "hand", "thigh", "calf", "foot", "toe"):
        p[J[name + "_r"]] = p[J[name + "_l"]] * (-1.0, 1.0, 1.0)
    mirror = np.array([-1.0, 1.0, 1.0])
    tips = {"head": head_top, "hand_l": hand_tip, "hand_r": hand_tip * mirror,
            "toe_l": toe_tip, "toe_r": toe_tip * mirror}
    return Skeleton(p, tips)


# --------------------------------------------------------------------------- body shape

def _sweep(a, b, front, rows, cap0=None, cap1=None) -> sdf.Sweep:
    """Sweep from a to b; rows: (t, ru, rf, rb, du, dw, n) per key.

    Ends are domes (a flat end leaves a sharp rim wherever it pokes out of its neighbour); a
    cap of None is 0.8 of the smallest end radius, close to a hemisphere.
    """
    rows = np.asarray(rows, dtype=np.float64)
    if cap0 is None:
        cap0 = 0.8 * rows[0, 1:4].min()
    if cap1 is None:
        cap1 = 0.8 * rows[-1, 1:4].min()
    return sdf.Sweep(a, b, front, sdf.Profile(rows[:, 0], rows[:, 1:]), cap0, cap1)


def _hand_axes(d: np.ndarray) -> np.ndarray:
    """Rows (along the hand, palm normal, thumb side) for the left hand in the A-pose: the palm
    faces the thigh and the thumb points forward (+Z)."""
    w = np.array([0.0, 0.0, 1.0])
    return np.stack([d, np.cross(d, w), w])


@dataclass
class Body:
    """The implicit body: `field` (metres, negative inside) and the labelled leaf primitives
    that decide which joints may skin a vertex (`REGIONS`)."""

    field: sdf.Primitive
    leaves: list[tuple[int, sdf.Primitive]]


# Region label -> the joints whose bones may seed the weights of vertices nearest that region's
# primitives. The trunk regions share one set, so a vertex's weights never jump where the
# nearest primitive changes; limbs reach the trunk only through the smoothing.
_TRUNK = ("pelvis", "spine_1", "spine_2", "spine_3", "neck", "clavicle_l", "clavicle_r")
REGIONS = {
    "torso": _TRUNK,
    "hips": _TRUNK + ("thigh_l", "thigh_r"),
    "chest": _TRUNK,
    "neck": ("spine_3", "neck", "head", "clavicle_l", "clavicle_r"),
    "head": ("neck", "head"),
    "arm_l": ("clavicle_l", "upper_arm_l", "forearm_l", "hand_l"),
    "hand_l": ("forearm_l", "hand_l"),
    "leg_l": ("pelvis", "thigh_l", "calf_l", "foot_l"),
    "foot_l": ("calf_l", "foot_l", "toe_l"),
}
for _name in [n for n in REGIONS if n.endswith("_l")]:
    REGIONS[_name[:-2] + "_r"] = tuple(j[:-2] + "_r" if j.endswith("_l") else j
                                       for j in REGIONS[_name])
REGION_NAMES = tuple(REGIONS)


def _body(sex: str, m: dict[str, float], skel: Skeleton, gain: dict[str, float]) -> Body:
    """The implicit body of `sex` around `skel`; `gain` scales the cross-sections that the
    calibration tunes (keys of GIRTHS, plus 'crotch': metres the torso bottom moves up)."""
    female = sex == "female"
    s = m["stature"]
    p = skel.positions
    g = {k: gain.get(k, 1.0) for k in GIRTHS}
    leaves: list[tuple[int, sdf.Primitive]] = []
    lab = {n: i for i, n in enumerate(REGION_NAMES)}

    def leaf(region: str, prim: sdf.Primitive) -> sdf.Primitive:
        leaves.append((lab[region], prim))
        if region.endswith("_l"):
            leaves.append((lab[region[:-2] + "_r"], sdf.Mirror(prim)))
        return prim

    # Torso: rows keyed by height; (y, half-width, front, back, forward shift, exponent).
    yc, yb, yt = m["crotchheight"], m["buttockheight"], m["trochanterionheight"]
    yw, y10, ych = m["waistheightomphalion"], m["tenthribheight"], m["chestheight"]
    yax, yss, yac, ycv = (m["axillaheight"], m["suprasternaleheight"], m["acromialheight"],
                          m["cervicaleheight"])
    hb, wb, wd, cb = m["hipbreadth"], m["waistbreadth"], m["waistdepth"], m["chestbreadth"]
    ba = m["biacromialbreadth"]
    gw, gh, gc = g["waist"], g["hip"], g["chest"]
    # The torso ends in a dome between the thighs; the calibration sets the dome's length so
    # that its tip, rounded into the thighs, is the crotch.
    bottom = yc + 0.03
    dome = 0.045 - gain.get("crotch", 0.0)
    if not 0.005 < dome < bottom - yc + 0.08:
        raise ValueError(f"mannequin: crotch calibration diverged (torso dome {dome:.3f} m)")
    if female:
        rows = [
            (bottom, 0.085, 0.065, 0.07, 0.0, 2.0),
            (bottom + 0.015, 0.115, 0.078, 0.085, 0.0, 2.2),
            (yb + 0.01, 0.165, 0.085, 0.09, 0.0, 2.3),
            (yt + 0.04, 0.5 * hb, 0.09, 0.095, 0.0, 2.3),
            (yw, 0.5 * wb, 0.52 * wd, 0.48 * wd, 0.0, 2.25),
            (y10 + 0.01, 0.45 * wb, 0.095, 0.095, 0.0, 2.25),
            (ych - 0.05, 0.5 * cb, 0.09, 0.10, 0.0, 2.3),
            (ych, 0.5 * cb, 0.085, 0.105, 0.0, 2.4),
            (yax, 0.54 * cb, 0.08, 0.10, 0.0, 2.5),
            (yss - 0.03, 0.47 * ba, 0.07, 0.085, 0.0, 2.6),
            (yac, 0.44 * ba, 0.058, 0.065, -0.005, 2.5),
            (yac + 0.03, 0.30 * ba, 0.05, 0.055, -0.01, 2.3),
            (ycv, 0.062, 0.048, 0.052, -0.015, 2.0),
        ]
    else:
        rows = [
            (bottom, 0.085, 0.065, 0.07, 0.0, 2.0),
            (bottom + 0.015, 0.11, 0.085, 0.085, 0.0, 2.2),
            (yb + 0.01, 0.165, 0.092, 0.092, 0.0, 2.3),
            (yt + 0.04, 0.49 * hb, 0.10, 0.095, 0.0, 2.3),
            (yw, 0.5 * wb, 0.52 * wd, 0.48 * wd, 0.0, 2.25),
            (y10 + 0.01, 0.49 * wb, 0.115, 0.11, 0.0, 2.3),
            (ych - 0.06, 0.52 * cb, 0.11, 0.115, 0.0, 2.4),
            (ych, 0.5 * cb, 0.105, 0.125, 0.0, 2.5),
            (yax, 0.54 * cb, 0.10, 0.12, 0.0, 2.6),
            (yss - 0.03, 0.47 * ba, 0.08, 0.09, 0.0, 2.7),
            (yac, 0.44 * ba, 0.065, 0.07, -0.005, 2.5),
            (yac + 0.035, 0.29 * ba, 0.055, 0.06, -0.01, 2.3),
            (ycv, 0.07, 0.055, 0.06, -0.015, 2.0),
        ]
    rows = np.array(rows)
    # A gain scales its landmark's row fully and the rows beside it halfway (in log), so the
    # calibration widens a region instead of raising a ridge. Rows 2, 4, 7: hip, waist, chest.
    for row, gain_ in ((2, gh), (4, gw), (7, gc)):
        rows[row, 1:4] *= gain_
        rows[[row - 1, row + 1], 1:4] *= np.sqrt(gain_)
    y0, y1 = rows[0, 0], rows[-1, 0]
    trows = np.column_stack([(rows[:, 0] - y0) / (y1 - y0), rows[:, 1:4], np.zeros(len(rows)),
                             rows[:, 4:6]])
    torso = leaf("torso", _sweep((0, y0, 0), (0, y1, 0), (0, 0, 1), trows, cap0=dome))

    # Buttocks and bust (pecs): ellipsoids blended into the torso. The man's buttocks end at
    # the crotch: 2 cm lower, they made the back of the seat between the legs its lowest
    # point, 35 mm behind the hip joints instead of 7 mm; that point splits the front and back
    # crotch curves (crowd.analysis.landmarks), and a split that far back left the front curve too
    # long for a fifth of ANSUR II's men. (The woman's seat gains nothing from it.)
    if female:
        butt = sdf.Ellipsoid((0.068, yb + 0.02, -0.07), np.array((0.085, 0.095, 0.078)) * gh)
        bust_c, bust_r = (0.084, ych - 0.012, 0.074), (0.062, 0.058, 0.044)
    else:
        butt = sdf.Ellipsoid((0.064, yb + 0.045, -0.07), np.array((0.078, 0.088, 0.068)) * gh)
        bust_c, bust_r = (0.07, ych + 0.03, 0.085), (0.085, 0.065, 0.03)
    turn = np.radians(14.0)  # breasts and pecs face a little outward
    bust_axes = np.array([[np.cos(turn), 0, -np.sin(turn)], [0, 1, 0],
                          [np.sin(turn), 0, np.cos(turn)]])
    bust = sdf.Ellipsoid(bust_c, bust_r, bust_axes)
    leaf("hips", butt)
    leaf("chest", bust)
    buttocks = sdf.Union([(butt, 0.0), (sdf.Mirror(butt), 0.02)])
    busts = sdf.Union([(bust, 0.0), (sdf.Mirror(bust), 0.02)])

    # Neck and head.
    rn = m["neckcircumference"] / (2 * np.pi)
    hd = p[J["head"]]
    neck = leaf("neck", _sweep((0, ycv - 0.05, -0.025), (hd[0], hd[1] - 0.01, hd[2] - 0.005),
                               (0, 0, 1), [(0.0, 1.25 * rn, 1.1 * rn, 1.2 * rn, 0, 0, 2.0),
                                           (0.4, rn, 0.95 * rn, 1.05 * rn, 0, 0, 2.0),
                                           (1.0, 0.95 * rn, 0.9 * rn, rn, 0, 0.005, 2.0)]))
    k = m["headcircumference"] / (0.561 if female else 0.574)  # the head below is drawn at
    hb2, hl2 = 0.5 * m["headbreadth"], 0.5 * m["headlength"]    # the female/male mean size
    cranium = leaf("head", sdf.Ellipsoid((0, s - 0.095 * k, -0.005), (hb2, 0.095 * k, hl2)))
    jaw_w = 0.056 if female else 0.062
    face = leaf("head", sdf.Ellipsoid((0, s - 0.152 * k, 0.022), (jaw_w, 0.07 * k, 0.066)))
    chin = leaf("head", sdf.Ellipsoid((0, s - 0.203 * k, 0.058),
                                      (0.03 if female else 0.036, 0.024, 0.03)))
    nose = leaf("head", sdf.RoundCone((0, s - 0.122 * k, 0.086), 0.006,
                                      (0, s - 0.14 * k, 0.094), 0.009))
    ear = leaf("head", sdf.Ellipsoid((hb2 - 0.002, s - 0.13 * k, -0.012), (0.012, 0.028, 0.018)))
    head = sdf.Union([(cranium, 0.0), (face, 0.05), (chin, 0.03), (nose, 0.015), (ear, 0.012),
                      (sdf.Mirror(ear), 0.012)])

    # Left arm (the right one is its mirror image).
    d = arm_direction(A_POSE_DEG)
    sh, el, wr = p[J["upper_arm_l"]], p[J["forearm_l"]], p[J["hand_l"]]
    ra = m["bicepscircumferenceflexed"] / (2 * np.pi) * g["upper_arm"]
    rw = m["wristcircumference"] / (2 * np.pi) * g["wrist"]
    # The arm is straight in the bind pose, so one sweep from shoulder to wrist: two sweeps
    # meeting at the elbow would bulge there (a smooth union of coincident surfaces adds k/4).
    arm_len = float(np.linalg.norm(wr - sh))
    te = float(np.linalg.norm(el - sh)) / arm_len
    limb = leaf("arm_l", _sweep(sh, wr, (0, 0, 1), [
        (-0.06, 1.0 * ra, 1.05 * ra, 1.05 * ra, 0, 0, 2.0),
        (0.0, 1.0 * ra, 1.05 * ra, 1.05 * ra, 0, 0, 2.0),
        (0.5 * te, 0.93 * ra, 1.07 * ra, 1.0 * ra, 0, 0, 2.0),
        (0.88 * te, 0.78 * ra, 0.78 * ra, 0.82 * ra, 0, 0, 2.0),
        (te, 0.74 * ra, 0.74 * ra, 0.78 * ra, 0, 0, 2.0),
        (te + 0.25 * (1 - te), 0.72 * ra, 0.86 * ra, 0.86 * ra, 0, 0, 2.0),
        (te + 0.65 * (1 - te), 0.52 * ra, 0.66 * ra, 0.64 * ra, 0, 0, 2.0),
        (1.0, 0.70 * rw, 1.2 * rw, 1.2 * rw, 0, 0, 2.0),
        (1.0 + 0.08 * (1 - te), 0.70 * rw, 1.2 * rw, 1.2 * rw, 0, 0, 2.0)]))
    deltoid = leaf("arm_l", sdf.Ellipsoid(sh + d * 0.03,
                                          (0.055, 0.044, 0.05 if female else 0.056),
                                          np.stack([d, np.cross((0, 0, 1), d), (0, 0, 1)])))
    ax = _hand_axes(d)
    e_, nrm_, th_ = ax
    pl, hl, hb_ = m["palmlength"], m["handlength"], m["handbreadth"]
    palm = leaf("hand_l", _sweep(wr + e_ * 0.012, wr + e_ * pl, th_, [
        (0.0, 0.75 * rw, 1.15 * rw, 1.15 * rw, 0, 0, 2.2),
        (0.4, 0.17 * hb_, 0.46 * hb_, 0.45 * hb_, 0.003, 0, 2.6),
        (1.0, 0.15 * hb_, 0.5 * hb_, 0.47 * hb_, 0.002, 0, 2.6)], cap0=0.01))
    # Fingers: one mitten, tapering and curling slightly toward the palm (+u = palm normal).
    mitten = leaf("hand_l", _sweep(wr + e_ * (pl - 0.01), wr + e_ * (hl - 0.02), th_, [
        (0.0, 0.15 * hb_, 0.48 * hb_, 0.46 * hb_, 0.0, 0, 2.6),
        (1.0, 0.11 * hb_, 0.36 * hb_, 0.38 * hb_, 0.006, -0.004, 2.4)], cap1=0.02))
    thumb_base = wr + e_ * 0.032 + th_ * 0.022 + nrm_ * 0.008
    thumb_tip = thumb_base + e_ * 0.058 + th_ * 0.04 + nrm_ * 0.018
    thumb = leaf("hand_l", sdf.RoundCone(thumb_base, 0.016, thumb_tip, 0.0095))
    hand = sdf.Union([(palm, 0.0), (mitten, 0.012), (thumb, 0.014)])
    arm = sdf.Union([(deltoid, 0.0), (limb, 0.04), (hand, 0.02)])

    # Left leg.
    hip, knee, ankle = p[J["thigh_l"]], p[J["calf_l"]], p[J["foot_l"]]
    rt = m["thighcircumference"] / (2 * np.pi) * g["thigh"]
    rc = m["calfcircumference"] / (2 * np.pi) * g["calf"]
    rk = m["anklecircumference"] / (2 * np.pi) * g["ankle"]
    # One sweep from hip to ankle for the same reason as the arm; tk is the knee's place.
    leg_len = hip[1] - ankle[1]
    tk = (hip[1] - knee[1]) / leg_len
    tf = (hip[1] - (yc - THIGH_BELOW_CROTCH)) / leg_len
    # du < 0 moves the section outward (u = e x front points to the body's midline), so the
    # thighs part just below the crotch. The knee follows the thigh; only the calf belly
    # scales with the calf girth and only the part above the ankle with the ankle girth, so
    # each gain moves one landmark.
    limb_leg = leaf("leg_l", _sweep(hip, ankle, (0, 0, 1), [
        (-0.06, 0.80 * rt, 0.85 * rt, 0.9 * rt, -0.008, 0, 2.0),
        (0.0, 0.86 * rt, 0.98 * rt, 1.04 * rt, -0.01, 0, 2.1),
        (tf, 0.86 * rt, 1.02 * rt, 1.1 * rt, -0.01, 0, 2.1),
        (0.55 * tk, 0.77 * rt, 0.82 * rt, 0.80 * rt, 0.0, 0, 2.1),
        (0.88 * tk, 0.60 * rt, 0.62 * rt, 0.60 * rt, 0.0, 0, 2.0),
        (tk, 0.55 * rt, 0.56 * rt, 0.55 * rt, 0.0, 0, 2.0),
        (tk + 0.08 * (1 - tk), 0.56 * rt, 0.5 * rt, 0.6 * rt, 0, -0.004, 2.0),
        (tk + 0.3 * (1 - tk), 0.92 * rc, 0.72 * rc, 1.12 * rc, 0, -0.008, 2.0),
        (tk + 0.62 * (1 - tk), 0.68 * rc, 0.58 * rc, 0.76 * rc, 0, -0.004, 2.0),
        (1.0 - 0.06 / leg_len, 0.94 * rk, 0.90 * rk, 1.05 * rk, 0, 0, 2.0),
        (1.0, 1.0 * rk, 0.95 * rk, 1.05 * rk, 0, 0, 2.0),
        (1.0 + 0.05 * (1 - tk), 1.0 * rk, 0.95 * rk, 1.0 * rk, 0, 0, 2.0)]))
    kneecap = leaf("leg_l", sdf.Ellipsoid(knee + (0, 0.012, 0.026), (0.03, 0.034, 0.02)))
    fl, fb = m["footlength"], m["footbreadthhorizontal"]
    heel_b = m["heelbreadth"]
    toe_dir = _unit(skel.tips["toe_l"] - ankle * (1, 0, 1))
    heel_pt = ankle * (1, 0, 1) - toe_dir * 0.25 * fl
    c0, c1 = 0.03, 0.03
    sink = 0.004  # the sole goes this far below the floor so the Floor cut flattens it
    fr = [(0.0, 0.48 * heel_b, 0.03, 0.033, 0, 0.033 - sink, 2.2),
          (0.2, 0.50 * heel_b, 0.05, 0.034, 0, 0.034 - sink, 2.2),
          (0.45, 0.40 * fb, 0.036, 0.028, 0, 0.028 - sink, 2.3),
          (0.72, 0.47 * fb, 0.021, 0.019, 0, 0.019 - sink, 2.5),
          (0.86, 0.50 * fb, 0.017, 0.016, 0, 0.016 - sink, 2.6),
          (1.0, 0.45 * fb, 0.013, 0.013, 0, 0.013 - sink, 2.4)]
    foot = leaf("foot_l", _sweep(heel_pt + toe_dir * c0, heel_pt + toe_dir * (fl - c1),
                                 (0, 1, 0), fr, cap0=c0, cap1=c1))
    leg = sdf.Union([(limb_leg, 0.0), (kneecap, 0.025), (foot, 0.035)])

    legs = sdf.Union([(leg, 0.0), (sdf.Mirror(leg), 0.0)])
    arms = sdf.Union([(arm, 0.0), (sdf.Mirror(arm), 0.0)])
    trunk = sdf.Union([(torso, 0.0), (buttocks, 0.05), (busts, 0.08), (neck, 0.04),
                       (head, 0.035), (arms, 0.05), (legs, 0.045)])
    return Body(sdf.Floor(trunk, 0.0, 0.004), leaves)


# --------------------------------------------------------------------------- measuring

def support_perimeter(points: np.ndarray, directions: int = 1440) -> float:
    """Perimeter of the convex hull of 2-D points (P, 2), by Cauchy's formula: the integral of
    the support function max_p <p, u(theta)> over all directions (what a tape measures)."""
    th = np.linspace(0.0, 2 * np.pi, directions, endpoint=False)
    u = np.stack([np.cos(th), np.sin(th)])                    # (2, D)
    return float((points @ u).max(axis=0).mean() * 2 * np.pi)


def field_girth(field: sdf.Primitive, center, normal, radius: float,
                samples: int = 241) -> float:
    """Tape girth (metres) of the field's cross-section through `center` in the plane normal to
    `normal`: the convex-hull perimeter of the inside region connected to `center`, with the
    outline found to sub-sample precision along the sampling rows and columns."""
    center = np.asarray(center, dtype=np.float64)
    frame = sdf.frame(normal, (0, 0, 1) if abs(normal[2]) < 0.9 else (1, 0, 0))
    e1, e2 = frame[0], frame[1]
    n = samples
    a = np.linspace(-radius, radius, n)
    pts = center + a[:, None, None] * e1 + a[None, :, None] * e2   # (n, n, 3)
    f = field(pts.reshape(-1, 3)).reshape(n, n)
    inside = f < 0
    seed = np.zeros_like(inside)
    seed[n // 2, n // 2] = True
    if not inside[n // 2, n // 2]:
        raise ValueError(f"field_girth: centre {center} is outside the body")
    comp = seed
    while True:  # grow the seed through 4-neighbours inside the body
        grown = comp.copy()
        grown[1:] |= comp[:-1]
        grown[:-1] |= comp[1:]
        grown[:, 1:] |= comp[:, :-1]
        grown[:, :-1] |= comp[:, 1:]
        grown &= inside
        if np.array_equal(grown, comp):
            break
        comp = grown
    outline = []
    for axis in (0, 1):
        i0 = (slice(None, -1), slice(None)) if axis == 0 else (slice(None), slice(None, -1))
        i1 = (slice(1, None), slice(None)) if axis == 0 else (slice(None), slice(1, None))
        for src, dst in ((i0, i1), (i1, i0)):
            edge = comp[src] & ~inside[dst]
            f0, f1 = f[src][edge], f[dst][edge]
            t = f0 / (f0 - f1)
            ii, jj = np.nonzero(edge)
            base = np.stack([a[ii + (src[0].start or 0)], a[jj + (src[1].start or 0)]], 1)
            other = np.stack([a[ii + (dst[0].start or 0)], a[jj + (dst[1].start or 0)]], 1)
            outline.append(base + t[:, None] * (other - base))
    return support_perimeter(np.concatenate(outline))


def crotch_height(field: sdf.Primitive, y_guess: float, step: float = 0.0005) -> float:
    """Lowest point (metres) of the body in the mid-sagittal plane x = 0 near y_guess: where
    the legs part."""
    y = y_guess + np.arange(-0.08, 0.08, step)
    z = np.arange(-0.12, 0.12, 0.004)
    pts = np.stack(np.meshgrid(np.zeros(1), y, z, indexing="ij"), -1).reshape(-1, 3)
    inside = (field(pts) < 0).reshape(y.shape[0], z.shape[0])
    low = np.where(inside.any(axis=0), np.argmax(inside, axis=0), y.shape[0])
    return float(y[low.min()] - 0.5 * step)


@dataclass(frozen=True)
class Slice:
    """Where one girth is taped: a plane through `center` normal to `normal` (both (3,)),
    keeping the loop around `center` within `radius` metres, sampled `samples` times across."""

    center: np.ndarray
    normal: np.ndarray
    radius: float
    samples: int = 161


def girth_slices(m: dict[str, float], skel: Skeleton) -> dict[str, list[Slice]]:
    """Candidate slices of each girth in GIRTHS (left limbs): one slice, or a scan along the
    limb whose maximum (calf) or minimum (ankle) is the measurement, as ANSUR defines them."""
    p = skel.positions
    up = np.array([0.0, 1.0, 0.0])
    out = {name: [Slice(np.array([0.0, m[h], 0.0]), up, 0.32, 241)]
           for name, h in (("waist", "waistheightomphalion"), ("hip", "buttockheight"),
                           ("chest", "chestheight"))}

    def on_leg(y: float) -> np.ndarray:
        hip, knee, ankle = p[J["thigh_l"]], p[J["calf_l"]], p[J["foot_l"]]
        a, b = (hip, knee) if y >= knee[1] else (knee, ankle)
        return a + (b - a) * (a[1] - y) / (a[1] - b[1])

    y_thigh = m["crotchheight"] - THIGH_BELOW_CROTCH
    out["thigh"] = [Slice(on_leg(y_thigh), up, 0.14)]
    knee_y, ankle_y = p[J["calf_l"]][1], p[J["foot_l"]][1]
    lc = knee_y - ankle_y
    out["calf"] = [Slice(on_leg(y), up, 0.1) for y in ankle_y + lc * np.linspace(0.45, 0.8, 7)]
    out["ankle"] = [Slice(on_leg(y), up, 0.08)
                    for y in np.linspace(ankle_y + 0.04, ankle_y + 0.4 * lc, 7)]
    d = _unit(p[J["forearm_l"]] - p[J["upper_arm_l"]])
    out["upper_arm"] = [Slice(0.5 * (p[J["upper_arm_l"]] + p[J["forearm_l"]]), d, 0.09)]
    out["wrist"] = [Slice(p[J["hand_l"]], _unit(p[J["hand_l"]] - p[J["forearm_l"]]), 0.07)]
    return out


def measure_body(field: sdf.Primitive, m: dict[str, float], skel: Skeleton) -> dict[str, float]:
    """Girths (metres, keys of GIRTHS) and crotch height of an implicit body."""
    out = {}
    for name, slices in girth_slices(m, skel).items():
        g = [field_girth(field, s.center, s.normal, s.radius, s.samples) for s in slices]
        out[name] = max(g) if name == "calf" else min(g)
    out["crotch"] = crotch_height(field, m["crotchheight"])
    return out


def _calibrated_body(sex: str, m: dict[str, float], skel: Skeleton) -> tuple[Body, dict]:
    """The body with its girth gains and torso bottom tuned to the ANSUR means (fixed-point
    iteration: each measurement responds mostly to its own gain)."""
    gain: dict[str, float] = {}
    for _ in range(CALIBRATION_ROUNDS):
        body = _body(sex, m, skel, gain)
        got = measure_body(body.field, m, skel)
        for name, var in GIRTHS.items():
            gain[name] = gain.get(name, 1.0) * m[var] / got[name]
        gain["crotch"] = gain.get("crotch", 0.0) + m["crotchheight"] - got["crotch"]
    return _body(sex, m, skel, gain), gain


# --------------------------------------------------------------------------- mesh and skin

@dataclass(frozen=True)
class _Mesh:
    """The meshed A-pose body: positions (V, 3) float64, triangles (T, 3) int64, region
    (V,) int64 index into REGION_NAMES, plus the skeleton and measurements it was built on."""

    positions: np.ndarray
    triangles: np.ndarray
    region: np.ndarray
    skeleton: Skeleton
    means: dict
    gains: dict


@functools.lru_cache(maxsize=2)
def _mesh(sex: str) -> _Mesh:
    """Build (once per sex and process) the calibrated body's mesh; both poses share it."""
    m = ansur_means(sex)
    skel = _skeleton(m)
    body, gains = _calibrated_body(sex, m, skel)
    h = GRID_STEP
    lo = np.floor(body.field.lo / h) * h - 2 * h
    lo[1] = -2 * h  # the floor cut removes everything below y = 0
    shape = tuple(int(n) for n in np.ceil((body.field.hi - lo) / h).astype(int) + 2)
    values = body.field(surface.grid_points(lo, shape, h)).reshape(shape)
    v, tri = surface.surface_nets(values, lo, h)
    v = surface.project(body.field, v)
    v = surface.relax(body.field, v, tri)
    region = sdf.nearest_label(body.leaves, v)
    return _Mesh(v, tri, region, skel, m, gains)


def _bone_segments(skel: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's bone as a segment: start (J, 3) at the joint, end (J, 3) at its main child
    (spine_3 -> neck, pelvis -> spine_1) or, for leaves, at the tip of the body part."""
    p = skel.positions
    end = np.zeros_like(p)
    for j, name in enumerate(JOINT_NAMES):
        if name in skel.tips:
            end[j] = skel.tips[name]
        else:
            child = {"pelvis": "spine_1", "spine_3": "neck"}.get(name)
            if child is None:
                child = JOINT_NAMES[int(np.nonzero(JOINT_PARENTS == j)[0][0])]
            end[j] = p[J[child]]
    return p.copy(), end


def skin_weights(positions: np.ndarray, triangles: np.ndarray, region: np.ndarray,
                 skel: Skeleton, smooth_iterations: int = 30
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Four smooth influences per vertex.

    positions : (V, 3) bind-pose vertices; triangles : (T, 3); region : (V,) index into
    REGION_NAMES. Returns joints (V, 4) uint16 and weights (V, 4) float32 (rows sum to 1).

    Seed weights fall off as distance^-4 to the bones of the joints the vertex's region allows;
    Laplacian smoothing over the mesh blends them across joints and regions. A side's joints
    then fade out over the 2 cm about the midline (x = 0), so a vertex more than 1 cm into the
    body's right never follows a left joint, without a step in the weights at the crotch.
    At the shoulders the arm and clavicle weights are then re-cut (`_shoulder_falloff`) so the
    torso below them follows the spine. The four largest weights are kept and renormalised.
    """
    a, b = _bone_segments(skel)
    ab = b - a                                                     # (J, 3)
    ap = positions[:, None, :] - a[None]                           # (V, J, 3)
    t = np.clip(np.einsum("vjk,jk->vj", ap, ab) / np.einsum("jk,jk->j", ab, ab), 0.0, 1.0)
    dist = np.linalg.norm(ap - t[..., None] * ab, axis=-1)         # (V, J)

    allowed = np.zeros((len(REGION_NAMES), len(JOINT_NAMES)), dtype=bool)
    for r, name in enumerate(REGION_NAMES):
        allowed[r, [J[j] for j in REGIONS[name]]] = True
    w = np.where(allowed[region], (dist + 0.01) ** -4.0, 0.0)
    w /= w.sum(axis=1, keepdims=True)
    for _ in range(smooth_iterations):
        w = 0.5 * w + 0.5 * surface.vertex_neighbour_mean(w, triangles)
    w = _shoulder_falloff(positions, w, skel)
    side = np.array([1.0 if n.endswith("_l") else -1.0 if n.endswith("_r") else 0.0
                     for n in JOINT_NAMES])
    ramp = np.clip((positions[:, :1] * side + 0.01) / 0.02, 0.0, 1.0)   # (V, J)
    w = np.where(side == 0.0, w, w * ramp)
    top = np.argsort(-w, axis=1, kind="stable")[:, :4]
    tw = np.take_along_axis(w, top, axis=1)
    total = tw.sum(axis=1, keepdims=True)
    if np.any(total <= 0):
        raise ValueError("skin_weights: a vertex lost every influence to the side fade")
    return top.astype(np.uint16), (tw / total).astype(np.float32)


# The shoulder seam (see `_shoulder_falloff`); lengths in metres, in the A-pose bind, measured
# from the shoulder (upper-arm) joint: qx outward, qy up, qz forward.
SEAM_X = 0.014          # the seam: the vertical plane qx = SEAM_X, 2 mm outside the torso's side
SEAM_ARM = 0.9          # upper-arm share just outside the seam where it is a crease
SEAM_BAND = 0.03        # ... rising to 1 over this much farther out
SOFT_BAND = 0.05        # where the seam is soft: the arm's share ramps 0 -> 1 over this, centred
CREASE_BELOW = -0.10    # the armpit: at and below this height the seam is a crease all round
BACK_CREASE_TOP = -0.02  # on the back (qz < 0) the crease rises to this height
FREE_ABOVE = (-0.015, 0.015)  # from the first height to the second the smoothed weights return
SEAM_REACH = 0.3        # below qy = -SEAM_REACH (the elbow) the weights are left alone


def _smoothstep(x: np.ndarray) -> np.ndarray:
    """Hermite 0 -> 1 over x in [0, 1], clamped outside; any shape."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _shoulder_falloff(positions: np.ndarray, w: np.ndarray, skel: Skeleton) -> np.ndarray:
    """Smoothed weights (V, J) -> the same with a rig-like falloff at each shoulder.

    positions : (V, 3) the A-pose bind; w : (V, J) float64, rows summing to 1. Returns (V, J).

    Below the shoulder joint the torso (chest, back and sides, down from the armpit) follows
    the spine alone: no upper arm and no clavicle weight medial of the seam, the vertical plane
    SEAM_X outside the joint, which just clears the torso's side under the armpit. So raising
    the arms (the T-pose: clavicles 10 degrees, upper arms 35 more) leaves the torso where it
    was and the T-pose body measures as the A-pose one. Outside the seam the arm's share
    (upper arm, forearm, hand) is set:

    * in the armpit (qy <= CREASE_BELOW) and up the back of the shoulder to BACK_CREASE_TOP, a
      crease: 0 inside, SEAM_ARM just outside, 1 over SEAM_BAND. The posterior fold is where
      a tape across the back lies (Table 1's back width), and a vertex there that moved
      with a partial arm weight would change it; a real rig's armpit crease is as narrow;
    * elsewhere below the joint (the front of the shoulder, the deltoid), a smooth ramp over
      SOFT_BAND across the seam, the clavicle fading out with it on the torso side;
    * from FREE_ABOVE on up (the top of the shoulder) the smoothed distance weights, whose wide
      deltoid-to-clavicle blend lets the shoulder top round over when the arm rises.

    What the arm and clavicle lose goes to the spine weights the vertex already has (spine_3
    where it had none).
    """
    w = w.copy()
    spine_3 = J["spine_3"]
    for side, sign in (("_l", 1.0), ("_r", -1.0)):
        joint = skel.positions[J["upper_arm" + side]]
        qx = sign * (positions[:, 0] - joint[0])                                 # (V,) outward
        qy, qz = positions[:, 1] - joint[1], positions[:, 2] - joint[2]
        arm = [J[k + side] for k in ("upper_arm", "forearm", "hand")]
        clav = J["clavicle" + side]
        s = qx - SEAM_X
        crease = np.where(s >= 0, SEAM_ARM + (1 - SEAM_ARM) * _smoothstep(s / SEAM_BAND), 0.0)
        soft = _smoothstep(s / SOFT_BAND + 0.5)
        back = 1 - _smoothstep((qz + 0.02) / 0.04)                 # 1 behind, 0 in front
        eta = np.clip(back * (1 - _smoothstep((qy - BACK_CREASE_TOP) / 0.01))
                      + 1 - _smoothstep((qy - CREASE_BELOW) / 0.02), 0.0, 1.0)
        lo, hi = FREE_ABOVE
        sigma = np.where(qy > -SEAM_REACH, 1.0 - _smoothstep((qy - lo) / (hi - lo)), 0.0)
        a = w[:, arm].sum(axis=1)
        target = (1 - sigma) * a + sigma * (eta * crease + (1 - eta) * soft)   # arm's share
        # The arm's joints to `target` (in their proportions), the others to 1 - target.
        rest = np.ones(w.shape[1], dtype=bool)
        rest[arm] = False
        r = w[:, rest].sum(axis=1)
        w[:, rest] *= np.where(r > 1e-9, (1 - target) / np.maximum(r, 1e-9), 0.0)[:, None]
        w[:, spine_3] += np.where(r > 1e-9, 0.0, 1 - target)
        w[:, arm] *= np.where(a > 1e-9, target / np.maximum(a, 1e-9), 0.0)[:, None]
        w[:, arm[0]] += np.where(a > 1e-9, 0.0, target)
        # The clavicle leaves the torso side: its weight goes to the vertex's spine joints.
        c_keep = 1 - sigma * (eta * (s < 0) + (1 - eta) * (1 - soft))
        lost = w[:, clav] * (1 - c_keep)
        w[:, clav] -= lost
        spine = [J[k] for k in ("pelvis", "spine_1", "spine_2", "spine_3", "neck")]
        held = w[:, spine].sum(axis=1)
        w[:, spine] *= np.where(held > 1e-9, 1 + lost / np.maximum(held, 1e-9), 1.0)[:, None]
        w[:, spine_3] += np.where(held > 1e-9, 0.0, lost)
    return w


# --------------------------------------------------------------------------- posing

def _rot(axis, deg) -> np.ndarray:
    """(..., 4) xyzw quaternion of `deg` degrees (array) about `axis` (3,)."""
    deg = np.asarray(deg, dtype=np.float64)
    axis = np.broadcast_to(np.asarray(axis, dtype=np.float64), deg.shape + (3,))
    return quat_from_axis_angle(axis, np.radians(deg))


def _identity_quats(*shape) -> np.ndarray:
    q = np.zeros(shape + (4,))
    q[..., 3] = 1.0
    return q


def _offsets(positions: np.ndarray) -> np.ndarray:
    """World joint positions (J, 3) -> parent-relative translations (J, 3) (root: its own)."""
    off = positions.copy()
    off[1:] -= positions[JOINT_PARENTS[1:]]
    return off


def _world(offsets: np.ndarray, rotations: np.ndarray, root: np.ndarray | None = None
           ) -> np.ndarray:
    """Forward kinematics: offsets (J, 3), local rotations (N, J, 4), optional root
    translations (N, 3) -> world matrices (N, J, 4, 4)."""
    n = rotations.shape[0]
    t = np.repeat(offsets[None], n, axis=0)
    if root is not None:
        t[:, 0] = root
    local = trs_matrix(t, rotations, np.ones((n, len(JOINT_NAMES), 3)))
    return global_matrices(local, JOINT_PARENTS)


def _inverse_bind(positions: np.ndarray) -> np.ndarray:
    """(J, 3) joint positions of a bind pose with world-aligned joints -> (J, 4, 4) float64."""
    ib = np.repeat(np.eye(4)[None], positions.shape[0], axis=0)
    ib[:, :3, 3] = -positions
    return ib


def _skin(positions, joints, weights, bind, world) -> np.ndarray:
    """Skinned positions (N, V, 3) of the bind-pose mesh under world joint matrices (N, J)."""
    palette = world @ _inverse_bind(bind)[None]
    p, _ = linear_blend_skin(positions, np.zeros_like(positions), joints, weights, palette)
    return p


T_POSE_CLAVICLE_DEG = 10.0  # of the 45 degrees from A to T, the shoulder girdle lifts this much


def t_pose_rotations() -> np.ndarray:
    """(J, 4) local rotations taking the A-pose skeleton to the T-pose (arms horizontal)."""
    q = _identity_quats(len(JOINT_NAMES))
    z = (0.0, 0.0, 1.0)
    for side, sign in (("_l", 1.0), ("_r", -1.0)):
        q[J["clavicle" + side]] = _rot(z, sign * T_POSE_CLAVICLE_DEG)
        q[J["upper_arm" + side]] = _rot(z, sign * (A_POSE_DEG - T_POSE_CLAVICLE_DEG))
    return q


def _rebind_rotations(rotations: np.ndarray, pose: np.ndarray, offsets: np.ndarray
                      ) -> np.ndarray:
    """Clip rotations written for the A-pose bind -> the same motion on a skeleton re-bound
    (world-aligned) after the local rotations `pose` (J, 4).

    With C_j the world rotation of joint j in the new bind pose, a joint's world frame must be
    its A-pose-clip frame times C_j^-1, which gives Q'_j = C_parent Q_j C_j^-1.
    rotations : (N, J, 4) -> (N, J, 4).
    """
    c = matrix_to_quat(_world(offsets, pose[None])[0, :, :3, :3])       # (J, 4)
    c_parent = np.where((JOINT_PARENTS >= 0)[:, None], c[np.maximum(JOINT_PARENTS, 0)],
                        _identity_quats(len(JOINT_NAMES)))
    c_inv = c * np.array([-1.0, -1.0, -1.0, 1.0])
    return quat_multiply(quat_multiply(c_parent[None], rotations), c_inv[None])


# --------------------------------------------------------------------------- clips

WALK_CYCLE_S = 1.1      # one stride (two steps): ~110 steps per minute
IDLE_CYCLE_S = 3.0      # one slow weight shift and breath
CLIP_KEYS = 31          # keys per cycle, first == last


# The arms hang in the clips, not in the 45-degree bind. Per sex, in degrees: the upper arm's
# angle from the vertical in the frontal plane, and the forearm's carrying angle (outward at
# the elbow; larger in women, whose wider hips the hands must clear). The shoulder girdle
# settles CLAVICLE_DROP_DEG below its bind pose.
ARM_HANG = {"female": (12.0, 8.0), "male": (10.0, 6.0)}
CLAVICLE_DROP_DEG = 3.0


def _arm_pose(q: np.ndarray, side: str, hang: tuple[float, float], flexion, elbow, lift=0.0,
              protraction=0.0) -> None:
    """Write the local rotations of one arm into q (N, J, 4), in place.

    side : "_l" | "_r"; hang : (upper arm from vertical, carrying angle), an ARM_HANG value;
    the others are (N,) degrees or scalars. flexion: shoulder flexion (the hand moves to +Z)
    of the hanging arm; elbow: forearm flexion (folds forward); lift: the clavicle's elevation
    above its dropped rest; protraction: the clavicle's forward swing. The upper arm is first
    brought down from the bind (about Z), then flexed about the clavicle's X, so flexion is a
    sagittal swing of the hanging arm.
    """
    n = q.shape[0]
    flexion, elbow, lift, protraction = (np.broadcast_to(np.asarray(v, dtype=np.float64), (n,))
                                         for v in (flexion, elbow, lift, protraction))
    mirror = 1.0 if side == "_l" else -1.0
    x, y, z = np.eye(3)
    upper, carrying = hang
    down = 90.0 - upper - A_POSE_DEG - CLAVICLE_DROP_DEG   # from the bind, below the clavicle
    # Rotations about +Z raise the left arm and lower the right one; about +Y they take the
    # left shoulder back and the right one forward.
    q[:, J["clavicle" + side]] = quat_multiply(_rot(y, -mirror * protraction),
                                               _rot(z, mirror * (lift - CLAVICLE_DROP_DEG)))
    q[:, J["upper_arm" + side]] = quat_multiply(_rot(x, -flexion),
                                                _rot(z, np.full(n, -mirror * down)))
    # Forearm, in the upper arm's frame (where the arm still points along its bind direction):
    # the carrying angle opens it outward in the frontal plane, then it flexes about the elbow.
    carried = _rotate_z(arm_direction(A_POSE_DEG) * (mirror, 1.0, 1.0), mirror * carrying)
    hinge = np.cross(carried, z)                       # a positive angle folds it to +Z
    q[:, J["forearm" + side]] = quat_multiply(_rot(hinge, elbow),
                                              _rot(z, np.full(n, mirror * carrying)))


def _rotate_z(v: np.ndarray, deg: float) -> np.ndarray:
    """(3,) vector v rotated by deg degrees about +Z."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _bump(phase: np.ndarray, centre: float, width: float) -> np.ndarray:
    """Periodic Gaussian bump on the unit phase circle."""
    d = (phase - centre + 0.5) % 1.0 - 0.5
    return np.exp(-0.5 * (d / width) ** 2)


def _walk_angles(phase: np.ndarray) -> dict[str, np.ndarray]:
    """Sagittal gait curves in degrees for one leg and arm at gait phase (N,) in [0, 1), heel
    strike of that leg at 0 (shapes after Winter's normal-gait averages, smoothed)."""
    c = np.cos(2 * np.pi * phase)
    return {
        "hip": 9.0 + 21.0 * c,   # flexion: +30 at heel strike, -12 at push-off
        "knee": 4.0 + 14.0 * _bump(phase, 0.14, 0.06) + 56.0 * _bump(phase, 0.72, 0.1),
        "ankle": (-6.0 * _bump(phase, 0.05, 0.035) + 9.0 * _bump(phase, 0.42, 0.1)
                  - 17.0 * _bump(phase, 0.62, 0.045) + 2.0 * _bump(phase, 0.85, 0.08)),
        "toe": 22.0 * _bump(phase, 0.57, 0.05),
        # The arm swings opposite to its own leg: back (extension) at that leg's heel strike,
        # forward at its push-off; the elbow bends more on the forward swing.
        "shoulder": 2.0 - 19.0 * c,
        "elbow": 22.0 - 12.0 * c,
    }


def _walk_pose(times: np.ndarray, skel: Skeleton, hang: tuple[float, float]
               ) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (N, J, 4) and pelvis translations (N, 3) of the walk before the floor
    and forward-speed adjustment (root at its bind height, no forward motion); hang: the arms'
    rest (ARM_HANG)."""
    n = times.shape[0]
    phase = times / WALK_CYCLE_S
    q = _identity_quats(n, len(JOINT_NAMES))
    x, y, z = np.eye(3)
    for side, offset in (("_l", 0.0), ("_r", 0.5)):
        own = (phase + offset) % 1.0   # this side's gait phase
        a = _walk_angles(own)
        # Flexion is a rotation about -X for hip, ankle, toe and shoulder (the distal end
        # moves to +Z) and about +X for the knee (the foot moves back).
        q[:, J["thigh" + side]] = _rot(x, -a["hip"])
        q[:, J["calf" + side]] = _rot(x, a["knee"])
        q[:, J["foot" + side]] = _rot(x, -a["ankle"])
        q[:, J["toe" + side]] = _rot(x, -a["toe"])
        # the shoulder girdle swings back with its arm
        _arm_pose(q, side, hang, a["shoulder"], a["elbow"],
                  protraction=-2.0 * np.cos(2 * np.pi * own))
    c, s = np.cos(2 * np.pi * phase), np.sin(2 * np.pi * phase)
    # Pelvis: turns with the swinging leg, drops on the swing side, sways over the stance leg.
    q[:, J["pelvis"]] = quat_multiply(_rot(y, -5.0 * c), _rot(z, 3.0 * s))
    q[:, J["spine_1"]] = _rot(z, -2.0 * s)
    q[:, J["spine_2"]] = _rot(y, 3.0 * c)
    q[:, J["spine_3"]] = quat_multiply(_rot(y, 3.0 * c), _rot(x, 2.0))   # slight lean in
    q[:, J["neck"]] = _rot(y, -1.0 * c)
    root = np.repeat(skel.positions[J["pelvis"]][None], n, axis=0)
    root[:, 0] += 0.02 * s
    return q, root


def _idle_pose(times: np.ndarray, skel: Skeleton, hang: tuple[float, float]
               ) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (N, J, 4) and pelvis translations (N, 3) of the idle: the weight moves
    from foot to foot with the feet planted, the chest and shoulders rise once per cycle, the
    arms (at rest as `hang`, ARM_HANG) hang relaxed at the sides."""
    n = times.shape[0]
    w = 2 * np.pi * times / IDLE_CYCLE_S
    q = _identity_quats(n, len(JOINT_NAMES))
    x, y, z = np.eye(3)
    p = skel.positions
    sway = 0.012 * np.sin(w)                      # metres, toward the loaded (+X: left) leg
    roll = 1.2 * np.sin(w)                        # degrees; the unloaded hip drops
    leg = p[J["thigh_l"]][1] - p[J["foot_l"]][1]
    lean = np.degrees(np.arctan2(sway, leg))      # legs lean so the feet stay put
    q[:, J["pelvis"]] = _rot(z, roll)
    for side, mirror in (("_l", 1.0), ("_r", -1.0)):
        q[:, J["thigh" + side]] = _rot(z, -roll - lean)
        q[:, J["foot" + side]] = _rot(z, lean)
        # the unloaded knee softens
        q[:, J["calf" + side]] = _rot(x, 2.5 * (1.0 - mirror * np.sin(w)))
        # relaxed arms, a little forward; the shoulders rise with the breath
        _arm_pose(q, side, hang, 3.0 - 1.5 * np.sin(w + 0.7), 14.0 + 2.0 * np.sin(w + 0.3),
                  lift=1.2 * np.sin(w - 1.0))
    q[:, J["spine_1"]] = _rot(z, -0.6 * roll)
    q[:, J["spine_3"]] = _rot(x, -1.2 * np.sin(w - 1.0))     # breathing: the chest lifts
    q[:, J["head"]] = quat_multiply(_rot(y, 3.0 * np.sin(w + 1.2)), _rot(z, -0.5 * roll))
    root = np.repeat(p[J["pelvis"]][None], n, axis=0)
    root[:, 0] += sway
    return q, root


def _grounded(mesh: _Mesh, joints, weights, rotations, root) -> np.ndarray:
    """Root translations (N, 3) with the height moved so the lowest skinned vertex of every
    frame is on the floor: the pelvis bobs as a walker's does and no foot sinks in."""
    bind = mesh.skeleton.positions
    world = _world(_offsets(bind), rotations, root)
    pos = _skin(mesh.positions, joints, weights, bind, world)
    out = root.copy()
    out[:, 1] -= pos[:, :, 1].min(axis=1)
    return out


def _walk_speed(mesh: _Mesh, joints, weights, rotations, root, times) -> float:
    """Forward speed (m/s) that keeps the stance foot still: how fast the left sole moves back
    relative to the pelvis in mid-stance (phase 0.1 to 0.4), by least squares."""
    bind = mesh.skeleton.positions
    sole = np.nonzero((mesh.region == REGION_NAMES.index("foot_l"))
                      & (mesh.positions[:, 1] < 0.01))[0]
    world = _world(_offsets(bind), rotations, root)
    pos = _skin(mesh.positions[sole], joints[sole], weights[sole], bind, world)
    phase = times / WALK_CYCLE_S
    keep = (phase > 0.1) & (phase < 0.4)
    slope = np.polyfit(times[keep], pos[keep, :, 2].mean(axis=1), 1)[0]
    return float(-slope)


def _channels(rotations: np.ndarray, root: np.ndarray, times: np.ndarray) -> list[Channel]:
    """One LINEAR rotation channel per joint that moves, and the pelvis translation."""
    t = times.astype(np.float32)
    out = [Channel(J["pelvis"], "translation", "LINEAR", t, root.astype(np.float32))]
    for j in range(len(JOINT_NAMES)):
        r = rotations[:, j]
        r = r * np.where(r[:, 3:4] < 0, -1.0, 1.0)   # one hemisphere, so slerp takes short arcs
        if np.abs(r - _identity_quats(1)[0]).max() > 1e-9:
            out.append(Channel(j, "rotation", "LINEAR", t, r.astype(np.float32)))
    return out


def _clips(mesh: _Mesh, joints, weights, sex: str, pose: str) -> tuple[list[Clip], dict]:
    """The walk and idle clips of `sex` for the `pose` bind, and their metadata for
    Template.extras."""
    skel = mesh.skeleton
    offsets = _offsets(skel.positions)
    t_walk = np.linspace(0.0, WALK_CYCLE_S, CLIP_KEYS)
    q, root = _walk_pose(t_walk, skel, ARM_HANG[sex])
    root = _grounded(mesh, joints, weights, q, root)
    speed = _walk_speed(mesh, joints, weights, q, root, t_walk)
    root[:, 2] += speed * t_walk
    t_idle = np.linspace(0.0, IDLE_CYCLE_S, CLIP_KEYS)
    qi, root_i = _idle_pose(t_idle, skel, ARM_HANG[sex])
    root_i = _grounded(mesh, joints, weights, qi, root_i)
    if pose == "t":
        q = _rebind_rotations(q, t_pose_rotations(), offsets)
        qi = _rebind_rotations(qi, t_pose_rotations(), offsets)
    clips = [Clip("walk", _channels(q, root, t_walk)),
             Clip("idle", _channels(qi, root_i, t_idle))]
    meta = {
        "walk": {"loop": True, "duration_s": WALK_CYCLE_S,
                 "stride_m": round(speed * WALK_CYCLE_S, 6), "speed_mps": round(speed, 6),
                 "root_motion": "pelvis +Z"},
        "idle": {"loop": True, "duration_s": IDLE_CYCLE_S, "root_motion": "none"},
    }
    return clips, meta


# --------------------------------------------------------------------------- templates

def build_mannequin(sex: str = "female", pose: str = "a") -> Template:
    """The default mannequin of `sex` ('female' | 'male') bound in `pose` ('a': arms 45 degrees
    down, 't': arms horizontal). Both poses share one mesh (same vertex order, triangles and
    weights); the T-pose positions are the A-pose body posed by linear blend skinning."""
    if sex not in SEXES:
        raise ValueError(f"sex must be one of {SEXES}, got {sex!r}")
    if pose not in POSES:
        raise ValueError(f"pose must be one of {POSES}, got {pose!r}")
    mesh = _mesh(sex)
    joints, weights = skin_weights(mesh.positions, mesh.triangles, mesh.region, mesh.skeleton)
    bind = mesh.skeleton.positions
    positions = mesh.positions
    if pose == "t":
        world = _world(_offsets(bind), t_pose_rotations()[None])
        positions = _skin(positions, joints, weights, bind, world)[0]
        bind = world[0, :, :3, 3]
    clips, clip_meta = _clips(mesh, joints, weights, sex, pose)
    nj = len(JOINT_NAMES)
    m = mesh.means
    template = Template(
        positions=positions.astype(np.float32),
        normals=vertex_normals(positions, mesh.triangles),
        triangles=mesh.triangles.astype(np.uint32),
        joints=joints,
        weights=weights,
        node_names=list(JOINT_NAMES),
        node_parents=JOINT_PARENTS.copy(),
        node_translations=_offsets(bind).astype(np.float32),
        node_rotations=_identity_quats(nj).astype(np.float32),
        node_scales=np.ones((nj, 3), dtype=np.float32),
        skin_joints=np.arange(nj, dtype=np.int32),
        inverse_bind=_inverse_bind(bind).astype(np.float32),
        clips=clips,
        name=f"mannequin_{sex}" + ("_tpose" if pose == "t" else ""),
        extras={
            "generator": "crowd.mannequin", "version": VERSION, "sex": sex, "pose": pose,
            "arm_angle_deg": A_POSE_DEG if pose == "a" else 0.0,
            "source": "ANSUR II means, crowd/data/ansur2_means.json",
            "targets_mm": {k: round(1000 * m[v], 3)
                           for k, v in {**GIRTHS, **{f"{k}_height": v for k, v in
                                                     HEIGHTS.items()}}.items()},
            "landmarks_m": {"waist_height": m["waistheightomphalion"],
                            "buttock_height": m["buttockheight"],
                            "chest_height": m["chestheight"],
                            "thigh_height": m["crotchheight"] - THIGH_BELOW_CROTCH},
            "clips": clip_meta,
        },
    )
    template.check()
    return template


FILES = {("female", "a"): "mannequin_female.glb", ("male", "a"): "mannequin_male.glb",
         ("female", "t"): "mannequin_female_tpose.glb", ("male", "t"): "mannequin_male_tpose.glb"}


def write_mannequins(out_dir: str | Path) -> list[Path]:
    """Build and save the four shipped mannequins into out_dir; returns their paths."""
    from ..exchange import gltf_io
    from ..exchange.io_util import make_folder

    out = Path(out_dir)
    make_folder(out)
    paths = []
    for (sex, pose), fname in FILES.items():
        path = out / fname
        gltf_io.save(build_mannequin(sex, pose), path)
        paths.append(path)
    return paths
