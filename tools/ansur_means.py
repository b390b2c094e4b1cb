"""Compute ANSUR II means and standard deviations and write `crowd/data/ansur2_means.json`.

The mannequin generator (`crowd.mannequin.generator`) takes its target proportions from that JSON,
so the package never needs the raw survey at run time. Re-run after the raw data change:

    python tools/ansur_means.py [--data /path/to/ansur2] [--out crowd/data/ansur2_means.json]

The default data folder is `../shared/data/ansur2` beside the repository (see its SOURCE.txt).
Only the measurement columns are summarised (all integers, millimetres; `weightkg` is in tenths of
a kilogram, as in the survey); demographic columns are ignored.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

from crowd.exchange.io_util import atomic_write_text
from crowd.sizing.anthropometry import ANSUR2_DIR, SEXES, ansur2_survey

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "crowd" / "data" / "ansur2_means.json"


def summarise(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (n - 1), as the survey report gives them."""
    n = len(values)
    mean = math.fsum(values) / n
    var = math.fsum((v - mean) ** 2 for v in values) / (n - 1)
    return mean, math.sqrt(var)


def compute(data_dir: Path) -> dict:
    """The JSON document: per sex, subject count and {variable: mean / sd} in millimetres."""
    doc: dict = {
        "source": ("ANSUR II 2012 U.S. Army Anthropometric Survey, public-release CSVs "
                   "(Gordon et al. 2014, NATICK/TR-15/007); public domain"),
        "units": "mm, except weightkg in tenths of a kilogram",
        "generated_by": "tools/ansur_means.py",
        "sd": "sample standard deviation (n - 1)",
    }
    for sex in SEXES:
        survey = ansur2_survey(sex, data_dir)
        stats = {name: summarise(v.tolist()) for name, v in survey.columns.items()}
        doc[sex] = {
            "n": int(survey.ids.size),
            "mean": {name: round(m, 3) for name, (m, _) in stats.items()},
            "sd": {name: round(s, 3) for name, (_, s) in stats.items()},
        }
    return doc


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ANSUR2_DIR, help="folder with the CSVs")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON file to write")
    args = parser.parse_args(argv)
    atomic_write_text(args.out, json.dumps(compute(args.data), indent=1, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
