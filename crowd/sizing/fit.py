"""Body parameters from target measurements (paper §3.5.2), vectorised over N bodies.

`fit(template, targets)` finds, for each of N bodies, the 21 multipliers of
`crowd.sizing.body.PARAMS` whose deformed body measures the targets. Like the paper it works
on the proxies only: it deforms just the template vertices the measurer reads
(`Measurer.vertices`) and the joints of the adapted skeleton, in closed form
(`crowd.sizing.body.joint_basis`), never a whole mesh; but it measures them with the
measurer's rules evaluated on each body (`crowd.analysis.measure`), so what it reaches is what
a fresh analysis of the written avatar finds. Keys left out of the targets
are aimed at `predicted` (the survey's prediction given the targets, softly: they give way to
the requested keys) or, without one, held at the template's own values.

How the solver works, and what the mannequins cannot reach, is in `docs/sizing.md`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from ..analysis.catalogue import KEYS
from ..errors import CrowdError
from ..template import Template
from .body import KEY_PARAM, PARAM_ID, PARAMS, BodyModel, build_model, coefficients, joint_basis

MULTIPLIER_RANGE = (0.1, 10.0)  # §3.5.2: "the multiplier value varies between [0.1, 10]"
# Bones are kept between half and twice their length: a bone the targets would shrink to a
# tenth (which the paper's range allows) folds the skin round it, and no body in ANSUR II
# needs it; its key is then reported as unreachable.
LENGTH_RANGE = (0.5, 2.0)
# The crotch depth (the hip joints' height above the crotch, which with the skeleton's waist
# sets the crotch-to-waist rise; `crowd.sizing.body.CROTCH_CLIMB`) from half the template's below
# the crotch to three times as high above it: ANSUR II's (trochanterion - 12 mm - crotch
# height) are 51 +- 16 mm (women) and 43 +- 19 mm (men), and the skeleton's estimate of the
# omphalion is 19-21 mm (SD) off the survey's.
CROTCH_DEPTH_RANGE = (0.25, 2.0)
# The belly depth scales the seat between the legs too (crowd.sizing.body's lower-torso profile): at
# 0.1 the seat's edges across the depth shrink to 0.09 of their length; 0.15 keeps them longer.
BELLY_RANGE = (0.15, 10.0)
ACCURACY_MM = 1.0    # a fit is accepted when every key is this close to its target
TOL_MM = 0.25        # the solver stops a body when every key is this close: a quarter of
# ACCURACY_MM, which leaves room for the fresh analysis of the written mesh (within 0.45 mm of the
# fit's measurement: benchmarks/RESULTS.md) and saves a third of the bodies a third step
MAX_STEP = 0.4      # largest change of any log multiplier in one step (a factor of 1.5)
MIN_MM = 1e-3       # measurements are kept at or above this (mm) for their logs
MAX_ITERATIONS = 40
MEAN_NEWTON = 6      # Newton iterations for the targets' mean body (converges in 4-5)
STALL = 0.02         # a body stops when |r| fell by less than this fraction ...
STALL_STEPS = 4      # ... over this many steps (it cannot get closer: unreachable targets)
MU_START = 1e-6     # Levenberg-Marquardt damping, relative to diag(J^T J): its floor ...
MU_DOWN, MU_UP = 0.2, 8.0   # ... its change after a step that helped / did not ...
MU_MAX = 1e4        # ... and where a body gives up
DIFF_STEP = 1e-4     # log-multiplier step of the central differences (float64 proxies) ...
DIFF_STEP32 = 1e-3   # ... and on float32 proxies: rounding (~1e-7) over the step stays ~1e-4
CURVATURE_STEP = 0.03  # difference step of the mean body's second derivatives (log multiplier)
# ... measured from this many bodies on (they cost about 250 bodies' measurements)
CURVATURE_BODIES = 100
CURVATURE_NEWTON = 6     # Newton steps on the quadratic model for the first guesses ...
CURVATURE_TRUST = 0.2    # ... kept where they move no log multiplier this far (a factor 1.22)
RANGE_SLACK = 0.25   # a linear estimate of a multiplier this far past its bounds is out of
# range (the estimate is only first order: nearer the bounds the solver decides)
KEY_ID = {k: i for i, k in enumerate(KEYS)}
# Where a body's targets cannot all be met, the least-squares compromise weighs each key's
# residual in mm by this: the crotch curves give way before the heights and girths.
COMPROMISE_WEIGHT = {"front_lower_torso": 0.1, "back_lower_torso": 0.1}
_WEIGHT = np.array([COMPROMISE_WEIGHT.get(k, 1.0) for k in KEYS])
# ... and keys not asked for (predicted or held) by this: they give way to those asked for.
SOFT_WEIGHT = 0.1
# Key param column order: row i of the Jacobian is key i, column j is the multiplier of key j.
_COLUMN = np.array([PARAM_ID[KEY_PARAM[k]] for k in KEYS])
# (2, 21) lower and upper bound of each key's multiplier.
_RANGES = {"crotch_depth": CROTCH_DEPTH_RANGE, "belly_depth": BELLY_RANGE}
_BOUNDS = np.array([_RANGES.get(KEY_PARAM[k], LENGTH_RANGE if KEY_PARAM[k].endswith("_length")
                                else MULTIPLIER_RANGE) for k in KEYS]).T


class FitError(CrowdError, ValueError):
    """Targets that cannot be fitted: `keys` names the measurements concerned."""

    def __init__(self, message: str, keys: list[str] | tuple[str, ...] = ()):
        self.keys = tuple(keys)
        super().__init__(message)


@dataclass
class Fit:
    """The fitted bodies.

    params : (N, P) float64 multipliers in `crowd.sizing.body.PARAMS` order.
    target : (N, 21) float64 mm, the targets (where not requested, the predicted values or the
        template's).
    achieved : (N, 21) float64 mm measured on the fitted bodies, by the measurer's rules.
    asked : (N, 21) bool, the keys each body asked for (`requested`: any body's).
    converged : (N,) bool, every requested key within ACCURACY_MM (always true unless
        best_effort).
    iterations : solver iterations of the slowest body.
    why : per body, {key: why it is off by more than ACCURACY_MM} (empty where converged).
    """

    params: np.ndarray
    target: np.ndarray
    achieved: np.ndarray
    asked: np.ndarray
    converged: np.ndarray
    iterations: int
    why: list[dict[str, str]]

    @property
    def requested(self) -> np.ndarray:
        """(21,) bool, the keys any body asked for."""
        return self.asked.any(axis=0)

    @property
    def residual(self) -> np.ndarray:
        """(N, 21) achieved - target, mm."""
        return self.achieved - self.target

    def measurements(self, i: int = 0) -> dict[str, dict[str, float | bool]]:
        """Body i per key: target, achieved, error (mm), whether it was requested and, for a
        key off by more than ACCURACY_MM, why."""
        out = {k: {"target": float(self.target[i, j]), "achieved": float(self.achieved[i, j]),
                   "error": float(self.achieved[i, j] - self.target[i, j]),
                   "requested": bool(self.asked[i, j])} for j, k in enumerate(KEYS)}
        for k, why in self.why[i].items():
            out[k]["why"] = why
        return out


def _model(template_or_model: Template | BodyModel) -> BodyModel:
    if isinstance(template_or_model, BodyModel):
        return template_or_model
    return build_model(template_or_model)


def _bodies(ids: np.ndarray) -> str:
    ids = np.nonzero(ids)[0]
    more = f" (and {ids.size - 5} more)" if ids.size > 5 else ""
    return "body " + ", ".join(str(int(i)) for i in ids[:5]) + more


def full_targets(model: BodyModel, targets: Mapping[str, object], contradictions: bool = True,
                 predicted: Mapping[str, object] | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Validate `targets` {key: mm or (N,) mm} and complete them: with `predicted` {key: mm or
    (N,) mm} where given (what the survey predicts for the keys not asked for), else with the
    template's values. A target may be NaN for the bodies that do not ask for it, where
    `predicted` has a value for them.

    Returns target (N, 21) float64 and asked (N, 21) bool (the keys each body asked for).
    FitError names unknown keys, keys with NaN (unpredicted), infinite or non-positive values,
    keys whose arrays disagree in length, and (with contradictions) requested keys that
    contradict one another.
    """
    if not isinstance(targets, Mapping) or not targets:
        raise FitError("targets must be a non-empty mapping {key: mm}; keys: "
                       + ", ".join(KEYS))
    unknown = [k for k in {**(predicted or {}), **targets} if k not in KEY_ID]
    if unknown:
        raise FitError(f"unknown measurement key(s) {', '.join(map(repr, unknown))}; keys: "
                       + ", ".join(KEYS), unknown)

    def column(k: str, v) -> np.ndarray:
        try:
            a = np.atleast_1d(np.asarray(v, dtype=np.float64))
        except (TypeError, ValueError):
            raise FitError(f"{k}: target must be a number of mm (or an array of them), got "
                           f"{v!r}", [k]) from None
        if a.ndim != 1:
            raise FitError(f"{k}: target must be a number or a (N,) array, got shape "
                           f"{a.shape}", [k])
        return a

    asked_cols = {k: column(k, v) for k, v in targets.items()}
    soft_cols = {k: column(k, v) for k, v in (predicted or {}).items()}
    every = {**soft_cols, **asked_cols}
    sizes = {a.shape[0] for a in [*asked_cols.values(), *soft_cols.values()]} - {1}
    if len(sizes) > 1:
        raise FitError("target arrays disagree in length: " + ", ".join(
            f"{k} {a.shape[0]}" for k, a in every.items()), list(every))
    n = sizes.pop() if sizes else 1
    asked_cols = {k: np.broadcast_to(a, (n,)) for k, a in asked_cols.items()}
    soft_cols = {k: np.broadcast_to(a, (n,)) for k, a in soft_cols.items()}
    target = np.repeat(model.measurer.values[None].astype(np.float64), n, axis=0)
    asked = np.zeros((n, len(KEYS)), dtype=bool)
    for k, a in soft_cols.items():
        target[:, KEY_ID[k]] = a
    for k, a in asked_cols.items():
        asked[:, KEY_ID[k]] = ~np.isnan(a)
        target[:, KEY_ID[k]] = np.where(np.isnan(a), target[:, KEY_ID[k]], a)
    bad = {}
    for k in every:
        j = KEY_ID[k]
        wrong = ~(np.isfinite(target[:, j]) & (target[:, j] > 0))
        if k in asked_cols and k not in soft_cols:
            wrong |= np.isnan(asked_cols[k])            # not asked for, and not predicted
        if wrong.any():
            bad[k] = wrong
    if bad:
        detail = "; ".join(f"{k}: {_bodies(w)}" for k, w in bad.items())
        raise FitError(f"targets must be finite and > 0 mm: {detail}", list(bad))
    if contradictions:
        _check_consistent(target, asked)
    return target, asked


def _contradictions(target: np.ndarray) -> list[tuple[tuple[str, ...], np.ndarray, str]]:
    """The targets (N, 21) no body can have, per rule: (keys, (N,) bool bodies breaking it,
    why). Each rule is geometric, not statistical."""
    def col(k: str) -> np.ndarray:
        return target[:, KEY_ID[k]]

    crotch_rise = col("waist_height") - col("inside_leg")
    return [
        (("inside_leg", "waist_height"), col("inside_leg") >= col("waist_height"),
         "the crotch must lie below the waist"),
        (("waist_knee_length", "waist_height"), col("waist_knee_length") >= col("waist_height"),
         "the knee must lie above the floor"),
        (("waist_height", "body_height"), col("waist_height") >= col("body_height"),
         "the waist must lie below the top of the head"),
        (("scye_length", "back_length"), col("scye_length") >= col("back_length"),
         "the top spine joint lies above the waist, so the back's waist-to-neck length "
         "exceeds the scye"),
        (("chest_width", "chest_girth"), 2.0 * col("chest_width") >= col("chest_girth"),
         "a girth is at least twice the breadth of its slice"),
        (("front_lower_torso", "waist_height", "inside_leg"),
         col("front_lower_torso") <= crotch_rise,
         "the front crotch curve spans at least the rise from crotch to waist "
         "(waist_height - inside_leg)"),
        (("back_lower_torso", "waist_height", "inside_leg"),
         col("back_lower_torso") <= crotch_rise,
         "the back crotch curve spans at least the rise from crotch to waist "
         "(waist_height - inside_leg)"),
    ]


def _check_consistent(target: np.ndarray, asked: np.ndarray) -> None:
    """FitError for the first contradiction (`_contradictions`) among a body's requested keys
    alone: one a key not asked for takes part in gives way to the fit's compromise instead."""
    for keys, bad, why in _contradictions(target):
        bad = bad & asked[:, [KEY_ID[k] for k in keys]].all(axis=1)
        if bad.any():
            raise FitError(f"contradictory targets {', '.join(keys)} ({_bodies(bad)}): {why}",
                           list(keys))


def _reasons(target: np.ndarray, params: np.ndarray, residual: np.ndarray, need: np.ndarray,
             out_of_range: np.ndarray) -> list[dict[str, str]]:
    """Per body, {key: why} for each key off its target by more than ACCURACY_MM: the
    contradiction it is part of, else the multiplier it needs to first order (need, (N, 21))
    outside its bounds (out_of_range, (N, 21) bool), else its own multiplier held at a bound,
    else that it cannot be met together with the other targets (naming the body's multipliers
    at their bounds)."""
    miss = np.abs(residual) > ACCURACY_MM
    out: list[dict[str, str]] = [{} for _ in range(miss.shape[0])]
    rows = np.nonzero(miss.any(axis=1))[0]
    if not rows.size:
        return out
    rules = _contradictions(target[rows])
    x = params[rows][:, _COLUMN]
    low, high = x <= _BOUNDS[0] * (1 + 1e-9), x >= _BOUNDS[1] * (1 - 1e-9)
    for n, i in enumerate(rows):
        held = [f"{KEY_PARAM[KEYS[j]]} {_BOUNDS[0 if low[n, j] else 1, j]:g}"
                for j in np.nonzero(low[n] | high[n])[0]]
        for j in np.nonzero(miss[i])[0]:
            k = KEYS[j]
            why = next((f"contradictory targets {', '.join(keys)}: {text}"
                        for keys, bad, text in rules if bad[n] and k in keys), None)
            if why is None and out_of_range[i, j]:
                why = (f"needs its multiplier ({KEY_PARAM[k]}) near {need[i, j]:.3g} (to first "
                       f"order), outside [{_BOUNDS[0, j]:g}, {_BOUNDS[1, j]:g}]")
            if why is None and (low[n, j] or high[n, j]):
                why = (f"its multiplier ({KEY_PARAM[k]}) is held at its bound "
                       f"{_BOUNDS[0 if low[n, j] else 1, j]:g}")
            out[i][k] = why or ("not reachable together with the other targets on this "
                                "template" + (f" (at their bounds: {', '.join(held)})"
                                              if held else ""))
    return out


class _Proxies:
    """The fit's evaluator: multipliers (N, P) -> measurements (N, 21) mm on the proxies, with
    tape (hull) or polygon girths."""

    def __init__(self, model: BodyModel, dtype=np.float32):
        m = model.measurer
        self.model = model
        self.measurer = m
        self.dtype = dtype
        # The measurer's rows: its vertices, then its joints on the adapted skeleton.
        basis = np.concatenate([model.basis(m.vertices), joint_basis(model)[:, m.joints]],
                               axis=1)                                         # (C, U + A, 3)
        rest = np.concatenate([model.template.positions[m.vertices],
                               model.rig.positions[m.joints]])
        live = np.abs(basis).reshape(basis.shape[0], -1).max(axis=1) > 0
        self.live = np.nonzero(live)[0]         # coefficients that move any proxy row
        # The measurer's layout (3, U + A, C + 1): the live coefficients' displacements, then
        # the template's rows (weight 1).
        shapes = np.concatenate([basis[live], rest[None]])
        self.shapes = np.ascontiguousarray(shapes.transpose(2, 1, 0), dtype=dtype)

    def __call__(self, params: np.ndarray, girth: str = "hull",
                 hulls: dict[int, np.ndarray] | None = None) -> np.ndarray:
        coef = coefficients(self.model, params)[:, self.live]
        weights = np.concatenate([coef, np.ones((coef.shape[0], 1))], axis=1)
        return self.measurer.measure_combinations(weights, self.shapes, girth, hulls)


def _measure(ev: _Proxies, x: np.ndarray, girth: str = "hull",
             hulls: dict[int, np.ndarray] | None = None) -> np.ndarray:
    """Log multipliers x (N, 21) in KEYS order -> measurements (N, 21) mm (hulls: per-body
    hull hints, `Measurer.measure_proxies`)."""
    p = np.ones((x.shape[0], len(PARAMS)))
    # exp(log(bound)) can round past the bound (exp(log(10)) > 10), which the body refuses.
    p[:, _COLUMN] = np.clip(np.exp(x), _BOUNDS[0], _BOUNDS[1])
    m = ev(p, girth, hulls)
    # A body no one could have (a waist below its crotch) can measure 0 (an empty crotch
    # curve): kept at a micrometre, its log stays finite and the step there is refused.
    return np.where(np.isfinite(m), np.maximum(m, MIN_MM), MIN_MM)


def _jacobian(ev: _Proxies, x: np.ndarray, hulls: dict[int, np.ndarray] | None = None
              ) -> tuple[np.ndarray, np.ndarray]:
    """(N, 21, 21) d log measurement_i / d log multiplier_j at x (N, 21), by central
    differences, and (N, 21) the log measurements at x, from one measurement of every body
    and its nudged copies (hulls: the bodies' own at x, hints for the copies too, updated to
    the bodies' hulls at x)."""
    n, k = x.shape
    step = DIFF_STEP32 if ev.dtype == np.float32 else DIFF_STEP
    xs = np.repeat(x[:, None, :], 2 * k + 1, axis=1)              # the last copy: x itself
    for j in range(k):
        xs[:, 2 * j, j] += step
        xs[:, 2 * j + 1, j] -= step
    near = None if hulls is None else {c: np.repeat(h, 2 * k + 1, axis=0)
                                       for c, h in hulls.items()}
    v = np.log(_measure(ev, xs.reshape(-1, k), hulls=near)).reshape(n, 2 * k + 1, k)
    for c, h in (hulls or {}).items():
        h[...] = near[c][2 * k::2 * k + 1]
    jac = (v[:, 0:2 * k:2] - v[:, 1:2 * k:2]) / (2.0 * step)
    return np.swapaxes(jac, 1, 2), v[:, -1]


def template_jacobian(model: BodyModel) -> np.ndarray:
    """(21, 21) d log measurement_i / d log multiplier of key j at the template (cached on the
    model)."""
    if "fit_jacobian" not in model.cache:
        model.cache["fit_jacobian"] = _jacobian(_Proxies(model, np.float64),
                                                np.zeros((1, len(KEYS))))[0][0]
    return model.cache["fit_jacobian"]


def _linear_reach(model: BodyModel, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The multipliers (N, 21) a linear model at the template predicts for targets (N, 21),
    log x = J0^-1 log(target / template), and the targets that model reaches with those
    multipliers clipped to their bounds (equal to `target` where none is clipped)."""
    j0 = template_jacobian(model)
    base = model.measurer.values[None]
    x = np.log(target / base) @ np.linalg.pinv(j0).T
    lo, hi = np.log(_BOUNDS)
    clipped = np.clip(x, lo, hi)
    aim = np.where((clipped == x).all(axis=1, keepdims=True), target,
                   base * np.exp(clipped @ j0.T))
    return np.exp(x), aim


def _newton(ev: _Proxies, x: np.ndarray, goal: np.ndarray, iterations: int
            ) -> tuple[np.ndarray, dict[int, np.ndarray], np.ndarray]:
    """Newton with exact (difference) Jacobians for one body: x (1, 21) log multipliers,
    goal (1, 21) log targets, steps held inside the bounds. Returns the last x, its hulls
    (`Measurer.hull_hints`) and its Jacobian (21, 21)."""
    lo, hi = np.log(_BOUNDS)
    hulls = ev.measurer.hull_hints(1)
    for it in range(iterations + 1):
        jac, value = _jacobian(ev, x, hulls)
        f = value - goal
        if np.abs(f).max() < (1e-6 if ev.dtype == np.float32 else 1e-9) or it == iterations:
            break
        step = -np.linalg.lstsq(jac[0], f[0], rcond=None)[0]
        x = np.clip(x + step * min(1.0, MAX_STEP / max(np.abs(step).max(), 1e-300)), lo, hi)
    return x, hulls, jac[0]


class _Curvature:
    """Jacobians of the log measurements near start (1, 21), the mean body, whose Jacobian
    there is j0: J(x) = j0 + H (x - start), H the second derivatives at start.

    H comes from forward differences of CURVATURE_STEP, a step of the population's spread
    rather than an infinitesimal one, so it follows the curvature over the range the bodies
    span: one measurement of k (k + 3) / 2 + 1 bodies near the mean (its hulls, `hulls`, are
    theirs too). Starting each body's Broyden iteration from J(x) at its first guess instead
    of j0, and from the quadratic model's guess where it is trusted, cuts the measurements a
    fit needs by a third (ANSUR II women: 3,000 instead of 4,900 per 1,000 bodies).
    """

    def __init__(self, ev: _Proxies, start: np.ndarray, j0: np.ndarray,
                 hulls: dict[int, np.ndarray]):
        k = start.shape[1]
        h = CURVATURE_STEP
        iu, ju = np.triu_indices(k)
        m = iu.size + k + 1
        pts = np.repeat(start, m, axis=0)
        pts[np.arange(iu.size), iu] += h
        pts[np.arange(iu.size), ju] += h
        pts[iu.size + np.arange(k), np.arange(k)] += h
        v = np.log(_measure(ev, pts, hulls={c: np.repeat(a, m, axis=0)
                                            for c, a in hulls.items()}))
        fij, fi, f0 = v[:iu.size], v[iu.size:-1], v[-1]
        self.hess = np.zeros((k, k, k))
        self.hess[:, iu, ju] = ((fij - fi[iu] - fi[ju] + f0) / (h * h)).T
        self.hess[:, ju, iu] = self.hess[:, iu, ju]
        self.start, self.j0, self.f0 = start, j0, f0

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(N, 21, 21) Jacobians at x (N, 21)."""
        k = self.j0.shape[0]
        # One (N, k) @ (k, k k) product (BLAS) rather than einsum's loops: 15x faster.
        d = (x - self.start) @ self.hess.reshape(k * k, k).T
        return self.j0[None] + d.reshape(-1, k, k)

    def guess(self, goal: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Better first guesses than the linear model's x (N, 21) for log targets goal (N, 21):
        Newton on the quadratic model f0 + j0 d + d^T H d / 2 (d = x - start), kept for the
        bodies it moves less than CURVATURE_TRUST, near enough the mean for the model to hold
        (farther, it misled some bodies into compromises when their targets are out of
        reach)."""
        lo, hi = np.log(_BOUNDS)
        q = x
        for _ in range(CURVATURE_NEWTON):
            d = q - self.start
            dd = (d[:, :, None] * d[:, None, :]).reshape(d.shape[0], -1)       # (N, k k)
            r = self.f0 + d @ self.j0.T + 0.5 * dd @ self.hess.reshape(len(self.f0), -1).T
            jac, rhs = self(q), (r - goal)[..., None]
            try:
                step = np.linalg.solve(jac, rhs)
            except np.linalg.LinAlgError:  # keys a template cannot set independently
                step = np.linalg.pinv(jac) @ rhs
            q = np.clip(q - step[..., 0], lo, hi)
        near = np.abs(q - x).max(axis=1, keepdims=True) < CURVATURE_TRUST
        return np.where(near, q, x)


def _levenberg_broyden(f, x: np.ndarray, jac: np.ndarray,
                       scale_mm: np.ndarray, tol: float, max_iter: int
                       ) -> tuple[np.ndarray, np.ndarray, int]:
    """Levenberg-Marquardt steps on Broyden-updated Jacobians, per body: f(x, rows) (n, 21)
    log residuals of the bodies `rows`.

    jac (N, 21, 21) Jacobians, updated by Broyden's rank-one formula after every step; the
    step solves (J^T J + mu D) s = -J^T r, D = diag(J^T J), with mu shrunk after a step that
    reduced |r| and grown (the step refused) after one that did not, and multipliers at a
    bound held there when the step would push them out. Reachable targets see Newton's steps
    (mu -> 0) and converge superlinearly; unreachable ones end in a least-squares compromise,
    where keys that can still be met are met instead of being dragged along. A body stops
    when every |r| * scale_mm <= tol (mm), when it stagnates (|r| fell by under STALL in
    STALL_STEPS steps) or when mu exceeds MU_MAX. Returns x, the residuals and the
    iterations run.
    """
    n, k = x.shape
    lo, hi = np.log(_BOUNDS)
    r = f(x, np.arange(n))
    mu = np.full(n, MU_START)
    history = np.repeat(np.linalg.norm(r, axis=1)[:, None], STALL_STEPS, axis=1)
    active = np.nonzero((np.abs(r) * scale_mm).max(axis=1) > tol)[0]
    eye = np.eye(k)
    it = 0
    while active.size and it < max_iter:
        it += 1
        ra, ja = r[active], jac[active]
        jtj = np.matmul(np.swapaxes(ja, 1, 2), ja)
        damp = mu[active, None, None] * (np.diagonal(jtj, axis1=1, axis2=2)[:, None, :]
                                         * eye + 1e-12 * eye)
        a, g = jtj + damp, np.einsum("nki,nk->ni", ja, ra)
        step = -np.linalg.solve(a, g[..., None])[..., 0]
        # A multiplier at a bound that the step pushes outwards stays there, and the others
        # are solved for without it: clipping it after the step instead would leave the rest
        # of the step aimed at a point that cannot be reached (they then crawl).
        xs = x[active]
        free = ~(((xs <= lo) & (step < 0)) | ((xs >= hi) & (step > 0)))
        held = np.nonzero(~free.all(axis=1))[0]
        if held.size:
            fr = free[held]
            a_free = np.where(fr[:, :, None] & fr[:, None, :], a[held], 0.0) + ~fr[:, :, None] * eye
            step[held] = -np.linalg.solve(a_free, (g[held] * fr)[..., None])[..., 0]
        big = np.abs(step).max(axis=1, keepdims=True)
        step *= np.minimum(1.0, MAX_STEP / np.maximum(big, 1e-300))
        xa = np.clip(xs + step, lo, hi)
        step = xa - xs
        ra_new = f(xa, active)
        better = np.linalg.norm(ra_new, axis=1) < np.linalg.norm(ra, axis=1)
        # Broyden: J += (y - J s) s^T / s^T s, from every step taken or refused.
        ss = np.einsum("ni,ni->n", step, step)
        live = ss > 1e-24
        y = ra_new - ra - np.einsum("nij,nj->ni", ja, step)
        ja = ja + np.where(live, 1.0 / np.where(live, ss, 1.0), 0.0)[:, None, None] * (
            y[:, :, None] * step[:, None, :])
        jac[active] = ja
        x[active] = np.where(better[:, None], xa, x[active])
        r[active] = np.where(better[:, None], ra_new, ra)
        mu[active] = np.where(better, np.maximum(mu[active] * MU_DOWN, MU_START),
                              mu[active] * MU_UP)
        best = np.linalg.norm(r[active], axis=1)
        stalled = (best > (1.0 - STALL) * history[active, 0]) & (it >= STALL_STEPS)
        history[active] = np.concatenate([history[active, 1:], best[:, None]], axis=1)
        done = (np.abs(r[active]) * scale_mm[active]).max(axis=1) <= tol
        active = active[~done & ~stalled & (mu[active] < MU_MAX)]
    return x, r, it


def _solve(model: BodyModel, target: np.ndarray, tol: float, max_iter: int,
           key_weight: np.ndarray = _WEIGHT) -> tuple[np.ndarray, np.ndarray, int]:
    """Multipliers (N, P) for targets (N, 21) mm, their measurements (N, 21) mm (float32
    proxies: about 0.1 um from float64) and the iterations run.

    Steps 1-3 of `docs/sizing.md` (the solver): the mean body by Newton, every body's first guess
    from the linear model there, then `_levenberg_broyden` on float32 proxies.
    """
    n, k = target.shape
    lo, hi = np.log(_BOUNDS)
    goal = np.log(target)
    ev = _Proxies(model, np.float32)
    start = np.zeros((1, k))
    hulls = model.measurer.hull_hints(1)
    if n > 1:
        start, hulls, j0 = _newton(ev, start, goal.mean(axis=0, keepdims=True), MEAN_NEWTON)
    else:
        j0 = template_jacobian(model)
    # Each body's first guess: the mean body moved by the linear model there (start solves
    # the mean target, so r(start) for body i is the mean's log target minus its own) ...
    mean = goal.mean(axis=0, keepdims=True)
    x = np.clip(start + (goal - mean) @ np.linalg.pinv(j0).T, lo, hi)
    # ... and, for many bodies, by the curvature there, which also starts their Jacobians.
    if n >= CURVATURE_BODIES:
        curve = _Curvature(ev, start, j0, hulls)
        x = curve.guess(goal, x)
        jac = curve(x)
    else:
        jac = np.repeat(j0[None], n, axis=0)
    # Residuals weighted as mm (log residual x target) times the key's weight, in metres so
    # they stay near the log residuals' scale.
    weight = target * key_weight / 1000.0
    jac *= weight[:, :, None]

    # Each body's girth hulls from its last evaluation (at first the mean body's): steps are
    # small, so they mostly still are its hulls, which saves the full hull computation.
    hulls = {c: np.repeat(h, n, axis=0) for c, h in hulls.items()}

    def f(xs: np.ndarray, rows: np.ndarray) -> np.ndarray:
        h = {k: a[rows] for k, a in hulls.items()}
        m = _measure(ev, xs, hulls=h)
        for k, a in hulls.items():
            a[rows] = h[k]
        return (np.log(m) - goal[rows]) * weight[rows]

    x, r, iterations = _levenberg_broyden(f, x, jac, target / weight, tol, max_iter)
    params = np.ones((n, len(PARAMS)))
    params[:, _COLUMN] = np.clip(np.exp(x), _BOUNDS[0], _BOUNDS[1])
    return params, np.exp(r / weight + goal), iterations


def fit(template_or_model: Template | BodyModel, targets: Mapping[str, object],
        best_effort: bool = False, tol: float = TOL_MM,
        max_iterations: int = MAX_ITERATIONS,
        predicted: Mapping[str, object] | None = None) -> Fit:
    """Body parameters whose deformed bodies measure `targets`.

    template_or_model : a Template (analysed here with `crowd.sizing.body.build_model`) or a
        BodyModel (reuse it when fitting many times).
    targets : {key: mm} or {key: (N,) mm}, any subset of `crowd.analysis.landmarks.KEYS`.
    predicted : {key: mm or (N,) mm} for keys not in targets: what the body should measure
        there where it can (`crowd.sizing.anthropometry.template_targets`: the survey's prediction
        given the targets). Keys in neither are held at the template's values. Such keys
        give way to the requested ones (SOFT_WEIGHT) and never refuse a fit: a body that
        misses one is still converged.
    best_effort : return the nearest bodies with their residuals instead of raising FitError
        for contradictory targets or requested keys that cannot be reached within
        ACCURACY_MM.
    Returns a Fit. Raises FitError for bad or contradictory targets (naming the keys), and
    without best_effort for unreachable ones (naming the keys, bodies and residuals).
    """
    model = _model(template_or_model)
    target, asked = full_targets(model, targets, contradictions=not best_effort,
                                 predicted=predicted)
    need, reachable = _linear_reach(model, target)
    out = (need < _BOUNDS[0] * (1.0 - RANGE_SLACK)) | (need > _BOUNDS[1] * (1.0 + RANGE_SLACK))
    if (out & asked).any() and not best_effort:
        out_req = out & asked
        keys = [KEYS[j] for j in np.nonzero(out_req.any(axis=0))[0]]
        parts = []
        for k in keys:
            j = KEY_ID[k]
            worst = int(np.argmax(np.abs(np.log(need[:, j])) * out_req[:, j]))
            parts.append(f"{k}: {_bodies(out_req[:, j])}, target {target[worst, j]:.1f} mm "
                         f"(template {model.measurer.values[j]:.1f}) needs its multiplier "
                         f"({KEY_PARAM[k]}) near {need[worst, j]:.3g} (to first order), outside "
                         f"[{_BOUNDS[0, j]}, {_BOUNDS[1, j]}]")
        raise FitError(f"{model.name}: targets out of range:\n  " + "\n  ".join(parts), keys)
    # Best effort aims at what the multipliers can reach, so one impossible key does not drag
    # the whole body along; the residuals are still against the targets asked for.
    aim = np.where(out.any(axis=1, keepdims=True), reachable, target)
    params, achieved, it = _solve(model, aim, tol, max_iterations,
                                  _WEIGHT * np.where(asked, 1.0, SOFT_WEIGHT))
    residual = achieved - target
    why = _reasons(target, params, residual, need, out)
    converged = np.array([not any(asked[i, KEY_ID[k]] for k in w) for i, w in enumerate(why)])
    if not best_effort and not converged.all():
        miss = (np.abs(residual) > ACCURACY_MM) & asked
        parts = []
        for j in np.nonzero(miss.any(axis=0))[0]:
            rows = miss[:, j]
            worst = int(np.argmax(np.abs(residual[:, j]) * rows))
            parts.append(f"{KEYS[j]}: {_bodies(rows)}, worst residual {residual[worst, j]:+.1f} "
                         f"mm (target {target[worst, j]:.1f}); {why[worst][KEYS[j]]}")
        notes = "".join(f"\n  note: {s}" for s in model.notes)
        raise FitError(f"{model.name}: targets not reached within {ACCURACY_MM} mm (use "
                       "best_effort / --best-effort for the nearest body):\n  "
                       + "\n  ".join(parts) + notes,
                       [KEYS[j] for j in np.nonzero(miss.any(axis=0))[0]])
    return Fit(params=params, target=target, achieved=achieved, asked=asked,
               converged=converged, iterations=it, why=why)
