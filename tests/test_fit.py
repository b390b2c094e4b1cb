"""Fitting bodies to measurements (crowd.sizing.fit): real ANSUR II subjects to within 1 mm on the
mesh measured afresh, subsets of keys holding the others, every key movable, the solver
vectorised, bad and contradictory targets named, best effort."""

import re

import numpy as np
import pytest

from conftest import SHARED
from crowd.analysis.landmarks import KEYS
from crowd.exchange import gltf_io
from crowd.exchange.resources import default_template_path
from crowd.sizing.anthropometry import (
    ansur2_subject,
    ansur2_survey,
    survey_keys,
    survey_means,
    template_targets,
    to_template,
)
from crowd.sizing.body import KEY_PARAM, PARAM_ID, build_model, deform
from crowd.sizing.fit import (
    _BOUNDS,
    ACCURACY_MM,
    CURVATURE_BODIES,
    TOL_MM,
    FitError,
    _Curvature,
    _measure,
    _Proxies,
    fit,
    template_jacobian,
)

ANSUR = SHARED / "data" / "ansur2"
needs_ansur = pytest.mark.skipif(not ANSUR.is_dir(),
                                 reason="../shared/data/ansur2 not present (ANSUR II CSVs)")
# Share of ANSUR II subjects whose 19 measurements, mapped to the template (`to_template`),
# the mannequins reach within 1 mm: over 1,000 random subjects 99.7% of the women and 99.4% of
# the men (60 here: 98.3% and 98.3%). Those left have a crotch-to-waist rise shorter than the
# pelvis bone's bound allows, or (men) a front crotch curve the mannequin's lower torso cannot
# make (crowd.sizing.fit's docstring, benchmarks/RESULTS.md).
REACH = {"female": 0.96, "male": 0.96}
SUBJECTS = 60


@pytest.fixture(scope="module")
def models():
    out = {}
    for sex in ("female", "male"):
        tpl = gltf_io.load(default_template_path(sex))
        out[sex] = build_model(tpl)
    return out


@needs_ansur
@pytest.mark.parametrize("sex", ["female", "male"])
def test_ansur_subjects_measure_their_targets_on_the_deformed_mesh(models, sex):
    """Random ANSUR II subjects (women on the female mannequin, men on the male): the bodies
    fit() reports reached have every measurement within 1 mm when the whole deformed mesh is
    measured afresh; the share reached is the documented one."""
    model = models[sex]
    real = survey_keys(ansur2_survey(sex), weight=False)
    pick = np.random.default_rng(5).choice(len(real["body_height"]), SUBJECTS, replace=False)
    t = template_targets({k: v[pick] for k, v in real.items()},
                         model.measurer.as_dict(model.measurer.values), sex)
    f = fit(model, t.requested, best_effort=True, predicted=t.predicted)
    assert f.converged.mean() >= REACH[sex]
    ok = np.nonzero(f.converged)[0]
    bodies = deform(model, f.params[ok], normals=False)
    measured = model.measurer.measure(bodies.positions, bodies.joints)
    requested = [KEYS.index(k) for k in t.requested]
    err = np.abs(measured[:, requested] - f.target[ok][:, requested])
    assert err.max() <= ACCURACY_MM
    # knee girth and scye, which ANSUR II has not, follow the template's proportions
    derived = [KEYS.index(k) for k in t.predicted]
    assert set(t.predicted) == {"knee_girth", "scye_length"}
    assert np.abs(measured[:, derived] - f.target[ok][:, derived]).max() <= ACCURACY_MM


@needs_ansur
def test_crotch_curves_give_way_where_they_contradict_the_rise(models):
    """ANSUR II men asked for a front crotch curve 10 mm shorter than their crotch-to-waist
    rise, which no body has: best effort keeps every other key within 1 mm and says why the
    curve is off (the old compromise, in log measurements, missed other keys by up to 34 mm)."""
    model = models["male"]
    real = survey_keys(ansur2_survey("male"), weight=False)
    pick = np.random.default_rng(7).choice(len(real["body_height"]), 6, replace=False)
    t = to_template({k: v[pick] for k, v in real.items()},
                    model.measurer.as_dict(model.measurer.values), survey_means("male"))
    t["front_lower_torso"] = t["waist_height"] - t["inside_leg"] - 10.0
    f = fit(model, t, best_effort=True)
    front = KEYS.index("front_lower_torso")
    others = [j for j, k in enumerate(KEYS) if k not in ("front_lower_torso", "back_lower_torso")]
    assert np.abs(f.residual[:, others]).max() <= ACCURACY_MM
    assert (f.residual[:, front] > 10.0).all()
    assert all("front crotch curve spans at least the rise" in w["front_lower_torso"]
               for w in f.why)


@needs_ansur
def test_an_ansur_subject_by_id():
    survey = ansur2_survey("female")
    sid, col = str(survey.ids[3]), survey.columns
    t = ansur2_subject("female", sid)
    assert t["body_height"] == col["stature"][3]
    assert t["front_lower_torso"] == (col["crotchlengthomphalion"][3]
                                      - col["crotchlengthposterioromphalion"][3])
    assert "weight_kg" not in t
    assert "knee_girth" not in t and "scye_length" not in t      # no ANSUR II variable
    with pytest.raises(Exception, match="no subject with SubjectId"):
        ansur2_subject("female", "no-such-id")


def test_a_subset_changes_only_what_it_asks_for(models):
    model = models["female"]
    f = fit(model, {"waist_girth": 780.0, "hip_girth": 990.0, "inside_leg": 790.0})
    b = deform(model, f.params, normals=False)
    got = model.measurer.measure(b.positions, b.joints)[0]
    want = model.measurer.values.copy()
    want[[KEYS.index("waist_girth"), KEYS.index("hip_girth"), KEYS.index("inside_leg")]] = (
        780.0, 990.0, 790.0)
    assert np.abs(got - want).max() <= ACCURACY_MM
    assert f.requested.sum() == 3


def test_every_key_has_a_multiplier_that_moves_it(models):
    """The template Jacobian (log measurement over log multiplier) has a diagonal and full
    rank: no key is left without a parameter, none is a copy of another. The smallest entry is
    the waist height's: the crotch depth moves it through the skeleton's waist, 27% of the way
    from the hip joints to the neck, and so by 0.27 of the hip joints' climb over the crotch
    (while the rise from the crotch to the waist grows by 0.73 of it)."""
    for model in models.values():
        j = template_jacobian(model)
        diag = dict(zip(KEYS, np.abs(np.diag(j)), strict=True))
        assert diag.pop("waist_height") > 0.02
        assert min(diag.values()) > 0.05
        assert np.linalg.matrix_rank(j) == len(KEYS)
        assert np.linalg.cond(j) < 1e3


def test_many_bodies_fit_as_each_would_alone(models):
    model = models["female"]
    waist = np.array([720.0, 860.0, 1000.0])
    height = np.array([1550.0, 1650.0, 1720.0])
    together = fit(model, {"waist_girth": waist, "body_height": height})
    for i in range(3):
        alone = fit(model, {"waist_girth": waist[i], "body_height": height[i]})
        assert np.abs(alone.achieved[0] - together.achieved[i]).max() <= ACCURACY_MM
        assert np.abs(alone.params[0] - together.params[i]).max() < 1e-2


def test_the_curvature_start_changes_nothing_but_time(models):
    """From CURVATURE_BODIES bodies on, first guesses and Jacobians come from the mean body's
    curvature: the bodies found are those found without it (fitted in smaller batches)."""
    model = models["male"]
    rng = np.random.default_rng(2)
    n = CURVATURE_BODIES + 20
    keys = ["waist_girth", "hip_girth", "chest_girth", "thigh_girth", "upper_arm_girth"]
    base = model.measurer.values[[KEYS.index(k) for k in keys]]
    targets = {k: b * rng.uniform(0.9, 1.1, n) for k, b in zip(keys, base, strict=True)}
    together = fit(model, targets)
    half = n // 2
    apart = [fit(model, {k: v[sl] for k, v in targets.items()})
             for sl in (slice(0, half), slice(half, n))]
    assert together.converged.all()
    achieved = np.concatenate([a.achieved for a in apart])
    assert np.abs(achieved - together.achieved).max() <= 2 * TOL_MM


def test_the_quadratic_guess_survives_a_singular_jacobian(models):
    """A template whose keys cannot all be set independently has a singular Jacobian: the
    quadratic model's Newton falls back to the least-squares step instead of failing."""
    curve = _Curvature.__new__(_Curvature)
    k = len(KEYS)
    curve.start, curve.f0 = np.zeros((1, k)), np.zeros(k)
    curve.j0 = np.eye(k)
    curve.j0[1] = curve.j0[0]                       # two keys moved by one multiplier alone
    curve.hess = np.zeros((k, k, k))
    goal = np.full((3, k), 0.01)
    x = curve.guess(goal, np.zeros((3, k)))
    assert np.isfinite(x).all() and np.allclose(x[:, 2:], 0.01)


def test_bad_targets_are_named(models):
    model = models["female"]
    with pytest.raises(FitError, match="'waist'.*keys: ankle_girth") as e:
        fit(model, {"waist": 800.0})
    assert e.value.keys == ("waist",)
    with pytest.raises(FitError, match="hip_girth: body 1") as e:
        fit(model, {"hip_girth": [1000.0, np.nan], "waist_girth": [800.0, 810.0]})
    assert e.value.keys == ("hip_girth",)
    with pytest.raises(FitError, match="waist_girth: body 0"):
        fit(model, {"waist_girth": -5.0})
    with pytest.raises(FitError, match="disagree in length"):
        fit(model, {"waist_girth": [800.0, 810.0], "hip_girth": [1000.0, 1010.0, 990.0]})


def test_contradictions_are_named_and_best_effort_answers_them(models):
    """Requested keys that contradict one another are refused before fitting; a key not asked
    for never is: the template's own waist height held under an inside leg of 1,000 mm makes a
    body the fit cannot reach, and it says why, but the same inside leg with the other keys
    the survey's prediction for it is reached."""
    model = models["female"]
    f = fit(model, {"inside_leg": 1000.0}, best_effort=True)
    assert any("crotch must lie below the waist" in w for w in f.why[0].values())
    t = template_targets({"inside_leg": 1000.0},
                         model.measurer.as_dict(model.measurer.values), "female")
    f = fit(model, t.requested, predicted=t.predicted)
    assert f.converged[0] and abs(f.residual[0, KEYS.index("inside_leg")]) <= ACCURACY_MM
    with pytest.raises(FitError, match="inside_leg, waist_height"):
        fit(model, {"inside_leg": 900.0, "waist_height": 880.0})
    f = fit(model, {"inside_leg": 900.0, "waist_height": 880.0}, best_effort=True)
    assert not f.converged[0]
    assert f.residual[0, KEYS.index("inside_leg")] != pytest.approx(0.0, abs=ACCURACY_MM)
    assert "crotch must lie below the waist" in f.why[0]["inside_leg"]


def test_multipliers_at_their_bounds_are_measured(models):
    """exp(log(10)) rounds past 10: the solver's bodies at a bound stay within it."""
    ev = _Proxies(models["male"], np.float64)
    for bound in _BOUNDS:
        assert np.isfinite(_measure(ev, np.log(bound)[None])).all()


def test_a_multiplier_outside_its_range_is_named(models):
    """A waist of 50 m needs a waist multiplier far beyond 10 (the paper's range): an error
    naming the key and the range, and with best effort the nearest body and its residual."""
    model = models["female"]
    with pytest.raises(FitError, match=r"waist_girth: body 0, target 50000.0 mm .* needs its "
                                       r"multiplier \(waist_girth\) near .*outside "
                                       r"\[0\.1, 10\.0\]") as e:
        fit(model, {"waist_girth": 50000.0})
    assert e.value.keys == ("waist_girth",)
    f = fit(model, {"waist_girth": 50000.0}, best_effort=True)
    assert not f.converged[0]
    assert re.fullmatch(r"needs its multiplier \(waist_girth\) near \S+ \(to first order\), "
                        r"outside \[0\.1, 10\]", f.why[0]["waist_girth"])
    assert np.argmax(f.params[0]) == PARAM_ID[KEY_PARAM["waist_girth"]]
    assert ((f.params >= 0.1) & (f.params <= 10.0)).all()
    assert f.residual[0, KEYS.index("waist_girth")] < -ACCURACY_MM
    m = f.measurements(0)["waist_girth"]
    assert m["error"] == pytest.approx(m["achieved"] - m["target"]) and m["requested"]
