"""Populations of body measurements: ANSUR II women and men, and the paper's Table 2.

Entry points: `sample_population(count, sex, source, seed)` -> Population (keys, (N, K) mm,
sex); `predict(model, given)` (the keys not given, conditional on those given);
`ansur2_subject(sex, id)`; `to_template` / `from_template` (survey terms <-> a template's, for
the relative keys); `read_people_csv`, `write_csv`; `percentiles`, `survey_warnings`.

Sources: `ansur2`, a Gaussian copula per sex fitted by `tools/ansur_stats.py` into
`crowd/data/ansur2_stats.json` (each key's empirical distribution, 201 quantiles, tied by
the correlations of their normal scores); `table2`, the paper's Table 2 (ANSUR 1988 women,
independent truncated normals), its misprinted wrist row corrected (`TABLE2_AS_PRINTED` keeps
it as printed). Keys follow `crowd.analysis.catalogue.LANDMARKS`; knee_girth and scye_length
have no ANSUR II variable and are not sampled. Why a copula, the Table 2 corrections and the
relative keys' ratios: docs/sizing.md.
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass
from pathlib import Path
from statistics import NormalDist

import numpy as np

from .. import memory
from ..analysis.catalogue import KEYS, LANDMARKS
from ..errors import CrowdError
from ..exchange.io_util import read_text_input

SEXES = ("female", "male")
SOURCES = ("ansur2", "table2")
SURVEY_FILES = {"female": "ANSUR II FEMALE Public.csv", "male": "ANSUR II MALE Public.csv"}
# The public CSVs beside the repository (../shared/data/ansur2, see SOURCE.txt there); only
# tests and the scripts that derive the shipped statistics read them.
ANSUR2_DIR = Path(__file__).resolve().parents[3] / "shared" / "data" / "ansur2"
STATS_PATH = Path(__file__).resolve().parents[1] / "data" / "ansur2_stats.json"
SAMPLE_BYTES = 1_200  # peak bytes per sampled person (0.97 k measured with tracemalloc)
EXTRA_COLUMNS = ("weight_kg",)
QUANTILES = 201  # points of each key's empirical distribution kept in the shipped model

# Table 2 of Kasap & Magnenat-Thalmann 2011 as printed: key -> (ANSUR 1988 id, min, max, mean,
# SD), millimetres (the caption's "centimeters" is wrong).
TABLE2_AS_PRINTED: dict[str, tuple[str, float, float, float, float]] = {
    "ankle_girth": ("06", 159, 249, 205, 12),
    "calf_girth": ("29", 285, 459, 352, 23),
    "knee_girth": ("72", 302, 461, 365, 23),
    "thigh_girth": ("104", 454, 748, 580, 45),
    "wrist_girth": ("127", 673, 939, 790, 38),
    "upper_arm_girth": ("12", 213, 371, 281, 22),
    "hip_girth": ("24", 787, 1189, 966, 60),
    "waist_girth": ("114", 610, 1108, 791, 82),
    "front_lower_torso": ("40-43", 214, 426, 300, 24),
    "back_lower_torso": ("43", 207, 413, 306, 25),
    "chest_girth": ("34", 711, 1176, 907, 63),
    "back_width": ("11", 301, 417, 362, 17),
    "chest_width": ("33", 222, 375, 279, 19),
    "inside_leg": ("39", 594, 948, 771, 44),
    "waist_knee_length": ("119-73", 426, 637, 523, 27),
    "waist_height": ("119", 802, 1175, 982, 48),
    "back_length": ("111", 363, 555, 442, 24),
    "upper_arm_length": ("92", 282, 401, 335, 17),
    "forearm_length": ("88", 157, 312, 243, 15),
    "scye_length": ("90", 142, 235, 185, 14),
    "body_height": ("100", 1428, 1870, 1629, 63),
}
# The wrist row corrected to ANSUR II women's wrist circumference (mean, SD, min, max of the
# 1,986 women, rounded to the mm like the rest of the table).
TABLE2 = dict(TABLE2_AS_PRINTED, wrist_girth=("127", 131, 186, 155, 8))


class PopulationError(CrowdError, ValueError):
    """A population request that cannot be met; says which argument and why."""


# --- the raw survey ---------------------------------------------------------------------------

@dataclass
class Survey:
    """One ANSUR II CSV: subject ids (n,) and every measurement column (n,) float64 in the
    survey's units (millimetres; weightkg in tenths of a kilogram)."""

    path: Path
    ids: np.ndarray
    columns: dict[str, np.ndarray]


def read_survey(path: str | Path) -> Survey:
    """Read an ANSUR II public CSV (measurement columns run from the second to 'Gender')."""
    path = Path(path)
    # One Ethnicity value in the male file is not valid UTF-8; it is never used.
    with open(path, newline="", encoding="utf-8", errors="replace") as f:
        rows = [r for r in csv.reader(f) if r]
    header = [h.strip().lower() for h in rows[0]]
    if header[0] != "subjectid" or "gender" not in header:
        raise PopulationError(f"{path}: not an ANSUR II public CSV (header starts "
                              f"{header[:3]})")
    stop = header.index("gender")
    body = np.array([r[:stop] for r in rows[1:]], dtype=np.float64)
    return Survey(path, body[:, 0].astype(np.int64),
                  {name: body[:, k] for k, name in enumerate(header[1:stop], start=1)})


def ansur2_survey(sex: str, directory: str | Path | None = None) -> Survey:
    """The ANSUR II public CSV of `sex` ('female' | 'male') from `directory` (default
    ANSUR2_DIR); CrowdError naming the path when it is not there."""
    if sex not in SURVEY_FILES:
        raise PopulationError(f"ANSUR II sex must be one of {', '.join(SURVEY_FILES)}, got "
                              f"{sex!r}")
    path = Path(directory if directory is not None else ANSUR2_DIR) / SURVEY_FILES[sex]
    if not path.is_file():
        raise CrowdError(f"ANSUR II data not found: {path} (expected the public CSVs in "
                         "../shared/data/ansur2 beside the repository)")
    return read_survey(path)


def ansur2_subject(sex: str, subject_id: str, directory: str | Path | None = None
                   ) -> dict[str, float]:
    """{key: mm} of one ANSUR II subject by its SubjectId: the keys with an ANSUR II variable
    (`survey_keys`, without weight); CrowdError if there is no such subject."""
    survey = ansur2_survey(sex, directory)
    try:
        sid = int(str(subject_id).strip())
    except ValueError:
        sid = None
    rows = np.nonzero(survey.ids == sid)[0] if sid is not None else np.zeros(0, dtype=int)
    if not rows.size:
        raise CrowdError(f"ANSUR II {sex}: no subject with SubjectId {subject_id!r} "
                         f"({survey.ids.size} subjects, ids like {int(survey.ids[0])})")
    return {k: float(v[rows[0]]) for k, v in survey_keys(survey, weight=False).items()}


def survey_means(sex: str, source: str = "ansur2") -> dict[str, float]:
    """{key: mean mm} of a source: the shipped ANSUR II model of `sex`, or Table 2 (women)."""
    if source == "table2":
        return {k: float(row[3]) for k, row in TABLE2.items()}
    if source != "ansur2" or sex not in SEXES:
        raise PopulationError(f"survey means: source must be one of {SOURCES} and sex one of "
                              f"{SEXES}, got {source!r}, {sex!r}")
    model = load_models()[sex]
    return {k: float(m) for k, m in zip(model.keys, model.mean, strict=True)}


def relative_keys() -> set[str]:
    """The keys `to_template` maps (`Landmark.relative`)."""

    return {lm.key for lm in LANDMARKS if lm.relative}


# The crotch curves: ANSUR II taped the whole crotch length and its posterior part (the front
# part is their difference), each spanning the crotch-to-waist rise that these heights set.
CROTCH = ("front_lower_torso", "back_lower_torso")
RISE = ("waist_height", "inside_leg")


def to_template(values: dict, template: dict[str, float], means: dict[str, float]) -> dict:
    """A survey's measurements {key: mm (or (n,) mm)} -> targets for a template whose own
    measurements are `template` {key: mm}.

    A key whose landmark measures a body otherwise than the survey's variable, by an amount the
    mesh cannot tell (`Landmark.relative`: the crotch curves, the chest width), becomes the
    template's value times the person's ratio to the survey's mean (`means`, `survey_means`):
    the survey's typical person keeps the template's shape there, and the spread is the
    survey's. The other keys pass through. `from_template` inverts it.

    The crotch curves, given with both heights of the rise (waist_height, inside_leg), are
    mapped by what ANSUR II taped and by what the other keys leave open: a curve is the rise
    it spans, which the heights set, plus what the belly and seat add. So the whole crotch
    length's excess over twice the rise, and the back curve's over the rise, go to the
    template as ratios to the survey's mean excesses, and the front target is the difference.
    (As ratios of the curves themselves, the rise was scaled too, and the front, a difference
    of two tapes, kept that difference's spread: 115 of ANSUR II's 4,082 men and 20 of its
    1,986 women were then given a curve shorter than their rise, which no body has; now 4 men.)
    """
    rel = relative_keys()
    out = {k: _scaled(v, template[k] / means[k]) if k in rel else v for k, v in values.items()}
    return out | _crotch(values, template, means)


def from_template(values: dict, template: dict[str, float], means: dict[str, float]) -> dict:
    """A template's measurements {key: mm} -> the survey's terms (inverse of `to_template`):
    what to compare with the survey, such as its percentiles."""
    rel = relative_keys()
    out = {k: _scaled(v, means[k] / template[k]) if k in rel else v for k, v in values.items()}
    return out | _crotch(values, means, template)


def _crotch(values: dict, to: dict[str, float], frm: dict[str, float]) -> dict:
    """The crotch curves of `values` mapped from the measurements `frm` stands for to those of
    `to` (`to_template`: from the survey's means to the template's): the whole crotch length's
    excess over twice the rise and the back curve's over the rise scaled as `to`'s are to
    `frm`'s, the rise kept. {} unless both curves and both heights of the rise are given."""
    if not all(k in values for k in CROTCH + RISE):
        return {}

    def excesses(m: dict) -> tuple:
        rise = np.asarray(m["waist_height"]) - np.asarray(m["inside_leg"])
        f, b = (np.asarray(m[k], dtype=np.float64) for k in CROTCH)
        return rise, f + b - 2 * rise, b - rise

    rise, whole, back = excesses(values)
    _, to_whole, to_back = excesses(to)
    _, frm_whole, frm_back = excesses(frm)
    back_lower = rise + back * to_back / frm_back
    return {"back_lower_torso": _plain(back_lower),
            "front_lower_torso": _plain(2 * rise + whole * to_whole / frm_whole - back_lower)}


def _plain(a: np.ndarray):
    """A 0-d result as a float (one person's value), an array as it is."""
    return float(a) if np.ndim(a) == 0 else a


def _scaled(v, factor: float):
    return _plain(np.asarray(v, dtype=np.float64) * factor)


def ansur_expression(key: str) -> str | None:
    """The ANSUR II variable (or 'a - b') behind a key, from crowd.analysis.landmarks."""

    for lm in LANDMARKS:
        if lm.key == key:
            return lm.ansur2
    raise KeyError(f"unknown measurement key {key!r}")


def survey_keys(survey: Survey, weight: bool = True) -> dict[str, np.ndarray]:
    """Every key with an ANSUR II counterpart -> (n,) mm (a difference of two columns where
    the landmark says so), plus weight_kg unless not `weight`."""

    out = {}
    for key in KEYS:
        expr = ansur_expression(key)
        if expr is None:
            continue
        terms = [t.strip() for t in expr.split(" - ")]
        value = survey.columns[terms[0]].copy()
        for t in terms[1:]:
            value -= survey.columns[t]
        out[key] = value
    if weight:
        out["weight_kg"] = survey.columns["weightkg"] / 10.0
    return out


# --- the copula model -------------------------------------------------------------------------

_NORMAL = NormalDist()
_cdf = np.vectorize(_NORMAL.cdf, otypes=[float])
_inv_cdf = np.vectorize(_NORMAL.inv_cdf, otypes=[float])


def normal_scores(x: np.ndarray) -> np.ndarray:
    """(n, K) -> (n, K) van der Waerden scores Φ⁻¹((rank - 1/2) / n), ties averaged."""
    n = x.shape[0]
    ranks = np.zeros_like(x, dtype=np.float64)
    for k in range(x.shape[1]):
        order = np.argsort(x[:, k], kind="stable")
        r = np.zeros(n)
        r[order] = np.arange(1, n + 1)
        # Average the ranks of tied values (survey values are whole millimetres).
        vals, inv = np.unique(x[:, k], return_inverse=True)
        sums = np.bincount(inv, weights=r)
        counts = np.bincount(inv)
        ranks[:, k] = (sums / counts)[inv]
    return _inv_cdf((ranks - 0.5) / n)


def fit_copula(values: dict[str, np.ndarray]) -> dict:
    """Keys -> (n,) values of one sex -> the JSON-able model: keys, quantile table, normal-score
    correlation, and the plain moments (for checks and reports)."""
    keys = list(values)
    x = np.stack([values[k] for k in keys], axis=1)
    probs = np.linspace(0.0, 1.0, QUANTILES)
    q = np.quantile(x, probs, axis=0).T                      # (K, Q)
    z = normal_scores(x)
    corr = np.corrcoef(z, rowvar=False)
    return {
        "keys": keys,
        "subjects": int(x.shape[0]),
        "quantiles": np.round(q, 4).tolist(),
        "normal_score_correlation": np.round(corr, 6).tolist(),
        "mean": np.round(x.mean(axis=0), 4).tolist(),
        "sd": np.round(x.std(axis=0, ddof=1), 4).tolist(),
        "correlation": np.round(np.corrcoef(x, rowvar=False), 6).tolist(),
    }


@dataclass
class CopulaModel:
    """One sex's population model. quantiles (K, Q), correlation (K, K) of normal scores."""

    keys: list[str]
    quantiles: np.ndarray
    correlation: np.ndarray
    mean: np.ndarray
    sd: np.ndarray
    survey_correlation: np.ndarray

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """(n, K) values: correlated normal scores mapped through each key's quantiles."""
        chol = np.linalg.cholesky(self.correlation + 1e-12 * np.eye(len(self.keys)))
        z = rng.standard_normal((n, len(self.keys))) @ chol.T
        u = _cdf(z)
        probs = np.linspace(0.0, 1.0, self.quantiles.shape[1])
        return np.stack([np.interp(u[:, k], probs, self.quantiles[k])
                         for k in range(len(self.keys))], axis=1)


def load_models(path: str | Path = STATS_PATH) -> dict[str, CopulaModel]:
    """The shipped ANSUR II models by sex."""
    doc = json.loads(Path(path).read_text(encoding="utf-8"))
    out = {}
    for sex in SEXES:
        m = doc[sex]
        out[sex] = CopulaModel(m["keys"], np.array(m["quantiles"]),
                               np.array(m["normal_score_correlation"]), np.array(m["mean"]),
                               np.array(m["sd"]), np.array(m["correlation"]))
    return out


# --- sampling ---------------------------------------------------------------------------------

@dataclass
class Population:
    """N people's target measurements.

    keys : column names (measurement keys in mm, then weight_kg where the source has it).
    values : (N, K) float64. sex : (N,) 'female' | 'male'.
    """

    keys: list[str]
    values: np.ndarray
    sex: np.ndarray
    source: str

    def column(self, key: str) -> np.ndarray:
        return self.values[:, self.keys.index(key)]

    def targets(self, i: int) -> dict[str, float]:
        """Person i's measurement targets (the 21-key subset this source gives)."""
        return {k: float(self.values[i, j]) for j, k in enumerate(self.keys)
                if k not in EXTRA_COLUMNS}


def _table2_sample(n: int, rng: np.random.Generator) -> tuple[list[str], np.ndarray]:
    keys = list(TABLE2)
    lo = np.array([TABLE2[k][1] for k in keys], float)
    hi = np.array([TABLE2[k][2] for k in keys], float)
    mu = np.array([TABLE2[k][3] for k in keys], float)
    sd = np.array([TABLE2[k][4] for k in keys], float)
    # Truncated normals by inverse transform: uniform between the CDF at min and at max.
    a, b = _cdf((lo - mu) / sd), _cdf((hi - mu) / sd)
    u = a + rng.random((n, len(keys))) * (b - a)
    return keys, mu + sd * _inv_cdf(np.clip(u, 1e-12, 1 - 1e-12))


def sample_population(count: int, sex: str = "female", source: str = "ansur2", seed: int = 0,
                      female_fraction: float = 0.5,
                      models: dict[str, CopulaModel] | None = None) -> Population:
    """`count` people of `sex` ('female' | 'male' | 'mixed', mixed by female_fraction) from
    `source` ('ansur2' | 'table2'), reproducible by `seed`."""
    if not isinstance(count, int) or count < 1:
        raise PopulationError(f"count must be a positive integer, got {count!r}")
    if sex not in (*SEXES, "mixed"):
        raise PopulationError(f"sex must be female, male or mixed, got {sex!r}")
    if source not in SOURCES:
        raise PopulationError(f"source must be one of {', '.join(SOURCES)}, got {source!r}")
    memory.require(count * SAMPLE_BYTES, f"{count:,} sampled people")
    rng = np.random.default_rng(seed)
    if sex == "mixed":
        female = rng.random(count) < female_fraction
    else:
        female = np.full(count, sex == "female")
    if source == "table2":
        if not female.all():
            raise PopulationError("source table2 is ANSUR 1988 women only (the paper's Table 2);"
                                  " use --source ansur2 for men")
        keys, values = _table2_sample(count, rng)
        return Population(keys, values, np.full(count, "female"), source)
    models = models or load_models()
    keys = models["female"].keys
    values = np.zeros((count, len(keys)))
    for s, mask in (("female", female), ("male", ~female)):
        if mask.any():
            if models[s].keys != keys:
                raise PopulationError(f"{STATS_PATH}: the female and male models disagree on "
                                      "their keys; regenerate it with tools/ansur_stats.py")
            values[mask] = models[s].sample(int(mask.sum()), rng)
    return Population(list(keys), values, np.where(female, "female", "male"), source)


# Normal scores of values at or past the survey's extremes are taken this far inside them
# (the survey's own most extreme subjects lie about 1 / (2 n) in).
SCORE_CLIP = 5e-4
CENTRAL = 0.95     # the conditional's interval reported for each predicted key


@dataclass
class Prediction:
    """The survey's typical person given some of their measurements (`predict`), in the
    survey's terms.

    values : {key: (N,) mm} every key the survey has: the given ones as given, the others the
        copula's conditional median given them.
    given : the keys given; low, high : {key: (N,) mm} the conditional's central CENTRAL of
        each predicted key.
    """

    values: dict[str, np.ndarray]
    given: tuple[str, ...]
    low: dict[str, np.ndarray]
    high: dict[str, np.ndarray]


def _scores(model: CopulaModel, key: str, values: np.ndarray) -> np.ndarray:
    """Normal scores (N,) of values of `key` through its quantiles."""
    k = model.keys.index(key)
    probs = np.linspace(0.0, 1.0, model.quantiles.shape[1])
    u = np.interp(np.asarray(values, dtype=np.float64), model.quantiles[k], probs)
    return _inv_cdf(np.clip(u, SCORE_CLIP, 1.0 - SCORE_CLIP))


def _values(model: CopulaModel, key: str, z: np.ndarray) -> np.ndarray:
    k = model.keys.index(key)
    probs = np.linspace(0.0, 1.0, model.quantiles.shape[1])
    return np.interp(_cdf(z), probs, model.quantiles[k])


def predict(model: CopulaModel, given: dict[str, np.ndarray]) -> Prediction:
    """Every measurement the survey has for people with the `given` ones {key: mm or (N,) mm}
    (survey terms; keys the survey does not have are ignored): the Gaussian copula's
    conditional. In normal scores z the keys are jointly normal with correlation C, so the
    others given z_g are normal with mean C_og C_gg^-1 z_g and covariance
    C_oo - C_og C_gg^-1 C_go; each is predicted at its median, mapped back through its
    quantiles, with its central CENTRAL as the interval. With nothing given, the survey's
    medians."""
    keys = [k for k in model.keys if k in given]
    n = max([np.size(given[k]) for k in keys] or [1])
    z_g = np.stack([np.broadcast_to(_scores(model, k, np.atleast_1d(given[k])), (n,))
                    for k in keys], axis=1) if keys else np.zeros((n, 0))
    g = [model.keys.index(k) for k in keys]
    o = [i for i in range(len(model.keys)) if i not in g]
    c = model.correlation
    gain = np.linalg.solve(c[np.ix_(g, g)], c[np.ix_(g, o)]).T if g else np.zeros((len(o), 0))
    mean = z_g @ gain.T                                                   # (N, O)
    sd = np.sqrt(np.maximum(np.diag(c[np.ix_(o, o)] - gain @ c[np.ix_(g, o)]), 0.0))
    half = float(_inv_cdf(np.array([0.5 + CENTRAL / 2]))[0])
    values = {k: np.broadcast_to(np.asarray(given[k], dtype=np.float64), (n,)).copy()
              for k in keys}
    low, high = {}, {}
    for j, i in enumerate(o):
        k = model.keys[i]
        values[k] = _values(model, k, mean[:, j])
        low[k] = _values(model, k, mean[:, j] - half * sd[j])
        high[k] = _values(model, k, mean[:, j] + half * sd[j])
    return Prediction(values=values, given=tuple(keys), low=low, high=high)


TERMS = ("survey", "template")
# Keys ANSUR II has no variable for, predicted from the template's own proportions: each as the
# template's value times the mean ratio of these keys to the template's.
DERIVED = {"knee_girth": ("calf_girth", "thigh_girth"), "scye_length": ("back_length",)}


@dataclass
class Targets:
    """A request completed for one template (`template_targets`).

    requested : {key: (N,) mm} the keys asked for, in the template's terms (what it fits).
    predicted : {key: (N,) mm} every other key, in the template's terms.
    survey : {key: (N,) mm} every key the survey has, in its terms (asked for or predicted).
    low, high : {key: (N,) mm} the survey's central 95% of each predicted key (its terms).
    sex : the survey the prediction is from.
    """

    requested: dict[str, np.ndarray]
    predicted: dict[str, np.ndarray]
    survey: dict[str, np.ndarray]
    low: dict[str, np.ndarray]
    high: dict[str, np.ndarray]
    sex: str


def template_targets(given: dict[str, object], template: dict[str, float], sex: str,
                     terms: str = "survey", models: dict[str, CopulaModel] | None = None
                     ) -> Targets:
    """Targets for a template from some measurements of a person {key: mm or (N,) mm}: the
    keys not given predicted from the survey of `sex` given those that are (`predict`), so
    that a partial request gives a plausible person, not the template's proportions with a
    few keys changed (a taller body with the template's back length puts its height in its
    neck). `terms`: the relative keys' (`relative_keys`) are ANSUR II's ('survey') or this
    template's own, as `crowd measure` reports them ('template'); either way they reach the
    template by `to_template`, and what is given in the template's terms is fitted as given.
    Keys the survey has no variable for (DERIVED) follow the template's proportions."""
    if terms not in TERMS:
        raise PopulationError(f"terms must be one of {', '.join(TERMS)}, got {terms!r}")
    if sex not in SEXES:
        raise PopulationError(f"sex must be one of {', '.join(SEXES)}, got {sex!r}")
    means = survey_means(sex)
    model = (models or load_models())[sex]
    given = {k: np.atleast_1d(np.asarray(v, dtype=np.float64)) for k, v in given.items()}
    in_survey = dict(given) if terms == "survey" else from_template(given, template, means)
    pred = predict(model, {k: v for k, v in in_survey.items() if k in model.keys})
    full = {k: v for k, v in pred.values.items() if k not in EXTRA_COLUMNS}
    mapped = to_template(full, template, means)
    requested = {k: (given[k] if terms == "template" or k not in mapped else mapped[k])
                 for k in given}
    predicted = {k: np.asarray(v, dtype=np.float64) for k, v in mapped.items()
                 if k not in given}
    for key, by in DERIVED.items():
        if key not in given:
            ratio = np.mean([(requested.get(k, predicted.get(k)) / template[k]) for k in by],
                            axis=0)
            predicted[key] = template[key] * ratio
    return Targets(requested=requested, predicted=predicted, survey=pred.values,
                   low=pred.low, high=pred.high, sex=sex)


# A template's key is far outside the survey when it lies beyond this fraction past either
# end of the survey's range (its smallest or largest subject).
FAR_OUTSIDE = 0.2


def survey_warnings(values: dict[str, float], sex: str,
                    models: dict[str, CopulaModel] | None = None) -> list[str]:
    """A line for each of a template's measurements {key: mm} far outside the survey of `sex`
    (FAR_OUTSIDE past its range): the ANSUR II range for the keys it has (not the relative
    keys, which measure a body otherwise), Table 2's (ANSUR 1988 women) for knee girth and
    scye length. Such a template is no typical person, and fitting people to it stretches
    what it has there far."""
    model = (models or load_models())[sex]
    rel = relative_keys()
    out = []
    for k, v in values.items():
        if k in rel:
            continue
        if k in model.keys:
            q = model.quantiles[model.keys.index(k)]
            lo, hi, src = float(q[0]), float(q[-1]), f"ANSUR II {sex}"
        elif k in TABLE2:
            lo, hi, src = float(TABLE2[k][1]), float(TABLE2[k][2]), "ANSUR 1988 women (Table 2)"
        else:
            continue
        if v < lo * (1 - FAR_OUTSIDE) or v > hi * (1 + FAR_OUTSIDE):
            out.append(f"{k} {v:.0f} mm is far outside the survey's range ({src}: "
                       f"{lo:.0f}-{hi:.0f} mm)")
    return out


def likelier_sex(values: dict[str, float], models: dict[str, CopulaModel] | None = None
                 ) -> str:
    """The sex whose survey makes a body of these measurements {key: mm} (survey terms) the
    likelier: the copula's density of their normal scores (the marginals' own densities
    aside, which differ little between the sexes next to the correlations)."""
    models = models or load_models()
    best, best_d = SEXES[0], np.inf
    for sex in SEXES:
        m = models[sex]
        keys = [k for k in m.keys if k in values]
        z = np.array([float(_scores(m, k, np.array([values[k]]))[0]) for k in keys])
        c = m.correlation[np.ix_([m.keys.index(k) for k in keys], [m.keys.index(k)
                                                                   for k in keys])]
        d = float(z @ np.linalg.solve(c, z) + np.linalg.slogdet(c)[1])
        if d < best_d:
            best, best_d = sex, d
    return best


def percentiles(model: CopulaModel, key: str, values: np.ndarray) -> np.ndarray:
    """Survey percentile (0-100) of each value of `key` within this sex's distribution."""
    k = model.keys.index(key)
    probs = np.linspace(0.0, 100.0, model.quantiles.shape[1])
    q = model.quantiles[k]
    return np.interp(values, q, probs)


def read_people_csv(path: str | Path) -> tuple[list[str], np.ndarray, dict[str, np.ndarray]]:
    """A `crowd sample` CSV (or any with a header of person, sex and measurement keys, one
    person a row, mm): (ids (N,), sex (N,) str, {key: (N,) mm}); columns that are no key
    (weight_kg) are left out. PopulationError naming the file, row and column otherwise."""

    path = Path(path)
    if not path.exists():
        raise PopulationError(f"{path}: targets file not found")
    text = read_text_input(path, lambda why: PopulationError(f"{path}: targets file {why}"))
    try:
        rows = [r for r in csv.reader(io.StringIO(text, newline="")) if r]
    except csv.Error as exc:
        raise PopulationError(f"{path}: not a CSV of people ({exc})") from None
    if not rows or rows[0][:2] != ["person", "sex"]:
        raise PopulationError(f"{path}: expected a header starting person,sex then keys (as "
                              "crowd sample writes it)")
    header = rows[0]
    unknown = [h for h in header[2:] if h not in KEYS and h not in EXTRA_COLUMNS]
    if unknown:
        raise PopulationError(f"{path}: unknown column(s) {', '.join(unknown)}; keys: "
                              + ", ".join(KEYS))
    if len(rows) < 2:
        raise PopulationError(f"{path}: no people (only a header)")
    cols = {h: np.zeros(len(rows) - 1) for h in header[2:] if h in KEYS}
    ids, sexes = [], []
    for n, r in enumerate(rows[1:], start=2):
        if len(r) != len(header):
            raise PopulationError(f"{path}: row {n}: {len(r)} fields, the header has "
                                  f"{len(header)}")
        if r[1] not in SEXES:
            raise PopulationError(f"{path}: row {n}: sex: expected one of "
                                  f"{', '.join(SEXES)}, got {r[1]!r}")
        ids.append(r[0])
        sexes.append(r[1])
        for h, v in zip(header[2:], r[2:], strict=True):
            if h in cols:
                try:
                    cols[h][n - 2] = float(v)
                except ValueError:
                    raise PopulationError(f"{path}: row {n}: {h}: expected a number of mm, "
                                          f"got {v!r}") from None
    if len(set(ids)) != len(ids):
        raise PopulationError(f"{path}: person ids repeat; each row needs its own")
    return ids, np.array(sexes), cols


def write_csv(path: str | Path, pop: Population) -> Path:
    """One row per person: index, sex, then every key (mm; weight in kg), written atomically."""
    from ..exchange.io_util import atomic_write_text

    lines = [",".join(["person", "sex", *pop.keys])]
    for i in range(len(pop.sex)):
        lines.append(",".join([str(i), str(pop.sex[i]),
                               *(f"{v:.1f}" for v in pop.values[i])]))
    return atomic_write_text(path, "\n".join(lines) + "\n")



def plot_population(path: str | Path, pop: Population,
                    models: dict[str, CopulaModel] | None = None,
                    title: str | None = None) -> Path:
    """Histograms of the samples (bars) over the survey's distribution (line) for every key,
    one panel each, per sex present; written atomically as PNG. Needs matplotlib."""
    try:
        import matplotlib
    except ImportError:
        raise PopulationError("--plot needs matplotlib (pip install 'crowd[plot]')") from None
    matplotlib.use("Agg")
    import io

    import matplotlib.pyplot as plt

    from ..exchange.io_util import atomic_write_bytes

    models = models or (load_models() if pop.source == "ansur2" else None)
    keys = pop.keys
    cols = 5
    rows = -(-len(keys) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.3 * rows), squeeze=False)
    colours = {"female": "#c0392b", "male": "#2e6fb0"}
    for ax, k in zip(axes.flat, keys, strict=False):
        j = keys.index(k)
        x = pop.values[:, j]
        edges = np.linspace(np.percentile(x, 0.2), np.percentile(x, 99.8), 31)
        width = edges[1] - edges[0]
        for sex in SEXES:
            mask = pop.sex == sex
            if not mask.any():
                continue
            share = mask.mean()
            ax.hist(x[mask], bins=edges, alpha=0.45, color=colours[sex], density=False,
                    weights=np.full(mask.sum(), 1.0 / len(x)), label=f"{sex} samples")
            ref = None
            if models is not None:
                q = models[sex].quantiles[models[sex].keys.index(k)]
                cdf = np.interp(edges, q, np.linspace(0, 1, q.shape[0]))
                ref = np.diff(cdf) * share
            elif k in TABLE2:
                _, lo, hi, mu, sd = TABLE2[k]
                z = (np.clip(edges, lo, hi) - mu) / sd
                cdf = _cdf(z)
                ref = np.diff(cdf) / (_cdf((hi - mu) / sd) - _cdf((lo - mu) / sd)) * share
            if ref is not None:
                ax.step(edges[:-1] + width / 2, ref, where="mid", color=colours[sex], lw=1.4,
                        label=f"{sex} survey")
        ax.set_title(k + (" (kg)" if k == "weight_kg" else " (mm)"), fontsize=9)
        ax.tick_params(labelsize=7)
        ax.set_yticks([])
    for ax in list(axes.flat)[len(keys):]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.suptitle(title or f"{len(pop.sex)} sampled people ({pop.source}) over the survey's "
                 "distribution", fontsize=11)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())
