"""What real people's fitted bodies look like: the multipliers the fit needs, and a picture.

    .venv/bin/python benchmarks/fit_shapes.py [--out out/fit_shapes.png]

For each sex: every ANSUR II subject fitted on the shipped mannequin of that sex (all 21 keys,
mapped to the template and with knee girth and scye length derived as in bench_fit.py, best
effort). Prints the template's own measurements against the survey's means (in SD; the
relative keys' values are compared as measured), and per body parameter the 5th, 50th and
95th percentile of the fitted multipliers: the mannequins are built from the survey's means,
so a median multiplier far from 1 shows a landmark that measures the template otherwise than
ANSUR measured people (or a template built otherwise). The picture shows, front and side, the
template beside the fitted body of the survey's most average subject (nearest the means, in
SD, over the 19 keys ANSUR II has).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from bench_fit import targets_for

from crowd.analysis.landmarks import KEYS
from crowd.app.render import render_frame
from crowd.exchange import gltf_io
from crowd.exchange.png import write_png
from crowd.exchange.resources import default_template_path
from crowd.sizing.anthropometry import ansur2_survey, survey_keys
from crowd.sizing.body import PARAMS, build_model
from crowd.sizing.export import avatar
from crowd.sizing.fit import fit

PANEL = (300, 520)  # pixels per view


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/fit_shapes.png"))
    args = ap.parse_args()
    rows = []
    for sex in ("female", "male"):
        tpl = gltf_io.load(default_template_path(sex))
        model = build_model(tpl)
        real = survey_keys(ansur2_survey(sex), weight=False)
        keys = [k for k in KEYS if k in real]
        cols = np.stack([real[k] for k in keys], axis=1)
        mean, sd = cols.mean(axis=0), cols.std(axis=0)
        print(f"\n{sex} mannequin against the {cols.shape[0]} ANSUR II {sex} subjects")
        print(f"{'key':<18} {'template':>9} {'survey mean':>11} {'SD':>6} {'z':>6}")
        base = dict(zip(KEYS, model.measurer.values, strict=True))
        for k, m, s in zip(keys, mean, sd, strict=True):
            print(f"{k:<18} {base[k]:>9.1f} {m:>11.1f} {s:>6.1f} {(base[k] - m) / s:>+6.2f}")
        f = fit(model, targets_for(model, real, sex), best_effort=True)
        print(f"fitted: {f.converged.sum()} of {f.converged.size} within 1 mm on every key")
        print(f"{'parameter':<20} {'p5':>6} {'median':>6} {'p95':>6}")
        for j, p in enumerate(PARAMS):
            lo, mid, hi = np.percentile(f.params[:, j], [5, 50, 95])
            print(f"{p:<20} {lo:>6.2f} {mid:>6.2f} {hi:>6.2f}")
        typical = int(np.argmin((((cols - mean) / sd) ** 2).sum(axis=1)))
        body = avatar(model, f.params[typical])
        print(f"most average subject: row {typical}, multipliers "
              + ", ".join(f"{p} {v:.2f}" for p, v in zip(PARAMS, f.params[typical], strict=True)
                          if abs(v - 1.0) >= 0.15))
        rows.append(np.concatenate([render_frame(t, None, 0.0, PANEL, view).rgb
                                    for t in (tpl, body) for view in ("front", "side")],
                                   axis=1))
    print(f"\nwrote {write_png(args.out, np.concatenate(rows, axis=0))} (per row: template "
          "front and side, then the most average subject's fitted body; women, then men)")


if __name__ == "__main__":
    main()
