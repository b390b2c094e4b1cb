"""Sampling animation clips: every node's local transform at N times at once.

glTF semantics (spec §3.11): before the first key a channel holds its first value, after the
last key its last value; STEP holds a key until the next; LINEAR lerps translations and scales
and slerps rotations; CUBICSPLINE is a cubic Hermite spline whose tangents are stored per key
and scaled by the key interval. Rotations are normalised after interpolation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..template import Channel, Clip, Template
from ..transforms import quat_normalize, quat_slerp


@dataclass
class LocalPose:
    """Local node transforms of N poses.

    translations : (N, M, 3) float64
    rotations : (N, M, 4) float64, unit xyzw quaternions
    scales : (N, M, 3) float64
    """

    translations: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray


def rest_pose(template: Template, n: int = 1) -> LocalPose:
    """The template's rest (node) transforms repeated for n poses."""
    def rep(a):
        return np.repeat(np.asarray(a, dtype=np.float64)[None], n, axis=0)
    return LocalPose(rep(template.node_translations), rep(template.node_rotations),
                     rep(template.node_scales))


def sample_channel(channel: Channel, t: np.ndarray) -> np.ndarray:
    """Value of one channel at times t.

    t : (N,) seconds (not wrapped here; clamped to the key range as glTF says).
    returns (N, C) float64 with C = 3 or 4.
    """
    times = np.asarray(channel.times, dtype=np.float64)
    values = np.asarray(channel.values, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    cubic = channel.interpolation == "CUBICSPLINE"
    keys = values[:, 1] if cubic else values
    k = times.shape[0]
    if k == 1:
        out = np.repeat(keys[:1], t.shape[0], axis=0)
        return quat_normalize(out) if channel.path == "rotation" else out

    tc = np.clip(t, times[0], times[-1])
    # i: the key at or before tc, so that [times[i], times[i+1]] holds tc.
    i = np.clip(np.searchsorted(times, tc, side="right") - 1, 0, k - 2)
    t0, t1 = times[i], times[i + 1]
    dt = t1 - t0
    u = np.where(dt > 0, (tc - t0) / np.where(dt > 0, dt, 1.0), 0.0)

    if channel.interpolation == "STEP":
        # At (or past) the last key the last value holds.
        out = np.where((tc >= times[-1])[:, None], keys[-1], keys[i])
    elif channel.interpolation == "LINEAR":
        if channel.path == "rotation":
            out = quat_slerp(keys[i], keys[i + 1], u)
        else:
            out = keys[i] + (keys[i + 1] - keys[i]) * u[:, None]
    elif cubic:
        u2, u3 = u * u, u * u * u
        h00 = 2 * u3 - 3 * u2 + 1
        h10 = u3 - 2 * u2 + u
        h01 = -2 * u3 + 3 * u2
        h11 = u3 - u2
        out_tangent = values[i, 2]      # b_k
        in_tangent = values[i + 1, 0]   # a_{k+1}
        out = (h00[:, None] * keys[i] + (h10 * dt)[:, None] * out_tangent
               + h01[:, None] * keys[i + 1] + (h11 * dt)[:, None] * in_tangent)
    else:
        raise ValueError(f"channel on node {channel.node}: unknown interpolation "
                         f"{channel.interpolation!r}")
    return quat_normalize(out) if channel.path == "rotation" else out


def sample_clip(template: Template, clip: Clip | None, times: np.ndarray,
                loop: bool = True) -> LocalPose:
    """Local transforms of every node at N times; nodes the clip does not animate keep their
    rest transform.

    times : (N,) seconds; with loop=True wrapped into [0, duration) so crowds can play a clip
        forever at any phase (a clip's root translation then jumps back each cycle: players
        that want travelling walkers add the stride themselves, see Template.extras).
    clip : None gives the rest pose.
    """
    times = np.atleast_1d(np.asarray(times, dtype=np.float64))
    pose = rest_pose(template, times.shape[0])
    if clip is None:
        return pose
    duration = clip.duration
    if loop and duration > 0:
        times = np.mod(times, duration)
    target = {"translation": pose.translations, "rotation": pose.rotations,
              "scale": pose.scales}
    for ch in clip.channels:
        target[ch.path][:, ch.node] = sample_channel(ch, times)
    return pose
