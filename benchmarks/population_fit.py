"""Sample people, fit the default mannequin of their sex to each, measure the meshes.

    .venv/bin/python benchmarks/population_fit.py [--count 1000] [--source ansur2]
        [--plot out/population_fit.png]

For each sex: N people sampled from the survey model, each fitted on the shipped mannequin
of that sex, every body deformed in full and measured afresh from its vertices (the
template's Table-1 proxies on the deformed mesh). Prints, per key the survey has, the survey's
mean and SD beside the measured bodies', and whether they meet the goal (mean within 1%, SD
within 10%); the plot draws the measured bodies' histograms over the survey's distribution.
The relative keys (crotch curves, chest width) go to the template and back as ratios to the
survey's mean (the curves: of their excess over the rise; `to_template`, `from_template`)
and are compared in the survey's terms.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from crowd.analysis.landmarks import KEYS
from crowd.exchange import gltf_io
from crowd.exchange.resources import default_template_path
from crowd.sizing.anthropometry import (
    EXTRA_COLUMNS,
    Population,
    from_template,
    load_models,
    plot_population,
    sample_population,
    survey_means,
    to_template,
)
from crowd.sizing.body import build_model, deform
from crowd.sizing.fit import fit

CHUNK = 50  # bodies deformed at once


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--source", default="ansur2")
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--plot", type=Path, default=Path("out/population_fit.png"))
    args = ap.parse_args()
    models = load_models()
    measured_all, sexes = [], []
    for sex in ("female", "male"):
        tpl = gltf_io.load(default_template_path(sex))
        model = build_model(tpl)
        pop = sample_population(args.count, sex=sex, source=args.source, seed=args.seed)
        keys = [k for k in pop.keys if k not in EXTRA_COLUMNS]
        own = model.measurer.as_dict(model.measurer.values)
        means = survey_means(sex, args.source)
        targets = to_template({k: pop.column(k) for k in keys}, own, means)
        t0 = time.perf_counter()
        result = fit(model, targets, best_effort=True)
        t_fit = time.perf_counter() - t0
        measured = np.zeros((args.count, len(KEYS)))
        for lo in range(0, args.count, CHUNK):
            bodies = deform(model, result.params[lo:lo + CHUNK], normals=False)
            measured[lo:lo + CHUNK] = model.measurer.measure(bodies.positions, bodies.joints)
        back = from_template({k: measured[:, j] for j, k in enumerate(KEYS)}, own, means)
        measured = np.stack([back[k] for k in KEYS], axis=1)
        survey = models[sex]
        print(f"\n{sex}: {args.count} people fitted in {t_fit:.2f} s, "
              f"{int((~result.converged).sum())} with a key beyond 1 mm")
        print(f"{'key':<20} {'survey mean':>11} {'bodies':>8} {'err':>7}   {'survey SD':>9} "
              f"{'bodies':>7} {'err':>7}  goal")
        for k in keys:
            j, s = KEYS.index(k), survey.keys.index(k)
            m, sd = measured[:, j].mean(), measured[:, j].std(ddof=1)
            em, es = m / survey.mean[s] - 1, sd / survey.sd[s] - 1
            ok = abs(em) <= 0.01 and abs(es) <= 0.10
            print(f"{k:<20} {survey.mean[s]:11.1f} {m:8.1f} {em:+7.2%}   {survey.sd[s]:9.1f} "
                  f"{sd:7.1f} {es:+7.2%}  {'ok' if ok else 'MISSED'}")
        measured_all.append(measured[:, [KEYS.index(k) for k in keys]])
        sexes += [sex] * args.count
    pop = Population(keys, np.concatenate(measured_all), np.array(sexes), args.source)
    title = (f"{args.count} women and {args.count} men fitted on the mannequins and measured "
             f"(bars) over the survey's distribution (lines)")
    print(f"\nwrote {plot_population(args.plot, pop, models, title)}")


if __name__ == "__main__":
    main()
