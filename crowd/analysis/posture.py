"""The posture every body is measured in: its upper arms 50 degrees under the horizontal.

A template may be bound with its arms hanging (A-pose), level (T-pose) or anywhere between, and
skin near the shoulders sits differently in each: raised arms drag the side of the chest up and
out, which a chest slice then takes in (the MakeHuman male bound in T-pose read a 9% broader
chest). So the landmarks are found, and every body measured, in one canonical posture reached
by linear blend skinning from whatever posture the body is bound in: each upper arm turned
about the body's front axis, at its shoulder joint, until its bone lies ARM_DEG under the
horizontal in the body's frontal plane. The rest of the skeleton keeps its bind pose.

The turn is found on each body from its own joints, as the measurer finds its frame (up from
the feet joints to the head joint, left across the hip and shoulder joints, front = left x up):
the angle its upper arm (shoulder joint to elbow joint) makes under the horizontal, across
the body. A point x with upper-arm weight w (its skin weights on the upper arm and the joints
below it, summed) goes to

    x' = x + w (R - I)(x - q)      R: the turn about front, q: the shoulder joint,

Rodrigues' formula over (3, ...) arrays (`turn`), so one function re-poses a template's whole
mesh (`Posture.apply`) and the proxy rows of thousands of bodies
(`crowd.analysis.measure.Measurer`). Entry points: `canonical_posture(template, rig)` -> Posture;
`body_axes`, `arm_angle`, `turn`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..template import Template
from .rig import SIDES, Rig

# Degrees under the horizontal: near the templates' own bindings (the mannequins 45, the
# MakeHuman bodies 47-49), so that a fitted body's arms stay clear of its chest, and low enough
# that the same body bound in T-pose reads its chest within 1% of its A-pose binding (the
# angles tried: benchmarks/RESULTS.md, "Any humanoid rig").
ARM_DEG = 50.0


def body_axes(j: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit up, left and front (3, ...) of bodies from their joints j[role] (3, ...): up from
    the mid-feet to the head, left across the hip and shoulder joints made normal to up."""
    up = j["head"] - 0.5 * (j["foot_l"] + j["foot_r"])
    up = up / np.sqrt((up * up).sum(axis=0))
    lat = j["thigh_l"] - j["thigh_r"] + j["upper_arm_l"] - j["upper_arm_r"]
    lat = lat - (lat * up).sum(axis=0) * up
    left = lat / np.sqrt((lat * lat).sum(axis=0))
    return up, left, np.cross(left, up, axis=0)


def arm_angle(up: np.ndarray, left: np.ndarray, shoulder: np.ndarray, elbow: np.ndarray
              ) -> np.ndarray:
    """(...) radians to turn an arm about the body's front (right-handed) to bring its upper
    arm ARM_DEG under the horizontal, across the body: raising a left arm turns it by +, a
    right one by -."""
    bone = elbow - shoulder
    across = (bone * left).sum(axis=0)
    under = np.arctan2(-(bone * up).sum(axis=0), np.abs(across))
    return (under - np.radians(ARM_DEG)) * np.where(across >= 0, 1.0, -1.0)


def turn(x: np.ndarray, pivot: np.ndarray, weight: np.ndarray, axis: np.ndarray,
         angle: np.ndarray) -> np.ndarray:
    """x + w (R - I)(x - q) for points x (3, K, ...) with weights (K, 1...) about pivots q
    (3, 1, ...) and unit axes (3, 1, ...) by angles (1, ...): Rodrigues' formula."""
    v = x - pivot
    ax_v = np.cross(axis, v, axis=0)
    along = (axis * v).sum(axis=0, keepdims=True)
    return x + weight * (np.sin(angle) * ax_v + (1.0 - np.cos(angle)) * (axis * along - v))


@dataclass(frozen=True)
class Posture:
    """How a template's skin follows its upper arms into the canonical posture.

    roles : role -> skin joint of the joints the turn is found from (the frame's, and each
        side's upper arm and forearm).
    weight : (S, V) float64 each vertex's skin weight on a side's upper arm (SIDES order) and
        the joints below it.
    joint_weight : (S, J) float64 1 for that upper arm's joint and those below it, else 0.
    """

    roles: dict[str, int]
    weight: np.ndarray
    joint_weight: np.ndarray

    def apply(self, positions: np.ndarray, joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Bind-pose positions (V, 3) and skin-joint positions (J, 3) of the template or of
        any body deformed from it -> both in the canonical posture, float64."""
        p = np.asarray(positions, dtype=np.float64).T[:, :, None]       # (3, V, 1)
        j = np.asarray(joints, dtype=np.float64).T[:, :, None]          # (3, J, 1)
        at = {r: j[:, k] for r, k in self.roles.items()}                # (3, 1)
        up, left, front = body_axes(at)
        out_p, out_j = p, j
        for s, side in enumerate(SIDES):
            q = at[f"upper_arm_{side}"][:, None]
            angle = arm_angle(up, left, at[f"upper_arm_{side}"], at[f"forearm_{side}"])
            out_p = turn(out_p, q, self.weight[s][:, None], front[:, None], angle[None])
            out_j = turn(out_j, q, self.joint_weight[s][:, None], front[:, None], angle[None])
        return out_p[:, :, 0].T, out_j[:, :, 0].T

    def on_rows(self, vertices: np.ndarray, joints: np.ndarray
                ) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """The posture on a measurer's proxy rows (its vertices (U,), then its joints (A,)):
        per side, the rows its upper arm moves (K,) and their weights (K,)."""
        out = []
        for s in range(len(SIDES)):
            w = np.concatenate([self.weight[s][vertices], self.joint_weight[s][joints]])
            rows = np.nonzero(w)[0]
            out.append((rows, w[rows]))
        return tuple(out)


FRAME_ROLES = ("head", "foot_l", "foot_r", "thigh_l", "thigh_r", "upper_arm_l", "upper_arm_r",
               "forearm_l", "forearm_r")


def canonical_posture(template: Template, rig: Rig) -> Posture:
    """The skin weights with which `template`'s vertices follow its upper arms."""
    nj = template.num_joints
    below = np.zeros((len(SIDES), nj), dtype=bool)
    for s, side in enumerate(SIDES):
        u = rig.roles[f"upper_arm_{side}"]
        for j in range(nj):
            k = j
            while k >= 0 and k != u:
                k = int(rig.parents[k])
            below[s, j] = k == u
    ids = template.joints.astype(np.int64)
    w = template.weights.astype(np.float64)
    weight = np.stack([(w * below[s][ids]).sum(axis=1) for s in range(len(SIDES))])
    return Posture(roles={r: rig.roles[r] for r in FRAME_ROLES}, weight=weight,
                   joint_weight=below.astype(np.float64))
