"""Fitting 1,000 real bodies to all 21 measurements (crowd.fit), timed, with the accuracy.

For each sex, 1,000 ANSUR II subjects (a fixed random draw) are fitted on that sex's mannequin
with best_effort, and the error of every key is measured afresh on the deformed meshes. ANSUR
II has no knee girth or scye depth; so that all 21 keys are targets, each subject's knee girth
is the template's scaled by the mean of their calf and thigh ratios to the template, and
their scye length the template's scaled by their back length's ratio. The crotch curves and
the chest width are mapped to the template as ratios to the survey's mean (the curves: of
what they add to the crotch-to-waist rise; `to_template`).

    .venv/bin/python benchmarks/bench_fit.py [--bodies 1000] [--seed 0] [--sex female male]
        [--repeats 3]

Prints the fit time, the best of --repeats fits of the same bodies (the template's analysis,
done once, is timed apart), how many bodies reached every key within 1 mm (and every key but
the crotch curves), per key the max and 95th-percentile |error| over all bodies and over the
ones reached, and why keys were missed (`Fit.why`: a contradiction, a multiplier needed
outside its bounds or held at one, or neither).
"""

from __future__ import annotations

import argparse
import time
from collections import Counter

import numpy as np

from crowd import gltf_io
from crowd.anthropometry import ansur2_survey, survey_keys, survey_means, to_template
from crowd.body import build_model, deform
from crowd.fit import ACCURACY_MM, fit, template_jacobian
from crowd.landmarks import KEYS
from crowd.resources import default_template_path

CHUNK = 100  # bodies deformed at once when measuring afresh
CURVES = ("front_lower_torso", "back_lower_torso")  # the keys that give way first


def targets_for(model, real: dict[str, np.ndarray], sex: str) -> dict[str, np.ndarray]:
    """The 19 ANSUR II keys `real` {key: (N,) mm} of `sex`, mapped to the template
    (`to_template`), plus knee girth and scye length derived as the module docstring says."""
    base = dict(zip(KEYS, model.measurer.values, strict=True))
    t = to_template(real, base, survey_means(sex))
    t["knee_girth"] = base["knee_girth"] * 0.5 * (t["calf_girth"] / base["calf_girth"]
                                                  + t["thigh_girth"] / base["thigh_girth"])
    t["scye_length"] = base["scye_length"] * t["back_length"] / base["back_length"]
    return t


def run(sex: str, bodies: int, seed: int, repeats: int) -> None:
    tpl = gltf_io.load(default_template_path(sex))
    t0 = time.perf_counter()
    model = build_model(tpl)
    template_jacobian(model)
    model.basis(model.measurer.vertices)
    analysis = time.perf_counter() - t0
    real = survey_keys(ansur2_survey(sex), weight=False)
    pick = np.random.default_rng(seed).choice(len(real["body_height"]), size=bodies,
                                              replace=False)
    targets = targets_for(model, {k: v[pick] for k, v in real.items()}, sex)
    times = []
    for _ in range(repeats):   # the same fit each time: the best is the least disturbed
        t0 = time.perf_counter()
        f = fit(model, targets, best_effort=True)
        times.append(time.perf_counter() - t0)
    elapsed = min(times)
    def measure(params: np.ndarray) -> np.ndarray:
        b = deform(model, params, normals=False)
        return model.measurer.measure(b.positions, b.joints)

    measured = np.concatenate([measure(f.params[lo:lo + CHUNK])
                               for lo in range(0, bodies, CHUNK)])
    err = np.abs(measured - f.target)
    ok = (err <= ACCURACY_MM).all(axis=1)
    trunk = [j for j, k in enumerate(KEYS) if k not in CURVES]
    ok_but = (err[:, trunk] <= ACCURACY_MM).all(axis=1)
    print(f"\n{sex} mannequin, {bodies} ANSUR II {sex} subjects (seed {seed}), all 21 keys: "
          f"fit {elapsed:.2f} s, best of {repeats} ({max(times):.2f} s the slowest; "
          f"{1000 * elapsed / bodies:.2f} ms a body; analysis once {analysis:.2f} s), "
          f"{f.iterations} iterations; {ok.sum()} bodies "
          f"({100 * ok.mean():.1f} %) within {ACCURACY_MM} mm on every key, {ok_but.sum()} "
          f"({100 * ok_but.mean():.1f} %) on every key but the crotch curves")
    why = Counter((k, w.split(":")[0] if w.startswith("contradictory") else
                   w.split(" (at their bounds")[0]) for body in f.why for k, w in body.items())
    print("missed keys (bodies), why: " + "; ".join(
        f"{k} {n}, {w}" for (k, w), n in sorted(why.items(), key=lambda kv: -kv[1])))
    print(f"{'key':<18} {'max':>9} {'p95':>9}   {'max (reached)':>13} {'p95 (reached)':>13}")
    for j, k in enumerate(KEYS):
        e, r = err[:, j], err[ok, j]
        print(f"{k:<18} {e.max():>9.3f} {np.percentile(e, 95):>9.3f}   "
              f"{r.max() if r.size else np.nan:>13.4f} "
              f"{np.percentile(r, 95) if r.size else np.nan:>13.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bodies", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sex", nargs="+", default=["female", "male"],
                    choices=["female", "male"])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    for sex in args.sex:
        run(sex, args.bodies, args.seed, args.repeats)


if __name__ == "__main__":
    main()
