"""Compute the ANSUR II population model shipped as `crowd/data/ansur2_stats.json`.

For each sex: every measurement key with an ANSUR II counterpart (crowd.analysis.landmarks), plus
stature and weight, as a Gaussian copula — the empirical quantiles of each key and the
correlation of their normal scores (see crowd.sizing.anthropometry for why) — and the plain means,
SDs and correlations for checks. Numbers only; re-run after the raw data change:

    python tools/ansur_stats.py [--data ../shared/data/ansur2] [--out crowd/data/ansur2_stats.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from crowd.exchange.io_util import atomic_write_text
from crowd.sizing.anthropometry import (
    ANSUR2_DIR,
    SEXES,
    STATS_PATH,
    ansur2_survey,
    fit_copula,
    survey_keys,
)


def compute(data_dir: Path) -> dict:
    doc = {
        "source": ("ANSUR II 2012 U.S. Army Anthropometric Survey, public-release CSVs "
                   "(Gordon et al. 2014, NATICK/TR-15/007); public domain"),
        "generated_by": "tools/ansur_stats.py",
        "model": "Gaussian copula: per-key empirical quantiles at 201 evenly spaced "
                 "probabilities, and the correlation of van der Waerden normal scores",
        "units": "mm; weight_kg in kg",
    }
    for sex in SEXES:
        doc[sex] = fit_copula(survey_keys(ansur2_survey(sex, data_dir)))
    return doc


def render(doc: dict) -> str:
    return json.dumps(doc, indent=1) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ANSUR2_DIR)
    ap.add_argument("--out", type=Path, default=STATS_PATH)
    args = ap.parse_args()
    out = atomic_write_text(args.out, render(compute(args.data)))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
