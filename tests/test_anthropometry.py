"""Populations: the shipped ANSUR II model, correlated sampling, Table 2, `crowd sample`."""

import json
import struct
import subprocess
import sys

import numpy as np
import pytest

from conftest import SHARED
from crowd.sizing.anthropometry import (
    STATS_PATH,
    SURVEY_FILES,
    TABLE2,
    TABLE2_AS_PRINTED,
    PopulationError,
    from_template,
    likelier_sex,
    load_models,
    percentiles,
    predict,
    read_people_csv,
    read_survey,
    relative_keys,
    sample_population,
    survey_keys,
    survey_means,
    to_template,
)

DATA = SHARED / "data" / "ansur2"
needs_data = pytest.mark.skipif(not DATA.is_dir(),
                                reason="../shared/data/ansur2 absent (the raw ANSUR II CSVs)")


@needs_data
def test_shipped_model_is_what_the_script_computes():
    sys.path.insert(0, str(STATS_PATH.parents[2] / "tools"))
    import ansur_stats

    assert ansur_stats.render(ansur_stats.compute(DATA)) == STATS_PATH.read_text()


@pytest.mark.parametrize("sex", ["female", "male"])
def test_ten_thousand_samples_keep_the_survey(sex):
    model = load_models()[sex]
    pop = sample_population(10_000, sex=sex, seed=11)
    assert pop.keys == model.keys and len(pop.keys) == 20  # 19 keys + weight
    x = pop.values
    np.testing.assert_array_less(np.abs(x.mean(axis=0) / model.mean - 1), 0.01)
    np.testing.assert_array_less(np.abs(x.std(axis=0, ddof=1) / model.sd - 1), 0.05)
    corr = np.corrcoef(x, rowvar=False)
    assert np.abs(corr - model.survey_correlation).max() < 0.05
    # Correlated, not independent dice: stature and inside leg move together.
    k = pop.keys
    assert corr[k.index("body_height"), k.index("inside_leg")] > 0.8
    # Inside the survey's own range: no negative girths, no 2.5 m women.
    lo, hi = model.quantiles[:, 0], model.quantiles[:, -1]
    assert np.all(x >= lo) and np.all(x <= hi)


@needs_data
def test_model_moments_are_the_surveys():
    values = survey_keys(read_survey(DATA / SURVEY_FILES["female"]))
    model = load_models()["female"]
    for j, key in enumerate(model.keys):
        assert model.mean[j] == pytest.approx(values[key].mean(), abs=1e-3)
        assert model.quantiles[j, 0] == values[key].min()


def test_seed_reproduces_and_mixed_mixes():
    a = sample_population(500, sex="mixed", seed=3)
    b = sample_population(500, sex="mixed", seed=3)
    np.testing.assert_array_equal(a.values, b.values)
    assert 0.4 < (a.sex == "female").mean() < 0.6
    men = a.column("body_height")[a.sex == "male"].mean()
    women = a.column("body_height")[a.sex == "female"].mean()
    assert men - women > 100


def test_table2_is_corrected_and_truncated():
    assert TABLE2_AS_PRINTED["wrist_girth"][3] == 790 and TABLE2["wrist_girth"][3] == 155
    pop = sample_population(5000, sex="female", source="table2", seed=1)
    assert len(pop.keys) == 21
    for j, key in enumerate(pop.keys):
        _, lo, hi, mu, sd = TABLE2[key]
        x = pop.values[:, j]
        assert lo <= x.min() and x.max() <= hi
        assert abs(x.mean() - mu) < 0.1 * sd + 1
    with pytest.raises(PopulationError, match="women only"):
        sample_population(10, sex="male", source="table2")


@pytest.mark.parametrize("kwargs, match", [
    ({"count": 0}, "count"), ({"count": 5, "sex": "other"}, "sex"),
    ({"count": 5, "source": "ansur1988"}, "source")])
def test_bad_requests(kwargs, match):
    with pytest.raises(PopulationError, match=match):
        sample_population(**kwargs)


def test_percentiles_follow_the_quantiles():
    model = load_models()["female"]
    j = model.keys.index("body_height")
    median = model.quantiles[j, model.quantiles.shape[1] // 2]
    assert percentiles(model, "body_height", np.array([median]))[0] == pytest.approx(50)


def test_cli_sample_writes_csv_and_plot(tmp_path):
    pytest.importorskip("matplotlib", reason="--plot needs matplotlib (the plot extra)")
    out, plot = tmp_path / "people.csv", tmp_path / "dist.png"
    res = subprocess.run([sys.executable, "-m", "crowd.app.cli", "sample", "--count", "300",
                          "--sex", "mixed", "--seed", "4", "--out", str(out), "--plot",
                          str(plot)], capture_output=True, text=True, check=True)
    assert f"wrote {out}" in res.stdout
    lines = out.read_text().splitlines()
    assert len(lines) == 301 and lines[0].startswith("person,sex,ankle_girth")
    head = plot.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", head[16:24])
    assert width > 800 and height > 500 and plot.stat().st_size > 20_000


def test_shipped_model_is_numbers_only():
    doc = json.loads(STATS_PATH.read_text())
    assert set(doc["female"]) >= {"keys", "quantiles", "normal_score_correlation"}
    assert doc["female"]["subjects"] == 1986 and doc["male"]["subjects"] == 4082


def test_relative_keys_go_to_a_template_as_ratios_to_the_survey_mean():
    """The chest width: the survey's mean person gets the template's own value, others the
    same ratio to it; every other key passes through; and back again. The crotch curves alone,
    without the rise's heights, go the same way."""
    assert relative_keys() == {"front_lower_torso", "back_lower_torso", "chest_girth",
                               "chest_width"}
    means = survey_means("male")
    template = {k: 0.8 * v for k, v in means.items()}
    people = {k: np.array([v, 1.1 * v]) for k, v in means.items()
              if k not in ("waist_height", "inside_leg")}
    got = to_template(people, template, means)
    for k in people:
        want = template[k] * np.array([1.0, 1.1]) if k in relative_keys() else people[k]
        np.testing.assert_allclose(got[k], want, rtol=1e-12)
    back = from_template(got, template, means)
    for k in people:
        np.testing.assert_allclose(back[k], people[k], rtol=1e-12)
    one = to_template({"back_lower_torso": 300.0, "waist_girth": 800.0}, template, means)
    assert isinstance(one["back_lower_torso"], float) and one["waist_girth"] == 800.0


def test_crotch_curves_keep_their_rise_and_scale_what_the_seat_adds():
    """With the rise's heights given, a crotch curve's target is the person's rise plus what
    the belly and seat add, scaled as the template's is to the survey's mean: the back curve's
    excess over the rise and the whole curve's over twice the rise. The survey's mean person
    gets the template's curves (on a template with the survey's rise); and back again."""
    means = survey_means("female")
    template = dict(means, front_lower_torso=300.0, back_lower_torso=240.0)
    rise0 = means["waist_height"] - means["inside_leg"]
    mean_person = to_template(means, template, means)
    assert mean_person["front_lower_torso"] == pytest.approx(300.0, abs=1e-9)
    assert mean_person["back_lower_torso"] == pytest.approx(240.0, abs=1e-9)
    rng = np.random.default_rng(3)
    people = {k: v * rng.uniform(0.9, 1.1, 50) for k, v in means.items()}
    got = to_template(people, template, means)
    rise = people["waist_height"] - people["inside_leg"]
    f, b = means["front_lower_torso"], means["back_lower_torso"]
    for excess, scale in (
            (lambda d: d["back_lower_torso"] - rise, (240.0 - rise0) / (b - rise0)),
            (lambda d: d["front_lower_torso"] + d["back_lower_torso"] - 2 * rise,
             (540.0 - 2 * rise0) / (f + b - 2 * rise0))):
        np.testing.assert_allclose(excess(got), scale * excess(people), rtol=1e-12)
    back = from_template(got, template, means)
    for k in people:
        np.testing.assert_allclose(back[k], people[k], rtol=1e-12)


def test_survey_means_sources():
    assert survey_means("female", "table2")["back_lower_torso"] == TABLE2["back_lower_torso"][3]
    with pytest.raises(PopulationError, match="source must be one of"):
        survey_means("male", "caesar")



def test_the_conditional_predicts_the_rest_of_a_body():
    """Given a stature, the copula's conditional: the given key as given, every other key at
    its conditional median, inside its central 95%, taller people longer-limbed; given
    nothing, the survey's medians; given a whole sampled person, that person."""
    m = load_models()["female"]
    tall, short = predict(m, {"body_height": 1750.0}), predict(m, {"body_height": 1500.0})
    assert tall.given == ("body_height",) and tall.values["body_height"][0] == 1750.0
    for k in ("inside_leg", "forearm_length", "back_length"):
        assert tall.values[k][0] > short.values[k][0]
        assert tall.low[k][0] < tall.values[k][0] < tall.high[k][0]
    median = predict(m, {})
    k = m.keys.index("waist_girth")
    assert median.values["waist_girth"][0] == pytest.approx(m.quantiles[k, 100], abs=1e-6)
    pop = sample_population(5, "female", seed=3)
    whole = predict(m, {k: pop.column(k) for k in pop.keys})
    assert whole.low == {} and np.allclose(whole.values["hip_girth"], pop.column("hip_girth"))


def test_the_likelier_sex_of_typical_bodies():
    for sex in ("female", "male"):
        assert likelier_sex(survey_means(sex)) == sex


def test_a_people_csv_reads_back_and_bad_ones_are_named(tmp_path):
    pop = sample_population(4, "mixed", seed=1)
    from crowd.sizing.anthropometry import write_csv

    path = write_csv(tmp_path / "p.csv", pop)
    ids, sex, cols = read_people_csv(path)
    assert ids == ["0", "1", "2", "3"] and list(sex) == list(pop.sex)
    assert "weight_kg" not in cols
    assert np.allclose(cols["waist_girth"], pop.column("waist_girth"), atol=0.051)
    lines = path.read_text().splitlines()
    for text, says in ((lines[0].replace("waist_girth", "waist") + "\n" + lines[1],
                        r"unknown column\(s\) waist;"),
                       (lines[0] + "\n" + lines[1].replace("female", "f", 1)
                        .replace("male", "m", 1), "row 2: sex"),
                       (lines[0], "no people"),
                       ("id,sex\n1,female", "header starting person,sex")):
        bad = tmp_path / "bad.csv"
        bad.write_text(text + "\n")
        with pytest.raises(PopulationError, match=says):
            read_people_csv(bad)
