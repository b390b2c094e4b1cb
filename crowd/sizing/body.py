"""Body parameters and the size deformation of a template (paper §3.3-3.4): the numpy reference.

A body is 21 multipliers (`PARAMS`, 1 = the template), one per Table-1 measurement
(`KEY_PARAM`): eight bone-length factors, the crotch depth and twelve girth/shape
factors. `deform` turns (N, 21) parameters into N deformed bind poses (positions, analytic
normals) and N adapted skeletons (node rest translations, inverse bind matrices), so that
linear blend skinning with the template's own clip rotations plays the animation on each new
body.

The deformation of a vertex is a closed-form function of a little data computed once per
template (`BodyModel`: per vertex up to four deformation bones, their weights and the weights'
surface gradients; per bone its joint, axis, length, chain and profile knots; the trunk frame)
and of the body's coefficient row (`coefficients`, (N, C), laid out by `Layout`). No step looks
at a vertex's neighbours, solves anything per vertex, or processes a body's mesh, so a GLSL
compute shader can replicate it line by line; `displacement` is the reference it is tested
against.

The math (length fields, limb girth profiles, the trunk field, the Jacobian and normals) is
written out in `docs/sizing.md`; the GLSL twin is `shaders/common/deform.glsl`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..analysis.landmarks import KEYS, analyse, mid_scye_height
from ..analysis.measure import Measurer
from ..analysis.rig import SIDES, Rig, find_rig
from ..analysis.segmentation import REGION_ID, Segmentation, chain_owners, segment
from ..errors import CrowdError
from ..mesh import weld_map
from ..template import Template
from ..transforms import trs_matrix

# --- the parameter layout -------------------------------------------------------------------

# One multiplier per body parameter, 1 = the template. Lengths scale bones (both sides alike:
# Table 1 measures the right side and the body stays symmetric); girths scale profiles.
PARAMS = (
    "calf_length", "thigh_length", "crotch_depth", "spine_length", "upper_spine_length",
    "neck_length", "clavicle_length", "upper_arm_length", "forearm_length",
    "ankle_girth", "calf_girth", "knee_girth", "thigh_girth", "wrist_girth",
    "upper_arm_girth", "hip_girth", "waist_girth", "chest_depth", "chest_breadth",
    "belly_depth", "buttock_depth",
)
PARAM_ID = {name: i for i, name in enumerate(PARAMS)}
# The measurement each parameter is the multiplier of (§3.5.2: one multiplier per landmark).
# The fit solves them jointly: lengths also move where girths are taken.
KEY_PARAM = {
    "ankle_girth": "ankle_girth", "calf_girth": "calf_girth", "knee_girth": "knee_girth",
    "thigh_girth": "thigh_girth", "wrist_girth": "wrist_girth",
    "upper_arm_girth": "upper_arm_girth", "hip_girth": "hip_girth",
    "waist_girth": "waist_girth", "front_lower_torso": "belly_depth",
    "back_lower_torso": "buttock_depth", "chest_girth": "chest_depth",
    "back_width": "clavicle_length", "chest_width": "chest_breadth",
    "inside_leg": "calf_length", "waist_knee_length": "thigh_length",
    "waist_height": "crotch_depth", "back_length": "spine_length",
    "upper_arm_length": "upper_arm_length", "forearm_length": "forearm_length",
    "scye_length": "upper_spine_length", "body_height": "neck_length",
}
PARAM_KEY = {p: k for k, p in KEY_PARAM.items()}
assert sorted(KEY_PARAM) == sorted(KEYS) and sorted(PARAM_KEY) == sorted(PARAMS)

# Bones each length parameter scales ('spine' is spine_1 .. spine_n-1, 'upper_spine' spine_n;
# the pelvis bone, from the pelvis joint up to spine_1, is the spine's too).
LENGTH_ROLES = {"calf_length": ("calf_l", "calf_r"), "thigh_length": ("thigh_l", "thigh_r"),
                "spine_length": ("pelvis", "spine"),
                "upper_spine_length": ("upper_spine",), "neck_length": ("neck",),
                "clavicle_length": ("clavicle_l", "clavicle_r"),
                "upper_arm_length": ("upper_arm_l", "upper_arm_r"),
                "forearm_length": ("forearm_l", "forearm_r")}
LENGTH_CHAINS = ("torso",) + tuple(f"{limb}_{s}" for limb in ("arm", "leg") for s in SIDES)
LIMB_CHAINS = tuple(f"{limb}_{s}" for limb in ("leg", "arm") for s in SIDES)
_LIMB_ROLES = {"leg": ("thigh", "calf", "foot"), "arm": ("upper_arm", "forearm", "hand")}
# Limb girth profiles: (knot, parameter or None for 1). A knot named after a landmark sits on
# that landmark's slice; 'hip', 'ankle' and 'shoulder' are the chain's joints (t = 0 / 2).
LEG_KNOTS = (("hip", None), ("thigh_girth", "thigh_girth"), ("knee_girth", "knee_girth"),
             ("calf_girth", "calf_girth"), ("ankle_girth", "ankle_girth"), ("ankle", None))
ARM_KNOTS = (("shoulder", None), ("upper_arm_girth", "upper_arm_girth"),
             ("wrist_girth", "wrist_girth"))
# Landmarks whose slice a rule places anew on every body (the calf's maximum and the ankle's
# minimum over a range, the thigh a fraction of stature below the crotch) hold their
# multiplier over a plateau this half-width round the template's slice (chain units: a bone
# is 1): there the girth is the template's times the multiplier wherever the rule lands, so
# a flat minimum stays where it was (on a single knot, the profile's curvature round it moved
# the ankle's minimum to the end of its range).
LIMB_PLATEAU = {"thigh_girth": 0.08, "calf_girth": 0.08, "ankle_girth": 0.08}
# The crotch depth multiplier D lifts the legs' roots up the trunk by (D - 1) CROTCH_CLIMB
# times the template's crotch depth, so the hip joints end (2 D - 1) times as high above the
# crotch as the template's: with the waist taken from the skeleton, this sets the rise from
# the crotch to the waist apart from the trunk's length. The skeleton's waist is ANSUR II's
# omphalion within 19-21 mm (SD), so a body fitted to a survey's omphalion may need its hip
# joints anywhere from below the crotch to three times as high.
CROTCH_CLIMB = 2.0
# Trunk profiles: (knot, lateral parameter, depth parameter); None holds 1.
TRUNK_KNOTS = (("thigh", None, None), ("hip", "hip_girth", "hip_girth"),
               ("waist", "waist_girth", "waist_girth"),
               ("chest", "chest_breadth", "chest_depth"), ("shoulder", None, None))
TRUNK_ROLES = ("pelvis", "spine", "neck", "clavicle", "thigh")

MULTIPLIER_RANGE = (0.1, 10.0)  # §3.5.2: "the multiplier value varies between [0.1, 10]"
RAMP_FRACTION = 0.05   # of a bone's length: each end ramp of the length clamp spans 2h, and a
# length multiplier F compresses the plateau between the ramps by 1 + k = (F - 2h/l) / (1 - 2h/l):
# positive for every F > 2 RAMP_FRACTION = 0.1, the lower end of MULTIPLIER_RANGE
RAMP_MAX = 0.02        # metres; ... at most 4 cm on long bones
HEAD_SHARE = 0.5       # the head scales by this share of the neck's multiplier - 1
ROOT_BLEND = 0.5       # of a limb's root bone: where its skin stops following the torso's field
ARMPIT_BLEND = 0.8     # of the upper arm: where its skin stops taking the trunk field (at 0.5
# the inner arm below the armpit, 12 cm down the bone in the A-pose, still folded under chests
# widened by a quarter)
SIGMA_FRACTION = 0.25  # half-width W of the front/back blend, of the shorter crotch extent
# Crotch shift c = e SHIFT_MAX tanh(SHIFT_GAIN (Bk - Fb) e_f / (SHIFT_MAX e)), with e = e_f
# for c >= 0 (the back stretches: any c is safe) and e = e_b m, m = min(1, Fb, Bk), for c < 0:
# |c| < e_b m / 1.5 keeps z' monotone, psi_z's slope being at most 1.5 / e_b and the depth
# map's at least m.
SHIFT_GAIN = 0.25
SHIFT_MAX = 0.6
# psi_u is 1 within this fraction of the hip joints' half-spacing. 0: it fades from the
# midline, over the whole half-spacing; from 0.3 it fell so steeply that the crotch shift of deep
# buttocks (up to 19 cm) turned faces over under them (6 of 1,000 ANSUR II-like men).
CROTCH_CORE = 0.0
MIN_KNOT_GAP = 0.05    # knots closer than this (t units, or this fraction of h-range) move apart
BASIS_CHUNK = 4096     # vertices per block when building a whole template's basis
SMOOTH_WIDTH = 0.03    # metres over which the deformation weights change, at least
SMOOTH_RATE = 0.5      # of the way to the neighbours' mean per smoothing step


class BodyError(CrowdError, ValueError):
    """A template the deformation cannot be set up on, or bad parameters: names the template
    and what is wrong."""


def _smooth(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """S(u) = 3u^2 - 2u^3 on u clamped to [0, 1], and dS/du (0 outside)."""
    c = np.clip(u, 0.0, 1.0)
    inside = (u > 0.0) & (u < 1.0)
    return c * c * (3.0 - 2.0 * c), np.where(inside, 6.0 * c * (1.0 - c), 0.0)


def profile_basis(x: np.ndarray, knots: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                             np.ndarray]:
    """The C1 zero-slope spline through `knots` (K,) increasing, as a basis.

    x : (...) positions. Returns lo (...) int64, the knot interval [lo, lo + 1]; s (...) the
    weight of knot lo + 1 (knot lo has 1 - s); ds (...) ds/dx. A profile with knot values
    v (K,) is v[lo] (1 - s) + v[lo + 1] s, constant (= the end value) beyond the ends.
    """
    k = knots.shape[0]
    lo = np.clip(np.searchsorted(knots, x, side="right") - 1, 0, k - 2)
    width = knots[lo + 1] - knots[lo]
    s, ds = _smooth((x - knots[lo]) / width)
    return lo, s, ds / width


def length_clamp(x: np.ndarray, length: np.ndarray, ramp: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """The C1 clamp s(x) of `docs/sizing.md` and s'(x); length, ramp broadcast with x.
    Zero (and zero slope) where length is 0 (leaf bones)."""
    h = np.maximum(ramp, 1e-12)
    a, b = 2.0 * h, length - 2.0 * h
    s = np.where(x <= 0.0, 0.0,
        np.where(x < a, x * x / (4.0 * h),
        np.where(x < b, x - h,
        np.where(x < length, length - 2.0 * h - (length - x) ** 2 / (4.0 * h),
                 length - 2.0 * h))))
    ds = np.where(x <= 0.0, 0.0,
         np.where(x < a, x / (2.0 * h),
         np.where(x < b, 1.0,
         np.where(x < length, (length - x) / (2.0 * h), 0.0))))
    live = length > 0.0
    return np.where(live, s, 0.0), np.where(live, ds, 0.0)


def _root_blend(x: np.ndarray, width: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """beta = S(x / width) and d beta / dx for the limbs (width > 0); 1 and 0 for the torso
    (width 0), whose field needs no blend."""
    w = np.maximum(width, 1e-12)
    b, db = _smooth(x / w)
    limb = width > 0
    return np.where(limb, b, 1.0), np.where(limb, db / w, 0.0)


# --- the coefficient layout ---------------------------------------------------------------

@dataclass(frozen=True)
class Layout:
    """Where each body coefficient sits in a row of `coefficients` (N, C) float64.

    R = 5 length chains (LENGTH_CHAINS), B deformation bones, 4 limb chains (LIMB_CHAINS) x
    `knots` (padded) knot values, K trunk knots. Blocks, in order (offsets are attributes):
      root (R, 3): r_c, the displacement of each length chain's root joint before the floor
          shift (row-major: chain then x, y, z);
      k (B,): stretch coefficient k_j of each bone (0 without a length parameter);
      radial (4, knots): r - 1 at each limb knot (padding 0);
      head (1,): eta - 1;
      alpha (K,), beta (K,): lateral / depth trunk factors - 1 at TRUNK_KNOTS;
      lower (3,): Fb - 1, Bk - 1, c (crotch shift, metres);
      cross (3, K): (beta_k - 1) (Fb - 1), (beta_k - 1) (Bk - 1), (beta_k - 1) c;
      floor (1,): sigma, the shift along up that keeps the feet on the floor.
    """

    bones: int
    knots: int
    trunk: int

    @property
    def root(self) -> slice:
        return slice(0, 3 * len(LENGTH_CHAINS))

    @property
    def k(self) -> slice:
        return slice(self.root.stop, self.root.stop + self.bones)

    @property
    def radial(self) -> slice:
        return slice(self.k.stop, self.k.stop + len(LIMB_CHAINS) * self.knots)

    @property
    def head(self) -> int:
        return self.radial.stop

    @property
    def alpha(self) -> slice:
        return slice(self.head + 1, self.head + 1 + self.trunk)

    @property
    def beta(self) -> slice:
        return slice(self.alpha.stop, self.alpha.stop + self.trunk)

    @property
    def lower(self) -> slice:
        return slice(self.beta.stop, self.beta.stop + 3)

    @property
    def cross(self) -> slice:
        return slice(self.lower.stop, self.lower.stop + 3 * self.trunk)

    @property
    def floor(self) -> int:
        return self.cross.stop

    @property
    def size(self) -> int:
        return self.floor + 1


@dataclass
class _Coef:
    """A coefficient array (N, C) split into its blocks (views)."""

    root: np.ndarray     # (N, R, 3)
    k: np.ndarray        # (N, B)
    radial: np.ndarray   # (N, 4, knots)
    head: np.ndarray     # (N,)
    alpha: np.ndarray    # (N, K)
    beta: np.ndarray     # (N, K)
    lower: np.ndarray    # (N, 3)
    cross: np.ndarray    # (N, 3, K)
    floor: np.ndarray    # (N,)


def _split(layout: Layout, c: np.ndarray) -> _Coef:
    n = c.shape[0]
    return _Coef(root=c[:, layout.root].reshape(n, len(LENGTH_CHAINS), 3), k=c[:, layout.k],
                 radial=c[:, layout.radial].reshape(n, len(LIMB_CHAINS), layout.knots),
                 head=c[:, layout.head], alpha=c[:, layout.alpha], beta=c[:, layout.beta],
                 lower=c[:, layout.lower], cross=c[:, layout.cross].reshape(n, 3, layout.trunk),
                 floor=c[:, layout.floor])


# --- the per-template model -----------------------------------------------------------------

@dataclass
class Trunk:
    """The trunk frame and the heights and depths its profiles are placed at.

    origin (3,): the pelvis joint; up, left, front (3,): the body axes (rig); slope (2,):
    (a_u, a_z), horizontal drift of the pelvis-to-neck axis per metre of height.
    knots (K,): heights (along up, from the origin) of TRUNK_KNOTS.
    lower (4,): pi_h's knots (h_low, h_hip, h_waist, h_chest); crotch (3,): psi_h's (h_low,
    h_crotch, h_hip), also q's with h_waist. z_c: the crotch point's depth; extent (2,):
    (e_f, e_b), its distance to the front and the back end of the crotch curve; sigma_w: W;
    core (2,): (u0, u1) of psi_u.
    girdle (2,): gamma's knots (the chest girth's height and mid-scye).
    """

    origin: np.ndarray
    up: np.ndarray
    left: np.ndarray
    front: np.ndarray
    slope: np.ndarray
    knots: np.ndarray
    lower: np.ndarray
    crotch: np.ndarray
    z_c: float
    extent: np.ndarray
    sigma_w: float
    core: np.ndarray
    girdle: np.ndarray


@dataclass
class BodyModel:
    """Everything `deform` needs about one template, computed once (`build_model`).

    Deformation bones (B): the rig's chain joints (pelvis, spine_1..n, neck, head, clavicles,
    upper arm, forearm, hand, thigh, calf, foot); every other joint belongs to its nearest
    chain ancestor (a toe to its foot, a finger to its hand).

    bone_joint (B,) int64: skin joint of each bone; bone_role: its rig role.
    bone_pos (B, 3), bone_axis (B, 3) float64: joint and unit LCS +X (bind space).
    bone_len (B,): length to its chain child (0: a leaf); bone_ramp (B,): h_j.
    bone_param (B,) int64: PARAMS index of its length multiplier, -1 for none.
    bone_chain (B,) int64: its LENGTH_CHAINS index; chain_root (R,) int64: each chain's root
        bone; chain_blend (R,): ROOT_BLEND l_root of the limbs (0 for the torso).
    bone_limb (B,) int64: LIMB_CHAINS index for the girth profile, -1 for none; bone_t0,
        bone_tl (B,): t = t0 + x / tl; bone_rframe (B,) int64: the bone whose joint and axis
        the profile's x and radial offset are taken in (its own; for a foot, the calf).
    bone_trunk (B,) bool: takes the trunk field; bone_head (B,) bool: the head;
        bone_girdle (B,) bool: a clavicle (a limb's bone whose skin follows the torso).
    vertex_bone (V, 4) int64, vertex_weight (V, 4) float64 (rows sum to 1, zero-padded),
        vertex_grad (V, 4, 3) float64 (1/m): the deformation weights and their surface
        gradients, equal within every welded group.
    limb_knots (4, knots) float64 chain coordinates (padded with increasing dummies);
        limb_params (4, knots) int64 PARAMS index per knot, -1 for 1; limb_count (4,).
    trunk: the Trunk frame; alpha_params, beta_params (K,) int64 (-1 for 1).
    node_owner (M,) int64: the bone whose chain field moves node m (its parent's nearest
        deformation bone), -1 for none; node_s (M, B): s_j(x_j) at the node for every bone;
        node_beta (M,): beta of the owner's chain at the node; node_gamma (M,): gamma there;
        node_offset (M, 3): node - owner
        joint; node_world (M, 4, 4): bind-pose world matrices of all nodes.
    feet (2,) int64 foot bones; sole (2,): each foot's lowest height along up; floor: the
        lower of the two; hips (2,) int64 thigh bones (leg ratio).
    crotch_depth: the hip joints' height above the crotch point (at least a tenth of the
        crotch-to-waist rise), metres: the crotch depth multiplier's unit.
    measurer: the template's Table-1 proxies (`crowd.analysis.landmarks.analyse`).
    notes: what the template cannot do (a parameter without a bone), for reports.
    """

    template: Template
    rig: Rig
    segmentation: Segmentation
    measurer: Measurer
    bone_joint: np.ndarray
    bone_role: tuple[str, ...]
    bone_pos: np.ndarray
    bone_axis: np.ndarray
    bone_len: np.ndarray
    bone_ramp: np.ndarray
    bone_param: np.ndarray
    bone_chain: np.ndarray
    chain_root: np.ndarray
    chain_blend: np.ndarray
    bone_limb: np.ndarray
    bone_rframe: np.ndarray
    bone_t0: np.ndarray
    bone_tl: np.ndarray
    bone_trunk: np.ndarray
    bone_head: np.ndarray
    bone_girdle: np.ndarray
    vertex_bone: np.ndarray
    vertex_weight: np.ndarray
    vertex_grad: np.ndarray
    limb_knots: np.ndarray
    limb_params: np.ndarray
    limb_count: np.ndarray
    trunk: Trunk
    alpha_params: np.ndarray
    beta_params: np.ndarray
    node_owner: np.ndarray
    node_s: np.ndarray
    node_beta: np.ndarray
    node_gamma: np.ndarray
    node_offset: np.ndarray
    node_world: np.ndarray
    feet: np.ndarray
    sole: np.ndarray
    floor: float
    hips: np.ndarray
    crotch_depth: float
    notes: tuple[str, ...] = ()
    cache: dict = field(default_factory=dict, repr=False)  # bases, fit's Jacobian; derived

    @property
    def layout(self) -> Layout:
        return Layout(bones=self.bone_joint.shape[0], knots=self.limb_knots.shape[1],
                      trunk=self.trunk.knots.shape[0])

    @property
    def name(self) -> str:
        return self.template.name

    def basis(self, vertices: np.ndarray | None = None, jacobian: bool = False
              ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """The displacement of `vertices` (U,) (all when None) for each unit coefficient:
        (C, U, 3) float64, and with jacobian also J - I (C, U, 3, 3). For coefficients c
        (N, C) the displacements are c @ basis. Cached per vertex set."""
        idx = (np.arange(self.template.num_vertices) if vertices is None
               else np.asarray(vertices, dtype=np.int64))
        key = (idx.tobytes(), jacobian)
        if key not in self.cache:
            eye = np.eye(self.layout.size)
            parts = [displacement(self, eye, idx[lo:lo + BASIS_CHUNK], jacobian)
                     for lo in range(0, idx.size, BASIS_CHUNK)]
            disp = np.concatenate([p[0] for p in parts], axis=1)
            self.cache[key] = ((disp, np.concatenate([p[1] for p in parts], axis=1))
                                if jacobian else disp)
        return self.cache[key]


def _bone_region(role: str) -> str:
    """The segmentation region (REGIONS) a deformation bone's vertices lie in."""
    for limb, roles in _LIMB_ROLES.items():
        for s in SIDES:
            if role in {f"{r}_{s}" for r in roles}:
                return f"{limb}_{s}"
    return "head" if role == "head" else "torso"


def _chain_of(role: str) -> str:
    """The LENGTH_CHAINS name of a deformation bone (a clavicle drives its arm)."""
    for s in SIDES:
        if role in (f"clavicle_{s}", *(f"{r}_{s}" for r in _LIMB_ROLES["arm"])):
            return f"arm_{s}"
        if role in {f"{r}_{s}" for r in _LIMB_ROLES["leg"]}:
            return f"leg_{s}"
    return "torso"


def _deformation_weights(template: Template, rig: Rig, seg: Segmentation, bones: list[int],
                         regions: list[str], rep: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                         np.ndarray]:
    """The skin weights gathered onto the deformation bones: (V, B) dense, and the top four
    per vertex as (V, 4) bone ids and weights.

    A weight on a bone of a region that does not adjoin the vertex's own (a leg's weight on an
    arm vertex, the other leg's on a leg; §3.2.1's skinning defects) is dropped, since it would
    drag the vertex along with a far limb's deformation; then the weights are smoothed over
    the mesh (`_smooth_weights`). Welded copies take their group's first vertex's weights.
    """
    v = template.num_vertices
    nb = len(bones)
    owner = chain_owners(rig, bones)
    idx = owner[template.joints.astype(np.int64)]                                 # (V, 4)
    flat = np.arange(v)[:, None] * nb + idx
    dense = np.bincount(flat.ravel(), weights=template.weights.astype(np.float64).ravel(),
                        minlength=v * nb).reshape(v, nb)
    bone_reg = np.array([REGION_ID[r] for r in regions])
    own = seg.regions.astype(np.int64)[:, None]
    torso = REGION_ID["torso"]
    ok = (bone_reg[None] == own) | (bone_reg[None] == torso) | (own == torso)
    dense = np.where(ok, dense, 0.0)
    total = dense.sum(axis=1, keepdims=True)
    # A vertex left with no weight follows its own segment's chain joint.
    lost = total[:, 0] <= 0.0
    if lost.any():
        col = {k: i for i, k in enumerate(bones)}
        fallback = np.array([col.get(int(j), owner[int(j)]) for j in seg.joint[lost]])
        dense[np.nonzero(lost)[0], fallback] = 1.0
        total = dense.sum(axis=1, keepdims=True)
    dense = _smooth_weights(template, (dense / total)[rep], rep)
    top = np.argsort(-dense, axis=1, kind="stable")[:, :4]
    w = np.take_along_axis(dense, top, axis=1)
    w /= w.sum(axis=1, keepdims=True)
    return dense, top.astype(np.int64), w


def _smooth_weights(template: Template, dense: np.ndarray, rep: np.ndarray) -> np.ndarray:
    """(V, B) weights diffused over the welded mesh so that they change over about
    SMOOTH_WIDTH whatever the template's painting (a skin may switch from torso to arm within
    one edge, which would put a step in the deformation).

    Each step moves every welded vertex SMOOTH_RATE of the way to its neighbours' mean; on a
    mesh of mean edge e that spreads a weight with a variance of about SMOOTH_RATE e^2 / 2 per
    axis and step, so 2 SMOOTH_WIDTH^2 / (SMOOTH_RATE e^2) steps spread it by SMOOTH_WIDTH.
    Rows still sum to 1 (the operator is an average).
    """
    p = template.positions.astype(np.float64)
    tri = rep[template.triangles.astype(np.int64)]
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    e = np.unique(np.sort(e[e[:, 0] != e[:, 1]], axis=1), axis=0)
    if not e.size:
        return dense
    edge = float(np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1).mean())
    steps = int(np.ceil(2.0 * SMOOTH_WIDTH ** 2 / (SMOOTH_RATE * edge ** 2)))
    # Neighbour lists as one sorted array: vertex src[i] has neighbour dst[i] ...
    src = np.concatenate([e[:, 0], e[:, 1]])
    dst = np.concatenate([e[:, 1], e[:, 0]])
    order = np.argsort(src, kind="stable")
    src, dst = src[order], dst[order]
    first = np.nonzero(np.diff(src, prepend=-1))[0]
    owners, deg = src[first], np.diff(np.append(first, src.size))
    # ... as a table of every vertex's neighbours, padded to the largest valence with a row of
    # zeros (row v), so that each step sums one gather per neighbour slot and updates all rows
    # in place: gathering every edge's row at once and summing them with reduceat cost 4x as
    # much (7 s of the male mannequin's analysis). Vertices without neighbours (welded copies)
    # keep their rows.
    v = dense.shape[0]
    nbr = np.full((v, int(deg.max())), v)
    nbr[src, np.arange(src.size) - np.repeat(first, deg)] = dst
    keep = np.ones((v, 1))
    rate = np.zeros((v, 1))
    keep[owners] = 1.0 - SMOOTH_RATE
    rate[owners, 0] = SMOOTH_RATE / deg
    w = np.zeros((v + 1, dense.shape[1]))
    w[:v] = dense
    rows = w[:v]
    for _ in range(steps):
        total = w[nbr[:, 0]]
        for j in range(1, nbr.shape[1]):
            total += w[nbr[:, j]]
        total *= rate
        rows *= keep
        rows += total
    return w[rep]


def _weight_gradients(positions: np.ndarray, triangles: np.ndarray, rep: np.ndarray,
                      dense: np.ndarray, top: np.ndarray) -> np.ndarray:
    """(V, 4, 3) surface gradients of the top-four deformation weights.

    The weights are piecewise linear over the welded triangles; each triangle's gradient is
    sum_k f_k (n x e_k) / (2 A) (e_k the edge opposite corner k, counter-clockwise), and a
    vertex takes the area-weighted mean over the triangles round its welded group.
    """
    tri = rep[np.asarray(triangles, dtype=np.int64)]
    a, b, c = (positions[tri[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)                                             # 2A n
    area2 = np.linalg.norm(cross, axis=1)
    keep = area2 > 0.0
    tri, a, b, c, cross, area2 = tri[keep], a[keep], b[keep], c[keep], cross[keep], area2[keep]
    n = cross / area2[:, None]
    # n x e_k / (2A) for the edge opposite each corner: (T, 3 corners, 3)
    opp = np.stack([c - b, a - c, b - a], axis=1)
    basis = np.cross(n[:, None, :], opp) / area2[:, None, None]
    f = dense[tri]                                                           # (T, 3, B)
    half = 0.5 * area2
    grad = np.matmul(np.swapaxes(f, 1, 2), basis * half[:, None, None])  # (T, B, 3) x area
    v, nb = dense.shape
    # Summed round each vertex by bincount over (vertex, entry) pairs (np.add.at: 2x slower).
    flat = grad.reshape(grad.shape[0], -1).ravel()
    cols = nb * 3
    acc = np.zeros(v * cols)
    weight = np.zeros(v)
    for k in range(3):
        acc += np.bincount((tri[:, k, None] * cols + np.arange(cols)).ravel(), weights=flat,
                           minlength=v * cols)
        weight += np.bincount(tri[:, k], weights=half, minlength=v)
    acc = acc.reshape(v, nb, 3)[rep] / np.maximum(weight[rep], 1e-30)[:, None, None]
    return np.take_along_axis(acc, top[:, :, None], axis=1)


def _proxy_points(m: Measurer, positions: np.ndarray) -> np.ndarray:
    """(P, 3) the measurer's proxy points on positions (V, 3), as `crowd.analysis.measure` defines
    them."""
    x = positions[m.vertices]
    return x[m.edge_ij[:, 0]] + m.edge_r[:, None] * (x[m.edge_ij[:, 1]] - x[m.edge_ij[:, 0]])


def _knots(values: list[tuple[str, float]], gap: float, name: str) -> np.ndarray:
    """Knot positions in order, each at least `gap` past the previous (a landmark that falls
    on its neighbour is nudged); BodyError naming the knots when they are out of order."""
    out = [v for _, v in values]
    for i in range(1, len(out)):
        if out[i] <= out[i - 1] - gap:
            raise BodyError(f"{name}: {values[i][0]} ({out[i]:.3f}) lies before "
                            f"{values[i - 1][0]} ({out[i - 1]:.3f}); the profile cannot be "
                            "placed")
        out[i] = max(out[i], out[i - 1] + gap)
    return np.array(out, dtype=np.float64)


def build_model(template: Template, rig: Rig | None = None,
                segmentation: Segmentation | None = None,
                measurer: Measurer | None = None) -> BodyModel:
    """Analyse `template` once for `deform` and `crowd.sizing.fit.fit`.

    rig, segmentation, measurer : found with `find_rig`, `segment` and
        `crowd.analysis.landmarks.analyse` when None.
    Raises RigError / LandmarkError from those, and BodyError when the landmarks are not in
    the order the profiles need (a hip slice above the waist, say).
    """
    rig = rig if rig is not None else find_rig(template)
    seg = segmentation if segmentation is not None else segment(template, rig)
    m = measurer if measurer is not None else analyse(template, rig, seg)
    name = template.name
    p = template.positions.astype(np.float64)
    rep = weld_map(p)
    notes: list[str] = []

    # Deformation bones and their constants.
    spine = [f"spine_{i + 1}" for i in range(len(rig.spine))]
    roles = ["pelvis", *spine, "neck", "head"]
    for s in SIDES:
        roles += [r for r in (f"clavicle_{s}",) if r in rig.roles]
        roles += [f"{r}_{s}" for r in _LIMB_ROLES["arm"]]
        roles += [f"{r}_{s}" for r in _LIMB_ROLES["leg"]]
    bones = [rig.roles[r] for r in roles]
    nb = len(bones)
    pos = rig.positions[bones].astype(np.float64)
    axis = np.stack([rig.lcs[j][0, :3] for j in bones])
    length = np.zeros(nb)
    for i, j in enumerate(bones):
        if rig.child[j] >= 0:
            length[i] = float(np.linalg.norm(rig.positions[rig.child[j]] - rig.positions[j]))
    aliases = {"spine": spine[:-1], "upper_spine": spine[-1:]}
    bone_param = np.full(nb, -1, dtype=np.int64)
    for prm, rs in LENGTH_ROLES.items():
        rs = [x for r in rs for x in aliases.get(r, [r]) if x in roles]
        if not rs:
            notes.append(f"{name}: the rig has no bone for {prm}, so {PARAM_KEY[prm]} cannot "
                         "be set independently")
        for r in rs:
            i = roles.index(r)
            if length[i] > 0:
                bone_param[i] = PARAM_ID[prm]
    ramp = np.minimum(RAMP_MAX, RAMP_FRACTION * length)
    bone_chain = np.array([LENGTH_CHAINS.index(_chain_of(r)) for r in roles], dtype=np.int64)
    # `roles` lists each chain root first (pelvis, clavicle or upper arm, thigh).
    chain_root = np.array([int(np.nonzero(bone_chain == ci)[0][0])
                           for ci in range(len(LENGTH_CHAINS))], dtype=np.int64)
    chain_blend = np.where(np.arange(len(LENGTH_CHAINS)) > 0,
                           ROOT_BLEND * length[chain_root], 0.0)

    # Limb girth profiles: chain coordinates, knots placed on the right side's slices.
    pts = _proxy_points(m, p)

    def centroid(key: str) -> np.ndarray:
        return pts[m.home_points(key)].mean(axis=0)

    bone_limb = np.full(nb, -1, dtype=np.int64)
    bone_rframe = np.arange(nb, dtype=np.int64)
    bone_t0 = np.zeros(nb)
    bone_tl = np.ones(nb)
    for ci, chain in enumerate(LIMB_CHAINS):
        limb, s = chain.split("_")
        rs = [f"{r}_{s}" for r in _LIMB_ROLES[limb]]
        for k, r in enumerate(rs):
            i = roles.index(r)
            if r.startswith("foot"):
                # The foot's own axis points to the toes; its skin round the ankle follows the
                # calf's profile (1 from the ankle joint on), in the calf's frame.
                bone_rframe[i] = roles.index(rs[k - 1])
                bone_limb[i], bone_t0[i], bone_tl[i] = ci, float(k - 1), length[bone_rframe[i]]
                continue
            bone_limb[i], bone_t0[i] = ci, float(k)
            bone_tl[i] = length[i] if length[i] > 0 else length[roles.index(rs[k - 1])]

    def chain_t(limb: str, point: np.ndarray) -> float:
        a, b = (roles.index(f"{r}_r") for r in _LIMB_ROLES[limb][:2])
        ta = float((point - pos[a]) @ axis[a]) / length[a]
        return ta if ta <= 1.0 else 1.0 + float((point - pos[b]) @ axis[b]) / length[b]

    # Each landmark's knot, or the two ends of its plateau (LIMB_PLATEAU), in chain order.
    specs = {}
    for limb, spec in (("leg", LEG_KNOTS), ("arm", ARM_KNOTS)):
        specs[limb] = [(knot, q, side) for knot, q in spec
                       for side in ((-1.0, 1.0) if knot in LIMB_PLATEAU else (0.0,))]
    width = max(len(v) for v in specs.values())
    limb_knots = np.zeros((len(LIMB_CHAINS), width))
    limb_params = np.full((len(LIMB_CHAINS), width), -1, dtype=np.int64)
    limb_count = np.zeros(len(LIMB_CHAINS), dtype=np.int64)
    for ci, chain in enumerate(LIMB_CHAINS):
        limb = chain.split("_")[0]
        spec = specs[limb]
        at = []
        for knot, _, side in spec:
            if knot in ("hip", "shoulder", "ankle"):
                at.append((knot, 0.0 if knot != "ankle" else 2.0))
                continue
            t = chain_t(limb, centroid(knot)) + side * LIMB_PLATEAU.get(knot, 0.0)
            # A plateau stops short of the joint beyond it, where the profile returns to 1.
            at.append((knot, min(t, np.ceil(t) - MIN_KNOT_GAP) if side > 0 else t))
        kn = _knots(at, MIN_KNOT_GAP, f"{name}: {chain} girth profile")
        n_k = len(spec)
        limb_knots[ci, :n_k] = kn
        limb_knots[ci, n_k:] = kn[-1] + 1.0 + np.arange(width - n_k)
        limb_params[ci, :n_k] = [PARAM_ID[q] if q else -1 for _, q, _ in spec]
        limb_count[ci] = n_k

    # The trunk frame and its knots.
    o = rig.positions[rig.roles["pelvis"]].astype(np.float64)
    up, left, front = rig.up, rig.left, rig.front
    neck = rig.positions[rig.roles["neck"]] - o
    hn = float(neck @ up)
    slope = np.array([float(neck @ left) / hn, float(neck @ front) / hn])

    def hz(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        h = (points - o) @ up
        return h, (points - o) @ front - slope[1] * h

    def level(key: str) -> float:
        return float(hz(pts[m.home_points(key)])[0].mean())

    ch, cz = hz(pts[m.home_points("front_lower_torso")])
    low = int(np.argmin(ch))
    h_crotch, z_c = float(ch[low]), float(cz[low])
    shoulders = np.mean([rig.positions[rig.roles[f"upper_arm_{s}"]] for s in SIDES], axis=0)
    tk = [("thigh", level("thigh_girth")), ("hip", level("hip_girth")),
          ("waist", level("waist_girth")), ("chest", level("chest_girth")),
          ("shoulder", float((shoulders - o) @ up))]
    trunk_knots = _knots(tk, MIN_KNOT_GAP * 0.1 * (tk[-1][1] - tk[0][1]),
                         f"{name}: trunk profile")
    h_back = mid_scye_height(rig) - float(o @ up)
    if not h_back > trunk_knots[3]:
        raise BodyError(f"{name}: the mid-scye level ({h_back:.3f} m above the pelvis joint) "
                        f"is not above the chest girth's ({trunk_knots[3]:.3f})")
    h_hip, h_waist = trunk_knots[1], trunk_knots[2]
    if not tk[0][1] < h_crotch < h_hip:
        raise BodyError(f"{name}: the crotch point ({h_crotch:.3f} m above the pelvis joint) "
                        f"is not between the thigh girth ({tk[0][1]:.3f}) and hip girth "
                        f"({h_hip:.3f}) levels")
    h_low = h_crotch - (h_hip - h_crotch)
    e_f, e_b = float(cz.max() - z_c), float(z_c - cz.min())
    if min(e_f, e_b) <= 0.0:
        raise BodyError(f"{name}: the crotch curve's lowest point is at one of its ends; the "
                        "front and back of the lower torso cannot be told apart")
    hip_half = 0.5 * abs(float((rig.positions[rig.roles["thigh_l"]]
                                - rig.positions[rig.roles["thigh_r"]]) @ left))
    trunk = Trunk(origin=o, up=up, left=left, front=front, slope=slope, knots=trunk_knots,
                  lower=np.array([h_low, h_hip, h_waist, trunk_knots[3]]),
                  crotch=np.array([h_low, h_crotch, h_hip]), z_c=z_c,
                  extent=np.array([e_f, e_b]), sigma_w=SIGMA_FRACTION * min(e_f, e_b),
                  core=np.array([CROTCH_CORE * hip_half, hip_half]),
                  girdle=np.array([trunk_knots[3], h_back]))
    alpha_params = np.array([PARAM_ID[a] if a else -1 for _, a, _ in TRUNK_KNOTS])
    beta_params = np.array([PARAM_ID[b] if b else -1 for _, _, b in TRUNK_KNOTS])
    bone_trunk = np.array([r.rsplit("_", 1)[0] in TRUNK_ROLES for r in roles])
    bone_head = np.array([r == "head" for r in roles])
    bone_girdle = np.array([r.startswith("clavicle_") for r in roles])

    regions = [_bone_region(r) for r in roles]
    dense, top, w = _deformation_weights(template, rig, seg, bones, regions, rep)
    grad = _weight_gradients(p, template.triangles, rep, dense, top)

    # Nodes: bind-pose world of every node, and which chain field moves each.
    mcount = template.num_nodes
    world = np.zeros((mcount, 4, 4))
    skin_of = {int(n): j for j, n in enumerate(template.skin_joints)}
    local = trs_matrix(template.node_translations, template.node_rotations,
                       template.node_scales)
    for i in range(mcount):
        if i in skin_of:
            world[i] = np.linalg.inv(template.inverse_bind[skin_of[i]].astype(np.float64))
        else:
            par = int(template.node_parents[i])
            world[i] = world[par] @ local[i] if par >= 0 else local[i]
    bone_of_node = {int(template.skin_joints[j]): i for i, j in enumerate(bones)}
    node_owner = np.full(mcount, -1, dtype=np.int64)
    for i in range(mcount):
        k = int(template.node_parents[i])
        while k >= 0 and k not in bone_of_node:
            k = int(template.node_parents[k])
        if k >= 0:
            node_owner[i] = bone_of_node[k]
    node_pos = world[:, :3, 3]
    node_offset = np.where(node_owner[:, None] >= 0, node_pos - pos[np.maximum(node_owner, 0)],
                           0.0)
    nx = np.einsum("mjd,jd->mj", node_pos[:, None, :] - pos[None], axis)        # (M, B)
    node_s = length_clamp(nx, length[None], ramp[None])[0]
    node_chain = bone_chain[np.maximum(node_owner, 0)]
    root = chain_root[node_chain]
    node_beta = _root_blend(nx[np.arange(mcount), root], chain_blend[node_chain])[0]
    node_gamma = _spline3((node_pos - o) @ up, trunk.girdle, np.array([0.0, 1.0]))[0]

    feet = np.array([roles.index(f"foot_{s}") for s in SIDES])
    sole = np.zeros(2)
    for k, s in enumerate(SIDES):
        on = seg.mask(f"foot_{s}")
        if not on.any():
            raise BodyError(f"{name}: the foot_{s} segment has no vertices; the feet cannot "
                            "be kept on the floor")
        sole[k] = float((p[on] @ up).min())
    hips = np.array([roles.index(f"thigh_{s}") for s in SIDES])
    # The crotch depth's unit: the hip joints' height above the crotch, or on a rig whose hip
    # joints sit about or below it (CesiumMan's lie 13 mm under), a tenth of the rise from
    # the crotch to the waist.
    depth = max(float(np.mean([(rig.positions[rig.roles[f"thigh_{s}"]] - o) @ up
                               for s in SIDES]) - h_crotch), 0.1 * (h_waist - h_crotch))
    return BodyModel(template=template, rig=rig, segmentation=seg, measurer=m,
                     bone_joint=np.array(bones, dtype=np.int64), bone_role=tuple(roles),
                     bone_pos=pos, bone_axis=axis, bone_len=length, bone_ramp=ramp,
                     bone_param=bone_param, bone_chain=bone_chain, chain_root=chain_root,
                     chain_blend=chain_blend,
                     bone_limb=bone_limb, bone_rframe=bone_rframe, bone_t0=bone_t0,
                     bone_tl=bone_tl,
                     bone_trunk=bone_trunk, bone_head=bone_head, bone_girdle=bone_girdle,
                     vertex_bone=top,
                     vertex_weight=w, vertex_grad=grad, limb_knots=limb_knots,
                     limb_params=limb_params, limb_count=limb_count, trunk=trunk,
                     alpha_params=alpha_params, beta_params=beta_params, node_owner=node_owner,
                     node_s=node_s, node_beta=node_beta, node_gamma=node_gamma,
                     node_offset=node_offset,
                     node_world=world, feet=feet,
                     sole=sole, floor=float(sole.min()), hips=hips, crotch_depth=depth,
                     notes=tuple(notes))


# --- body coefficients ----------------------------------------------------------------------

def check_params(model: BodyModel, params: np.ndarray) -> np.ndarray:
    """params : (N, P) or (P,) multipliers -> (N, P) float64; BodyError naming the parameters
    for a wrong shape, a non-finite value or one outside MULTIPLIER_RANGE."""
    a = np.asarray(params, dtype=np.float64)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[1] != len(PARAMS):
        raise BodyError(f"{model.name}: params are {a.shape}, expected (N, {len(PARAMS)}) in "
                        f"PARAMS order ({', '.join(PARAMS)})")
    lo, hi = MULTIPLIER_RANGE
    bad = ~np.isfinite(a) | (a < lo) | (a > hi)
    if bad.any():
        names = sorted({PARAMS[j] for j in np.nonzero(bad)[1]})
        raise BodyError(f"{model.name}: multipliers must be finite and within [{lo}, {hi}]; "
                        f"bad: {', '.join(names)}")
    return a


def _values(params: np.ndarray, index: np.ndarray) -> np.ndarray:
    """params (N, P), index (...) PARAMS ids or -1 -> (N, ...) multipliers (1 where -1)."""
    return np.where(index >= 0, params[:, np.maximum(index, 0)], 1.0)


def crotch_shift(model: BodyModel, belly: np.ndarray, buttock: np.ndarray) -> np.ndarray:
    """c (N,) metres: how far the buttocks' underside reaches back (behind the crotch point)
    for belly and buttock depths (N,).

    A longer back crotch curve and a shorter front one both call for the crotch point to sit
    further forward of the buttocks, so the seat behind it stretches back by SHIFT_GAIN e_f
    (Bk - Fb), softly capped (tanh) at SHIFT_MAX e_f; the other way (c < 0) it shrinks, capped
    at SHIFT_MAX e_b min(1, Fb, Bk), so the seat never folds.
    """
    e_f, e_b = model.trunk.extent
    x = SHIFT_GAIN * (buttock - belly) * e_f
    e = np.where(x >= 0.0, e_f, e_b * np.minimum(1.0, np.minimum(belly, buttock)))
    return e * SHIFT_MAX * np.tanh(x / (SHIFT_MAX * e))


def _stretch(model: BodyModel, params: np.ndarray) -> np.ndarray:
    """(N, B) stretch coefficients k_j = (F_j - 1) l_j / (l_j - 2 h_j); 0 for bones without a
    length parameter."""
    lf = _values(params, model.bone_param)
    denom = np.where(model.bone_len > 0, model.bone_len - 2.0 * model.bone_ramp, 1.0)
    return np.where(model.bone_param >= 0, (lf - 1.0) * model.bone_len / denom, 0.0)


def _head_scale(params: np.ndarray) -> np.ndarray:
    """(N,) eta: the head's scale about its joint, HEAD_SHARE of the neck's multiplier."""
    return 1.0 + HEAD_SHARE * (params[:, PARAM_ID["neck_length"]] - 1.0)


def joint_displacements(model: BodyModel, params: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Node displacements (N, M, 3) in bind space, floor shift included, and the floor shift
    sigma (N,) along up.

    Down the hierarchy (parents first) node m moves with the length field L_c of its owner's
    chain c (the owner being the nearest deformation bone above it), evaluated at the node
    (+ (eta - 1)(q_m - q_head) below the head): exactly what a vertex of that chain at the
    node's place gets, so joints and the surface round them move alike, and a chain child moves
    by its bone's stretch (F - 1) l e, the paper's "shift the children by the same amount". A
    limb's root joint gets the torso's field there, which is its r_c. Then every node shifts by
    sigma along up so the lower of the two soles returns to the template's floor: the pelvis
    moves, the feet stay.
    """
    params = check_params(model, params)
    n = params.shape[0]
    k = _stretch(model, params)
    eta = _head_scale(params)
    mcount = model.template.num_nodes
    bone_node = model.template.skin_joints[model.bone_joint]
    root_node = bone_node[model.chain_root]
    # Each chain's stretch at each node: (N, M, R, 3).
    per_chain = np.zeros((n, mcount, len(LENGTH_CHAINS), 3))
    for ci in range(len(LENGTH_CHAINS)):
        cb = np.nonzero(model.bone_chain == ci)[0]
        per_chain[:, :, ci] = (k[:, cb] @ (model.node_s[:, cb, None] * model.bone_axis[cb])
                               .transpose(1, 0, 2).reshape(cb.size, -1)).reshape(n, mcount, 3)
    gb = np.nonzero(model.bone_girdle)[0]
    girdle = np.einsum("nb,mb,bd->nmd", k[:, gb], model.node_s[:, gb], model.bone_axis[gb])
    up = model.trunk.up
    # The legs' roots climb the trunk by the crotch depth's change (the floor shift then
    # lowers the trunk onto them): the hip joints sit higher above the crotch.
    climb = ((params[:, PARAM_ID["crotch_depth"]] - 1.0) * CROTCH_CLIMB
             * model.crotch_depth)[:, None] * up
    legs = {int(root_node[LENGTH_CHAINS.index(f"leg_{s}")]) for s in SIDES}
    dq = np.zeros((n, mcount, 3))
    for i in range(mcount):
        b = int(model.node_owner[i])
        if b < 0:
            continue  # above the pelvis (an armature root): only the floor shift moves it
        c = int(model.bone_chain[b])
        dq[:, i] = per_chain[:, i, c]
        if i in legs:
            dq[:, i] += climb
        if c == 0:
            dq[:, i] += model.node_gamma[i] * girdle[:, i]
        else:
            beta = model.node_beta[i]
            dq[:, i] += (1.0 - beta) * per_chain[:, i, 0] + beta * dq[:, root_node[c]]
        if model.bone_head[b]:
            dq[:, i] += (eta - 1.0)[:, None] * model.node_offset[i]
    low = model.sole[None] + dq[:, bone_node[model.feet]] @ up                # (N, 2)
    sigma = model.floor - low.min(axis=1)
    return dq + sigma[:, None, None] * up, sigma


def coefficients(model: BodyModel, params: np.ndarray) -> np.ndarray:
    """Body parameters (N, P) -> coefficient rows (N, C) float64 in `Layout` order: the
    per-body data the per-vertex formula reads (on the GPU, one storage-buffer row per
    instance)."""
    params = check_params(model, params)
    lay = model.layout
    out = np.zeros((params.shape[0], lay.size))
    c = _split(lay, out)
    dq, sigma = joint_displacements(model, params)
    root_node = model.template.skin_joints[model.bone_joint[model.chain_root]]
    c.root[:] = dq[:, root_node] - sigma[:, None, None] * model.trunk.up
    c.k[:] = _stretch(model, params)
    c.radial[:] = _values(params, model.limb_params) - 1.0
    c.head[:] = _head_scale(params) - 1.0
    c.alpha[:] = _values(params, model.alpha_params) - 1.0
    c.beta[:] = _values(params, model.beta_params) - 1.0
    belly = params[:, PARAM_ID["belly_depth"]]
    buttock = params[:, PARAM_ID["buttock_depth"]]
    c.lower[:] = np.stack([belly - 1.0, buttock - 1.0, crotch_shift(model, belly, buttock)],
                          axis=1)
    c.cross[:] = c.lower[:, :, None] * c.beta[:, None, :]
    c.floor[:] = sigma
    return out


def joint_basis(model: BodyModel) -> np.ndarray:
    """(C, J, 3) float64: the bind-pose displacement of every skin joint per unit coefficient,
    so that a body's adapted skeleton has its joints at rig.positions + coef @ basis, in closed
    form (`joint_displacements`' formula, which is linear in a coefficient row's stretch,
    root, head and floor blocks). Cached on the model."""
    if "joint_basis" in model.cache:
        return model.cache["joint_basis"]
    lay = model.layout
    tpl = model.template
    basis = np.zeros((lay.size, tpl.num_nodes, 3))
    k0 = lay.k.start
    torso = np.nonzero(model.bone_chain == 0)[0]
    girdle = np.nonzero(model.bone_girdle)[0]
    roots = {int(n): c for c, n in enumerate(tpl.skin_joints[model.bone_joint[model.chain_root]])}
    for i in range(tpl.num_nodes):
        b = int(model.node_owner[i])
        if i in roots and roots[i] > 0:
            # A limb's root joint moves by its root coefficient (its displacement before the
            # floor shift, the crotch depth's climb included).
            basis[lay.root.start + 3 * roots[i] + np.arange(3), i, np.arange(3)] = 1.0
            continue
        if b < 0:
            continue  # above the pelvis: only the floor shift moves it
        c = int(model.bone_chain[b])
        for j in np.nonzero(model.bone_chain == c)[0]:
            basis[k0 + j, i] += model.node_s[i, j] * model.bone_axis[j]
        if c == 0:
            for j in girdle:
                basis[k0 + j, i] += model.node_gamma[i] * model.node_s[i, j] * model.bone_axis[j]
        else:
            beta = model.node_beta[i]
            for j in torso:
                basis[k0 + j, i] += (1.0 - beta) * model.node_s[i, j] * model.bone_axis[j]
            basis[lay.root.start + 3 * c + np.arange(3), i, np.arange(3)] += beta
        if model.bone_head[b]:
            basis[lay.head, i] += model.node_offset[i]
    basis[lay.floor] += model.trunk.up
    model.cache["joint_basis"] = basis[:, tpl.skin_joints]
    return model.cache["joint_basis"]


# --- the per-vertex formula -----------------------------------------------------------------

@dataclass
class VertexTerms:
    """Body-independent per-vertex quantities of n vertices (float64 unless noted): what
    `_evaluate` combines with a body's coefficient row, and what the GPU's deform-and-skin
    pass gets as DeformVertex records (`crowd.gpu.passes.pack_deform_vertices`)."""

    weight: np.ndarray   # (n, 4) w_i
    grad: np.ndarray     # (n, 4, 3) g_i
    d: np.ndarray        # (n, 4, 3) p - q_bi
    axis: np.ndarray     # (n, 4, 3) axis of bone i's profile frame (its own; a foot's calf)
    rho: np.ndarray      # (n, 4, 3) radial offset from that axis
    limb: np.ndarray     # (n, 4) int64 LIMB_CHAINS index, -1 for none
    lo: np.ndarray       # (n, 4) int64 profile interval
    sb: np.ndarray       # (n, 4) weight of knot lo + 1
    dsb: np.ndarray      # (n, 4) d sb / dx (per metre along the bone)
    head: np.ndarray     # (n, 4) bool
    s: np.ndarray        # (n, B) s_j(x_j) of every bone
    ds: np.ndarray       # (n, B) s_j'(x_j)
    wc: np.ndarray       # (n, R) chain weights W_c
    beta: np.ndarray     # (n, R) beta_c (1 for the torso) and its gradient (n, R, 3)
    dbeta: np.ndarray
    gam: np.ndarray      # (n,) gamma(h) and d gamma / dh
    dgam: np.ndarray
    gc: np.ndarray       # (n, R, 3) G_c
    wt: np.ndarray       # (n,) W_T
    gt: np.ndarray       # (n, 3) G_T
    h: np.ndarray        # (n,) trunk coordinates
    u: np.ndarray
    z: np.ndarray
    tlo: np.ndarray      # (n,) int64 trunk profile interval, ts (n,), dts (n,) per metre
    ts: np.ndarray
    dts: np.ndarray
    pi: np.ndarray       # (n,) lower-torso profile, d/dh and d/du
    dpi: np.ndarray
    dpi_u: np.ndarray
    t: np.ndarray        # (n,) z - z_c
    sig: np.ndarray      # (n,) sigma(t) and its integral Sigma(t)
    big_sig: np.ndarray
    psi: np.ndarray      # (n,) crotch-shift weight and its partials in h, u, z
    psi_h: np.ndarray
    psi_u: np.ndarray
    psi_z: np.ndarray


def _blend(t: np.ndarray, w: float) -> tuple[np.ndarray, np.ndarray]:
    """sigma(t) = S((t + w) / (2w)), 0 behind -w and 1 past w, and its integral from 0,
    Sigma(t) = 2w (u^3 - u^4 / 2 - 3/32) with u = (t + w) / (2w) inside, -3w/16 behind,
    t - 3w/16 past."""
    u = np.clip((t + w) / (2.0 * w), 0.0, 1.0)
    sig = u * u * (3.0 - 2.0 * u)
    inner = 2.0 * w * (u ** 3 - 0.5 * u ** 4 - 3.0 / 32.0)
    big = np.where(t <= -w, -3.0 * w / 16.0, np.where(t >= w, t - 3.0 * w / 16.0, inner))
    return sig, big


def _spline3(x: np.ndarray, knots: np.ndarray, values: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """A fixed profile through (knots, values) at x: value and derivative."""
    lo, s, ds = profile_basis(x, knots)
    return (values[lo] * (1.0 - s) + values[lo + 1] * s,
            (values[lo + 1] - values[lo]) * ds)


def vertex_terms(model: BodyModel, vertices: np.ndarray) -> VertexTerms:
    """The body-independent part of the formula for `vertices` (n,) int64."""
    p = model.template.positions.astype(np.float64)[vertices]
    bone = model.vertex_bone[vertices]
    w = model.vertex_weight[vertices]
    g = model.vertex_grad[vertices]
    d = p[:, None, :] - model.bone_pos[bone]
    frame = model.bone_rframe[bone]                    # the bone whose axis the profile uses
    e = model.bone_axis[frame]
    dr = p[:, None, :] - model.bone_pos[frame]
    x = np.einsum("nid,nid->ni", dr, e)
    rho = dr - x[..., None] * e
    limb = model.bone_limb[bone]
    t = model.bone_t0[bone] + x / model.bone_tl[bone]
    lo = np.zeros(bone.shape, dtype=np.int64)
    sb = np.zeros(bone.shape)
    dsb = np.zeros(bone.shape)
    for ci in range(len(LIMB_CHAINS)):
        on = limb == ci
        if on.any():
            knots = model.limb_knots[ci, :model.limb_count[ci]]
            lo[on], sb[on], dt = profile_basis(t[on], knots)
            dsb[on] = dt / model.bone_tl[bone[on]]
    xa = np.einsum("nbd,bd->nb", p[:, None, :] - model.bone_pos[None], model.bone_axis)
    s, ds = length_clamp(xa, model.bone_len[None], model.bone_ramp[None])
    chain = model.bone_chain[bone]                                             # (n, 4)
    onehot = chain[..., None] == np.arange(len(LENGTH_CHAINS))                 # (n, 4, R)
    wc = np.einsum("ni,nic->nc", w, onehot)
    gc = np.einsum("nid,nic->ncd", g, onehot)
    # beta = (geometric ramp along the root bone) x (share of the limb weight past its girdle)
    proper = onehot & ~model.bone_girdle[bone][..., None]
    wp = np.einsum("ni,nic->nc", w, proper)
    gp = np.einsum("nid,nic->ncd", g, proper)
    live = wc > 1e-9
    share = np.where(live, wp / np.where(live, wc, 1.0), 1.0)
    dshare = np.where(live[..., None], (gp - share[..., None] * gc)
                      / np.where(live, wc, 1.0)[..., None], 0.0)
    geo, dgeo = _root_blend(xa[:, model.chain_root], model.chain_blend[None])
    beta = geo * share
    dbeta = (geo[..., None] * dshare
             + (share * dgeo)[..., None] * model.bone_axis[model.chain_root][None])
    trunk = model.bone_trunk[bone]
    wt = np.where(trunk, w, 0.0).sum(axis=1)
    gt = np.where(trunk[..., None], g, 0.0).sum(axis=1)
    # An arm's skin round the armpit takes the trunk field too, fading out down the upper arm
    # (`docs/sizing.md`).
    for ci, chain in enumerate(LENGTH_CHAINS):
        if chain.startswith("arm_"):
            b = model.bone_role.index("upper_arm" + chain[3:])
            fade, dfade = _smooth(xa[:, b] / (ARMPIT_BLEND * model.bone_len[b]))
            wt = wt + (1.0 - fade) * wp[:, ci]
            gt = gt + ((1.0 - fade)[:, None] * gp[:, ci]
                       - (wp[:, ci] * dfade / (ARMPIT_BLEND * model.bone_len[b]))[:, None]
                       * model.bone_axis[b])
    tr = model.trunk
    rel = p - tr.origin
    h = rel @ tr.up
    u = rel @ tr.left - tr.slope[0] * h
    z = rel @ tr.front - tr.slope[1] * h
    tlo, ts, dts = profile_basis(h, tr.knots)
    gam, dgam = _spline3(h, tr.girdle, np.array([0.0, 1.0]))
    # The belly and buttocks span the crotch curves (crotch to waist) and fade out by the
    # chest and below the crotch; the crotch shift acts behind the crotch point, round its
    # level.
    pi, dpi = _spline3(h, tr.lower, np.array([0.0, 1.0, 1.0, 0.0]))
    ph, dph = _spline3(h, tr.crotch, np.array([0.0, 1.0, 0.0]))
    tz = z - tr.z_c
    sig, big_sig = _blend(tz, tr.sigma_w)
    u0, u1 = tr.core
    su, dsu = _smooth((np.abs(u) - u0) / (u1 - u0))
    pu, dpu = 1.0 - su, -dsu / (u1 - u0) * np.sign(u)
    # The seat between the legs scales with the belly and buttocks (q fades out below the
    # crotch over h_low's distance: over the 30 mm down to the thigh girth, the inner thighs
    # shear so much that their faces turn over for a flat belly).
    q, dq = _spline3(h, np.array([tr.crotch[0], tr.crotch[1], tr.knots[1], tr.knots[2]]),
                     np.array([0.0, 1.0, 1.0, 0.0]))
    dpi_u = (1.0 - pi) * q * dpu
    dpi = dpi * (1.0 - q * pu) + (1.0 - pi) * dq * pu
    pi = pi + (1.0 - pi) * q * pu
    e_b = tr.extent[1]
    sz, dsz = _smooth(-tz / e_b)
    pz, dpz = -sz, dsz / e_b
    return VertexTerms(weight=w, grad=g, d=d, axis=e, rho=rho, limb=limb, lo=lo, sb=sb, dsb=dsb,
                  head=model.bone_head[bone], s=s, ds=ds, wc=wc, beta=beta, dbeta=dbeta,
                  gam=gam, dgam=dgam,
                  gc=gc, wt=wt, gt=gt, h=h,
                  u=u, z=z, tlo=tlo, ts=ts, dts=dts, pi=pi, dpi=dpi, dpi_u=dpi_u, t=tz, sig=sig,
                  big_sig=big_sig, psi=ph * pu * pz, psi_h=dph * pu * pz, psi_u=ph * dpu * pz,
                  psi_z=ph * pu * dpz)


def _outer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., :, None] * b[..., None, :]


def _evaluate(model: BodyModel, c: _Coef, tm: VertexTerms, jacobian: bool
              ) -> tuple[np.ndarray, np.ndarray | None]:
    """Displacements (N, n, 3) and, with jacobian, J - I (N, n, 3, 3) of the module
    docstring's formula, for coefficient blocks c (N bodies) and terms tm (n vertices)."""
    n_b, n_v = c.k.shape[0], tm.h.shape[0]
    jac = np.zeros((n_b, n_v, 3, 3)) if jacobian else None
    eye = np.eye(3)
    # Length: sum_c W_c L_c; the torso's field first, the limbs' hang from it.
    disp = np.zeros((n_b, n_v, 3))
    torso = torso_j = None
    for ci in range(len(LENGTH_CHAINS)):
        cb = np.nonzero(model.bone_chain == ci)[0]
        own = np.einsum("nb,Nb,bd->Nnd", tm.s[:, cb], c.k[:, cb], model.bone_axis[cb])
        own_j = (np.einsum("nb,Nb,bde->Nnde", tm.ds[:, cb], c.k[:, cb],
                           _outer(model.bone_axis[cb], model.bone_axis[cb]))
                 if jacobian else None)
        if ci == 0:
            # r_torso = 0 (the pelvis is the origin); the limbs hang from this core field,
            # the torso's own skin also widens with the clavicles (gamma).
            torso, torso_j = own, own_j
            gb = np.nonzero(model.bone_girdle)[0]
            clav = np.einsum("nb,Nb,bd->Nnd", tm.s[:, gb], c.k[:, gb], model.bone_axis[gb])
            chain = own + tm.gam[:, None] * clav
            if jacobian:
                clav_j = np.einsum("nb,Nb,bde->Nnde", tm.ds[:, gb], c.k[:, gb],
                                   _outer(model.bone_axis[gb], model.bone_axis[gb]))
                chain_j = (own_j + tm.gam[:, None, None] * clav_j
                           + _outer(clav, tm.dgam[:, None] * model.trunk.up))
        else:
            b_ = tm.beta[:, ci, None]
            root = c.root[:, ci, None, :]
            chain = (1.0 - b_) * torso + b_ * root + own
            if jacobian:
                chain_j = ((1.0 - b_[..., None]) * torso_j + own_j
                           + _outer(root - torso, tm.dbeta[:, ci]))
        disp += tm.wc[:, ci, None] * chain
        if jacobian:
            jac += tm.wc[:, ci, None, None] * chain_j + _outer(chain, tm.gc[:, ci])
    # Limb girth and head, per influence.
    for i in range(4):
        e = tm.axis[:, i]
        radial = tm.limb[:, i] >= 0
        ch = np.maximum(tm.limb[:, i], 0)
        r0 = c.radial[:, ch, tm.lo[:, i]]
        r1 = c.radial[:, ch, tm.lo[:, i] + 1]
        rm1 = np.where(radial, r0 + (r1 - r0) * tm.sb[:, i], 0.0)                # r - 1
        hd = np.where(tm.head[:, i], c.head[:, None], 0.0)                       # eta - 1
        field = rm1[..., None] * tm.rho[:, i] + hd[..., None] * tm.d[:, i]
        w = tm.weight[:, i]
        disp += w[:, None] * field
        if jacobian:
            ee = _outer(e, e)
            drm = np.where(radial, (r1 - r0) * tm.dsb[:, i], 0.0)
            dfield = (rm1[..., None, None] * (eye - ee)
                      + drm[..., None, None] * _outer(tm.rho[:, i], e)
                      + hd[..., None, None] * eye)
            jac += w[:, None, None] * dfield + _outer(field, tm.grad[:, i])
    # Trunk.
    tr = model.trunk
    t0, t1, s, ds = tm.tlo, tm.tlo + 1, tm.ts, tm.dts

    def prof(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, K) knot values -> (N, n) profile and d/dh."""
        a, b = v[:, t0], v[:, t1]
        return a + (b - a) * s, (b - a) * ds

    da, da_h = prof(c.alpha)
    db, db_h = prof(c.beta)
    cf, cf_h = prof(c.cross[:, 0])
    cb_, cb_h = prof(c.cross[:, 1])
    cs, cs_h = prof(c.cross[:, 2])
    f1, b1, shift = (c.lower[:, j, None] for j in range(3))
    back, front = b1 + cb_, f1 + cf            # (Bk - 1) beta, (Fb - 1) beta
    lower = back * (tm.t - tm.big_sig) + front * tm.big_sig
    move = shift + cs                          # c beta
    du = da * tm.u
    dz = db * tm.z + tm.pi * lower + tm.psi * move
    trunk = du[..., None] * tr.left + dz[..., None] * tr.front
    disp += tm.wt[:, None] * trunk
    if jacobian:
        du_u, du_h = da, da_h * tm.u
        dz_z = db + tm.pi * (back * (1.0 - tm.sig) + front * tm.sig) + move * tm.psi_z
        dz_h = (db_h * tm.z + tm.dpi * lower
                + tm.pi * (cb_h * (tm.t - tm.big_sig) + cf_h * tm.big_sig)
                + move * tm.psi_h + tm.psi * cs_h)
        dz_u = move * tm.psi_u + tm.dpi_u * lower
        gu = tr.left - tr.slope[0] * tr.up                  # d u / d p
        gz = tr.front - tr.slope[1] * tr.up                 # d z / d p
        grad_u = du_u[..., None] * gu + du_h[..., None] * tr.up
        grad_z = dz_u[..., None] * gu + dz_h[..., None] * tr.up + dz_z[..., None] * gz
        d_trunk = (tr.left[:, None] * grad_u[..., None, :]
                   + tr.front[:, None] * grad_z[..., None, :])
        jac += tm.wt[:, None, None] * d_trunk + _outer(trunk, tm.gt)
    disp += c.floor[:, None, None] * tr.up
    return disp, jac


def displacement(model: BodyModel, coef: np.ndarray, vertices: np.ndarray | None = None,
                 jacobian: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """The formula for coefficient rows coef (N, C) on `vertices` (n,) int (all when None).

    Returns displacements (N, n, 3) float64 and, with jacobian, J - I (N, n, 3, 3) (else
    None). This is the reference; `deform` gets the same numbers as coef @ basis.
    """
    coef = np.asarray(coef, dtype=np.float64)
    lay = model.layout
    if coef.ndim != 2 or coef.shape[1] != lay.size:
        raise BodyError(f"{model.name}: coefficients are {coef.shape}, expected (N, "
                        f"{lay.size})")
    idx = (np.arange(model.template.num_vertices) if vertices is None
           else np.asarray(vertices, dtype=np.int64))
    return _evaluate(model, _split(lay, coef), vertex_terms(model, idx), jacobian)


# --- whole bodies ---------------------------------------------------------------------------

CHUNK_BODIES = 64  # bodies per step in `deform` (bounds the Jacobian temporaries)
DIRECT_BELOW = 0.25  # `deform` evaluates fewer than this x layout.size bodies directly


@dataclass
class Bodies:
    """N deformed bodies of one template, in the bind pose.

    params : (N, P) float64 the multipliers.
    positions : (N, V, 3) float64 metres; normals : (N, V, 3) float64 unit (cof(J) n).
    node_translations : (N, M, 3) float64 rest local translations of the adapted skeleton.
    inverse_bind : (N, J, 4, 4) float64 its inverse bind matrices (column vectors).
    joint_displacement : (N, M, 3) float64 node moves in bind space (floor shift included).
    joints : (N, J, 3) float64 the skin joints' bind-pose positions on the adapted skeleton
        (what `crowd.analysis.measure.Measurer.measure` takes with the positions).
    floor_shift : (N,) float64 metres along up the pelvis moved to keep the feet down.
    leg_ratio : (N,) float64 new / old hip-joint height above the floor (root-motion scale).
    """

    params: np.ndarray
    positions: np.ndarray
    normals: np.ndarray
    node_translations: np.ndarray
    inverse_bind: np.ndarray
    joint_displacement: np.ndarray
    joints: np.ndarray
    floor_shift: np.ndarray
    leg_ratio: np.ndarray


def adapt_skeleton(model: BodyModel, params: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The adapted skeletons of N bodies.

    Returns node_translations (N, M, 3), inverse_bind (N, J, 4, 4), joint displacements
    (N, M, 3), floor shift (N,) and leg ratio (N,).

    Joint j's bind matrix B_j (the inverse of inverse_bind_j) keeps its rotation and moves by
    dq_j: B'_j = T(dq_j) B_j, so inverse_bind'_j = inverse_bind_j T(-dq_j). A node's rest
    translation is its offset in its parent's frame, which rotations leave alone, so
    t'_m = t_m + A_p^-1 (dq_m - dq_p) with A_p the parent's bind-pose world linear part; a
    root's parent frame is the skin's space: t'_m = t_m + dq_m.
    """
    params = check_params(model, params)
    dq, sigma = joint_displacements(model, params)
    tpl = model.template
    trans = np.repeat(tpl.node_translations.astype(np.float64)[None], params.shape[0], axis=0)
    for i, par in enumerate(tpl.node_parents):
        if par < 0:
            trans[:, i] += dq[:, i]
        else:
            a_inv = np.linalg.inv(model.node_world[par, :3, :3])
            trans[:, i] += (dq[:, i] - dq[:, par]) @ a_inv.T
    shift = np.zeros((params.shape[0], tpl.num_joints, 4, 4))
    shift[:] = np.eye(4)
    shift[..., :3, 3] = -dq[:, tpl.skin_joints]
    ibm = tpl.inverse_bind.astype(np.float64)[None] @ shift
    up = model.trunk.up
    hip_nodes = tpl.skin_joints[model.bone_joint[model.hips]]
    before = model.node_world[hip_nodes, :3, 3] @ up - model.floor              # (2,)
    after = before[None] + dq[:, hip_nodes] @ up                                # (N, 2)
    return trans, ibm, dq, sigma, after.mean(axis=1) / before.mean()


def deform(model: BodyModel, params: np.ndarray, normals: bool = True) -> Bodies:
    """Deform the template into N bodies: the rest shapes the GPU skin pass starts from.

    params : (N, P) or (P,) multipliers in PARAMS order.
    normals : False skips the Jacobians (normals are then the template's).
    A few bodies are evaluated with the formula directly; many as coefficients @ basis
    (`BodyModel.basis`, built once per template from the same formula).
    """
    params = check_params(model, params)
    n = params.shape[0]
    tpl = model.template
    v = tpl.num_vertices
    coef = coefficients(model, params)
    if n < DIRECT_BELOW * model.layout.size:
        # Building the basis costs as much as deforming layout.size bodies directly.
        terms = vertex_terms(model, np.arange(v))
        pos = np.zeros((n, v, 3))
        nrm = np.repeat(tpl.normals.astype(np.float64)[None], n, axis=0)
        for lo in range(0, n, CHUNK_BODIES):
            disp, jac = _evaluate(model, _split(model.layout, coef[lo:lo + CHUNK_BODIES]),
                                  terms, normals)
            pos[lo:lo + disp.shape[0]] = tpl.positions.astype(np.float64) + disp
            if normals:
                nrm[lo:lo + disp.shape[0]] = _normals(jac, tpl.normals)
        return _bodies(model, params, pos, nrm)
    if normals:
        basis, basis_j = model.basis(jacobian=True)
        basis_j = basis_j.reshape(basis_j.shape[0], -1)
    else:
        basis = model.basis()
    basis = basis.reshape(basis.shape[0], -1)
    pos = np.zeros((n, v, 3))
    nrm = np.repeat(tpl.normals.astype(np.float64)[None], n, axis=0)
    base = tpl.positions.astype(np.float64)
    n0 = tpl.normals.astype(np.float64)
    for lo in range(0, n, CHUNK_BODIES):
        c = coef[lo:lo + CHUNK_BODIES]
        pos[lo:lo + c.shape[0]] = base + (c @ basis).reshape(-1, v, 3)
        if normals:
            nrm[lo:lo + c.shape[0]] = _normals((c @ basis_j).reshape(-1, v, 3, 3), n0)
    return _bodies(model, params, pos, nrm)


def _normals(jac: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """J - I (N, V, 3, 3), template normals (V, 3) -> unit cof(J) n (N, V, 3) float64.

    The cofactor is `crowd.motion.skinning.cofactor3`'s, applied column by column so that no second
    (N, V, 3, 3) array is made."""
    j = jac + np.eye(3)
    a, b, c = (j[..., :, k] for k in range(3))                 # columns of J, (N, V, 3) each
    n = normals.astype(np.float64)
    # cof(J) has the columns b x c, c x a, a x b, so cof(J) n = n_0 b x c + n_1 c x a + ...
    out = (np.cross(b, c) * n[:, 0, None] + np.cross(c, a) * n[:, 1, None]
           + np.cross(a, b) * n[:, 2, None])
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def _bodies(model: BodyModel, params: np.ndarray, pos: np.ndarray, nrm: np.ndarray) -> Bodies:
    trans, ibm, dq, sigma, ratio = adapt_skeleton(model, params)
    joints = model.rig.positions[None] + dq[:, model.template.skin_joints]
    return Bodies(params=params, positions=pos, normals=nrm, node_translations=trans,
                  inverse_bind=ibm, joint_displacement=dq, joints=joints, floor_shift=sigma,
                  leg_ratio=ratio)
