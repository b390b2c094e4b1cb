"""Compute ANSUR II means and standard deviations and write `crowd/data/ansur2_means.json`.

The mannequin generator (`crowd.mannequin`) takes its target proportions from that JSON, so the
package never needs the raw survey at run time. Re-run after the raw data change:

    python tools/ansur_means.py [--data /path/to/ansur2] [--out crowd/data/ansur2_means.json]

The default data folder is `../shared/data/ansur2` beside the repository (see its SOURCE.txt).
Only the measurement columns are summarised (all integers, millimetres; `weightkg` is in tenths of
a kilogram, as in the survey); demographic columns are ignored.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "ansur2"
DEFAULT_OUT = REPO / "crowd" / "data" / "ansur2_means.json"
FILES = {"female": "ANSUR II FEMALE Public.csv", "male": "ANSUR II MALE Public.csv"}
# The first column is the subject id; the demographic block starts at "Gender".
FIRST_NON_MEASUREMENT = "Gender"


def read_measurements(path: Path) -> dict[str, list[float]]:
    """Measurement columns of one ANSUR II CSV -> {lower-case name: values in file order}."""
    # One Ethnicity value in the male file is not valid text; it is never used, so replace it.
    with open(path, newline="", encoding="utf-8", errors="replace") as f:
        rows = csv.reader(f)
        header = [h.strip().lower() for h in next(rows)]
        stop = header.index(FIRST_NON_MEASUREMENT.lower())
        names = header[1:stop]
        columns: dict[str, list[float]] = {n: [] for n in names}
        for row in rows:
            if not row:
                continue
            for name, value in zip(names, row[1:stop], strict=True):
                columns[name].append(float(value))
    return columns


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
    for sex, fname in FILES.items():
        columns = read_measurements(data_dir / fname)
        stats = {name: summarise(v) for name, v in columns.items()}
        doc[sex] = {
            "n": len(next(iter(columns.values()))),
            "mean": {name: round(m, 3) for name, (m, _) in stats.items()},
            "sd": {name: round(s, 3) for name, (_, s) in stats.items()},
        }
    return doc


def write_atomic(doc: dict, out: Path) -> None:
    """Write JSON through a temporary file in the same folder so readers never see half a file."""
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=out.name, suffix=".tmp", dir=out.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=1, sort_keys=True)
            f.write("\n")
        os.replace(tmp, out)
    except BaseException:
        os.unlink(tmp)
        raise


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder with the CSVs")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="JSON file to write")
    args = parser.parse_args(argv)
    write_atomic(compute(args.data), args.out)


if __name__ == "__main__":
    main()
