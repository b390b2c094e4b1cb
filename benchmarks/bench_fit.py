"""Fitting 1,000 bodies (crowd.sizing.fit), timed, and the written avatars measured afresh.

Two sets per sex, each fitted on that sex's mannequin with best_effort:

- subjects: 1,000 ANSUR II subjects (a fixed random draw), all 21 keys requested. ANSUR II
  has no knee girth or scye depth; so that all 21 keys are targets, each subject's knee girth
  is the template's scaled by the mean of their calf and thigh ratios to the template, and
  their scye length the template's scaled by their back length's ratio. The crotch curves
  and the chest width are mapped to the template as ratios to the survey's mean (the curves:
  of what they add to the crotch-to-waist rise; `to_template`).
- partial: 1,000 requests of 3-6 keys drawn at random from the 19 ANSUR II has, their values
  a person sampled from the survey; the other keys predicted from the survey given those
  (`template_targets`), as `crowd fit` does.

For each set: the fit time (the best of --repeats fits of the same bodies; the template's
analysis, done once, timed apart), how many bodies reached every requested key within 1 mm
by the fit's own measurement, and, for a random --fresh of them, the avatar written as
`crowd fit` writes it, read back and analysed afresh (`crowd.analysis.landmarks.analyse`, which
knows nothing of the fit): how many are within 1 mm of every requested key, and how far the fresh
measurement is from the fit's. --against COMMIT times this file's subjects fit at another
commit of the repository in the same run (a git worktree in a temporary folder).

    .venv/bin/python benchmarks/bench_fit.py [--bodies 1000] [--fresh 200] [--seed 0]
        [--sex female male] [--repeats 3] [--against COMMIT]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from crowd.analysis.landmarks import KEYS, analyse
from crowd.exchange import gltf_io
from crowd.exchange.resources import default_template_path
from crowd.sizing.anthropometry import (
    ansur2_survey,
    load_models,
    survey_keys,
    survey_means,
    template_targets,
    to_template,
)
from crowd.sizing.body import build_model
from crowd.sizing.export import avatar
from crowd.sizing.fit import ACCURACY_MM, fit, template_jacobian

ROOT = Path(__file__).resolve().parents[1]
PARTIAL_KEYS = (3, 6)   # keys per partial request, inclusive


def targets_for(model, real: dict[str, np.ndarray], sex: str) -> dict[str, np.ndarray]:
    """The 19 ANSUR II keys `real` {key: (N,) mm} of `sex`, mapped to the template
    (`to_template`), plus knee girth and scye length derived as the module docstring says."""
    base = dict(zip(KEYS, model.measurer.values, strict=True))
    t = to_template(real, base, survey_means(sex))
    t["knee_girth"] = base["knee_girth"] * 0.5 * (t["calf_girth"] / base["calf_girth"]
                                                  + t["thigh_girth"] / base["thigh_girth"])
    t["scye_length"] = base["scye_length"] * t["back_length"] / base["back_length"]
    return t


def partial_requests(model, sex: str, n: int, seed: int
                     ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray], np.ndarray]:
    """n requests of PARTIAL_KEYS keys each, a survey person's values: (requested {key: (n,)
    mm, NaN where a body does not ask}, predicted {key: (n,) mm}: every key as the survey
    predicts it given the body's request, asked (n, 21) bool), in the template's terms."""
    rng = np.random.default_rng(seed)
    survey = load_models()[sex]
    keys = [k for k in survey.keys if k in KEYS]
    people = survey.sample(n, rng)
    own = model.measurer.as_dict(model.measurer.values)
    asked = np.zeros((n, len(KEYS)), dtype=bool)
    requested = {k: np.full(n, np.nan) for k in keys}
    predicted = {k: np.full(n, np.nan) for k in KEYS}
    for i in range(n):
        pick = rng.choice(keys, size=rng.integers(PARTIAL_KEYS[0], PARTIAL_KEYS[1] + 1),
                          replace=False)
        t = template_targets({k: people[i, survey.keys.index(k)] for k in pick}, own, sex)
        for k, v in {**t.predicted, **t.requested}.items():
            predicted[k][i] = v[0]
        for k, v in t.requested.items():
            requested[k][i] = v[0]
        asked[i, [KEYS.index(k) for k in pick]] = True
    return requested, predicted, asked


def _fresh(job: tuple) -> np.ndarray:
    """One avatar written, read back and analysed afresh (in a worker process)."""
    sex, params, folder, i = job
    model = _MODELS[sex]
    path = Path(folder) / f"{sex}_{i}.glb"
    gltf_io.save(avatar(model, params), path)
    try:
        return analyse(gltf_io.load(path)).values
    except Exception:            # a body too far from any person to analyse: counted apart
        return np.full(len(KEYS), np.nan)
    finally:
        path.unlink(missing_ok=True)


_MODELS: dict = {}


def _init(sexes: list[str]) -> None:
    for sex in sexes:
        _MODELS[sex] = build_model(gltf_io.load(default_template_path(sex)))


def fresh_check(sex: str, params: np.ndarray, target: np.ndarray, asked: np.ndarray,
                fit_values: np.ndarray, count: int, seed: int, label: str) -> None:
    """Write a random `count` of the fitted bodies and measure them afresh."""
    if count <= 0:
        return
    pick = np.random.default_rng(seed + 1).choice(params.shape[0], size=min(count,
                                                  params.shape[0]), replace=False)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as folder, ProcessPoolExecutor(
            os.cpu_count() or 1, initializer=_init, initargs=([sex],)) as pool:
        fresh = np.array(list(pool.map(_fresh, [(sex, params[i], folder, i) for i in pick],
                                       chunksize=4)))
    failed = np.isnan(fresh).any(axis=1)
    err = np.abs(fresh - target[pick])
    ok = ~failed & np.where(asked[pick], err <= ACCURACY_MM, True).all(axis=1)
    agree = np.abs(fresh - fit_values[pick])[~failed]
    print(f"  {label}, {pick.size} written and measured afresh ({time.perf_counter() - t0:.0f} "
          f"s): {ok.sum()} ({100 * ok.mean():.1f} %) within {ACCURACY_MM} mm of every "
          f"requested key; fresh - fit: max {agree.max():.3f} mm, p99 "
          f"{np.percentile(agree, 99):.3f} mm; {failed.sum()} not analysable")
    worst = Counter(KEYS[j] for i in np.nonzero(~ok & ~failed)[0]
                    for j in np.nonzero(asked[pick][i] & (err[i] > ACCURACY_MM))[0])
    if worst:
        print("  keys beyond 1 mm afresh (bodies): " + ", ".join(f"{k} {n}" for k, n in
                                                                 worst.most_common()))


def run(sex: str, bodies: int, fresh: int, seed: int, repeats: int) -> None:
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
    err = np.abs(f.achieved - f.target)
    ok = (err <= ACCURACY_MM).all(axis=1)
    print(f"\n{sex} mannequin, {bodies} ANSUR II {sex} subjects (seed {seed}), all 21 keys: "
          f"fit {elapsed:.2f} s, best of {repeats} ({max(times):.2f} s the slowest; "
          f"{1000 * elapsed / bodies:.2f} ms a body; analysis once {analysis:.2f} s), "
          f"{f.iterations} iterations; {ok.sum()} bodies ({100 * ok.mean():.1f} %) within "
          f"{ACCURACY_MM} mm on every key")
    why = Counter((k, w.split(":")[0] if w.startswith("contradictory") else
                   w.split(" (at their bounds")[0]) for body in f.why for k, w in body.items())
    print("  missed keys (bodies), why: " + "; ".join(
        f"{k} {n}, {w}" for (k, w), n in sorted(why.items(), key=lambda kv: -kv[1])))
    asked = np.ones_like(f.target, dtype=bool)
    fresh_check(sex, f.params, f.target, asked, f.achieved, fresh, seed, "subjects")

    requested, predicted, asked = partial_requests(model, sex, bodies, seed + 2)
    t0 = time.perf_counter()
    f = fit(model, requested, best_effort=True, predicted=predicted)
    elapsed = time.perf_counter() - t0
    assert (f.asked == asked).all()
    ok = np.where(asked, np.abs(f.achieved - f.target) <= ACCURACY_MM, True).all(axis=1)
    print(f"{sex}, {bodies} partial requests ({PARTIAL_KEYS[0]}-{PARTIAL_KEYS[1]} keys from "
          f"the survey, the rest predicted), one batch: fit {elapsed:.2f} s, {ok.sum()} "
          f"({100 * ok.mean():.1f} %) within {ACCURACY_MM} mm of every requested key")
    fresh_check(sex, f.params, f.target, asked, f.achieved, fresh, seed + 3, "partial")


def against(commit: str, sexes: list[str], bodies: int, seed: int, repeats: int) -> None:
    """This benchmark's subjects fit timed at `commit`, by that commit's own bench_fit.py."""
    # Beside this checkout, so that its ../shared is the same folder.
    with tempfile.TemporaryDirectory(dir=ROOT.parent, prefix=".bench-") as tmp:
        tree = Path(tmp)
        subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(tree),
                        commit], check=True, capture_output=True)
        try:
            env = dict(os.environ, PYTHONPATH=str(tree))
            out = subprocess.run([sys.executable, str(tree / "benchmarks" / "bench_fit.py"),
                                  "--bodies", str(bodies), "--seed", str(seed), "--repeats",
                                  str(repeats), "--sex", *sexes], cwd=tree, env=env,
                                 capture_output=True, text=True, check=True).stdout
        finally:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                            str(tree)], capture_output=True)
    print(f"\nat {commit} (same subjects, same run):")
    for line in out.splitlines():
        if "mannequin," in line:
            print("  " + line.strip())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bodies", type=int, default=1000)
    ap.add_argument("--fresh", type=int, default=200,
                    help="bodies of each set written and measured afresh")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sex", nargs="+", default=["female", "male"],
                    choices=["female", "male"])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--against", help="a commit whose fitter to time on the same subjects")
    args = ap.parse_args()
    for sex in args.sex:
        run(sex, args.bodies, args.fresh, args.seed, args.repeats)
    if args.against:
        against(args.against, args.sex, args.bodies, args.seed, args.repeats)


if __name__ == "__main__":
    main()
