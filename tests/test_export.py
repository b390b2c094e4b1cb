"""Avatar export (crowd.sizing.export, `crowd fit`): the rigged .glb and its report, the ANSUR II
shortcut, never overwriting the template, nothing written on failure, the Khronos validator,
and root motion that keeps the stance foot planted on longer legs."""

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from conftest import SHARED
from crowd.analysis.landmarks import KEYS
from crowd.app.cli import main
from crowd.exchange import gltf_io
from crowd.exchange.resources import default_template_path
from crowd.motion.skinning import pose_template
from crowd.sizing import anthropometry
from crowd.sizing.body import PARAM_ID, PARAMS, build_model
from crowd.sizing.export import avatar, stance_slide

ROOT = Path(__file__).resolve().parents[1]
NODE_MODULES = ROOT / ".venv" / "node" / "node_modules"
TARGETS = {"waist_girth": 780.0, "hip_girth": 990.0, "inside_leg": 790.0}


@pytest.fixture(scope="module")
def female():
    tpl = gltf_io.load(default_template_path("female"))
    return tpl, build_model(tpl)


@pytest.fixture
def template(tmp_path) -> Path:
    path = tmp_path / "template.glb"
    shutil.copyfile(default_template_path("female"), path)
    return path


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """`crowd fit` run once: the template, targets, avatar and report paths, exit code."""
    d = tmp_path_factory.mktemp("fit")
    tpl = d / "template.glb"
    shutil.copyfile(default_template_path("female"), tpl)
    targets = d / "targets.json"
    targets.write_text(json.dumps(TARGETS))
    out, report = d / "avatar.glb", d / "report.json"
    rc = main(["fit", str(tpl), "--targets", str(targets), "--out", str(out),
               "--report", str(report)])
    return tpl, out, report, rc


def test_crowd_fit_writes_the_avatar_and_its_report(written, female, capsys):
    tpl_path, out, report, rc = written
    assert rc == 0
    doc = json.loads(report.read_text())
    meas = doc["measurements"]
    assert list(meas) == list(KEYS)
    for k, want in TARGETS.items():
        m = meas[k]
        assert m["target"] == want and m["requested"]
        assert abs(m["error"]) <= 1.0 and m["error"] == pytest.approx(m["achieved"] - want,
                                                                      abs=2e-3)
    assert doc["converged"] and doc["max_error_mm"] <= 1.0
    assert set(doc["params"]) == set(PARAMS)
    # achieved is what `crowd measure` finds on the written file, knowing nothing of the fit
    tpl, model = female
    body = gltf_io.load(out)
    assert main(["measure", str(out), "--json"]) == 0
    fresh = json.loads(capsys.readouterr().out)["measurements"]
    for k in KEYS:
        assert meas[k]["achieved"] == pytest.approx(fresh[k], abs=0.006)
    assert doc["measured"].startswith("afresh on")
    held = [k for k in KEYS if k not in TARGETS]
    assert max(abs(meas[k]["error"]) for k in held) <= 1.0
    # a rigged, animated copy of the template: same skin, new skeleton
    assert body.num_vertices == tpl.num_vertices and body.num_joints == tpl.num_joints
    assert np.array_equal(body.triangles, tpl.triangles)
    assert np.array_equal(body.joints, tpl.joints)
    assert np.allclose(body.weights, tpl.weights)
    assert [c.name for c in body.clips] == [c.name for c in tpl.clips]
    assert not np.allclose(body.node_translations, tpl.node_translations)
    assert not np.allclose(body.inverse_bind, tpl.inverse_bind)
    rho = body.extras["leg_ratio"]
    stride = tpl.extras["clips"]["walk"]["stride_m"]
    assert body.extras["clips"]["walk"]["stride_m"] == pytest.approx(rho * stride, abs=1e-5)
    # its bind pose skins to itself, and the walk keeps its feet on the floor
    rest = pose_template(body, None, np.zeros(1))
    assert np.abs(rest.positions[0] - body.positions).max() < 1e-5
    walk = pose_template(body, "walk", np.linspace(0.0, 1.1, 23, endpoint=False))
    lowest = walk.positions[..., 1].min(axis=1)
    assert -0.01 < lowest.min() < 0.01
    assert Path(tpl_path).read_bytes() == default_template_path("female").read_bytes()


@pytest.mark.skipif(shutil.which("node") is None
                    or not (NODE_MODULES / "gltf-validator").is_dir(),
                    reason="needs node and gltf-validator in .venv/node (make setup installs them)")
def test_the_avatar_passes_the_khronos_validator(written):
    out = written[1]
    res = subprocess.run(["node", str(ROOT / "tools" / "validate_gltf.cjs"), str(out)],
                         env=dict(os.environ, NODE_PATH=str(NODE_MODULES)),
                         capture_output=True, text=True, check=True, timeout=120)
    report = json.loads(res.stdout)
    errors = [f"{m['code']} at {m.get('pointer')}: {m['message']}"
              for m in report["issues"]["messages"] if m["severity"] == 0]
    assert report["issues"]["numErrors"] == 0, errors


def test_the_template_is_never_overwritten(template, tmp_path, capsys):
    before = template.read_bytes()
    targets = tmp_path / "t.json"
    targets.write_text(json.dumps(TARGETS))
    alias = tmp_path / "sub" / ".." / "template.glb"
    (tmp_path / "sub").mkdir()
    rc = main(["fit", str(template), "--targets", str(targets), "--out", str(alias)])
    assert rc == 2
    assert "is the template itself; refusing to overwrite it" in capsys.readouterr().err
    rc = main(["fit", str(template), "--targets", str(targets), "--out",
               str(tmp_path / "a.glb"), "--report", str(template)])
    assert rc == 2 and template.read_bytes() == before
    assert not (tmp_path / "a.glb").exists()


def test_bad_targets_fail_clearly_and_write_nothing(template, tmp_path, capsys):
    out = tmp_path / "avatar.glb"
    bad = tmp_path / "bad.json"
    for doc, says in (({"inside_leg": 1000.0, "waist_height": 990.0},
                       "contradictory targets inside_leg"),
                      ({"waist": 800}, "unknown measurement key(s) 'waist'"),
                      ({"waist_girth": "wide"}, "waist_girth: expected a number of mm"),
                      ([1, 2], "expected a JSON object")):
        bad.write_text(json.dumps(doc))
        assert main(["fit", str(template), "--targets", str(bad), "--out", str(out)]) == 2
        assert says in capsys.readouterr().err
        assert not out.exists()
    assert main(["fit", str(template), "--targets", str(tmp_path / "none.json"), "--out",
                 str(out)]) == 2
    assert "targets file not found" in capsys.readouterr().err
    # --best-effort writes the nearest body and says what it missed
    bad.write_text(json.dumps({"inside_leg": 900.0, "waist_height": 880.0}))
    report = tmp_path / "r.json"
    assert main(["fit", str(template), "--targets", str(bad), "--out", str(out), "--report",
                 str(report), "--best-effort"]) == 0
    assert "crotch must lie below the waist" in capsys.readouterr().err
    doc = json.loads(report.read_text())
    assert not doc["converged"] and doc["max_error_mm"] > 1.0
    assert "crotch must lie below the waist" in doc["measurements"]["inside_leg"]["why"]
    assert out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


@pytest.mark.skipif(not (SHARED / "data" / "ansur2").is_dir(),
                    reason="../shared/data/ansur2 not present (ANSUR II CSVs)")
def test_an_ansur_subject_as_targets(template, female, tmp_path, capsys, monkeypatch):
    survey = anthropometry.ansur2_survey("female")
    sid = str(survey.ids[0])
    out, report = tmp_path / "a.glb", tmp_path / "r.json"
    rc = main(["fit", str(template), "--targets", f"ansur2:female:{sid}", "--out", str(out),
               "--report", str(report), "--best-effort"])
    assert rc == 0
    doc = json.loads(report.read_text())
    meas = doc["measurements"]
    assert meas["body_height"]["target"] == survey.columns["stature"][0]
    assert meas["body_height"]["survey"] == meas["body_height"]["target"]   # as ANSUR tapes it
    assert meas["body_height"]["source"] == "requested"
    assert meas["knee_girth"]["source"] == "predicted"     # no ANSUR II variable
    # The back crotch curve goes to the template as the subject's rise plus their excess over
    # it in proportion to the survey's mean excess; the report keeps the subject's own
    # posterior crotch length beside it.
    own = survey.columns["crotchlengthposterioromphalion"][0]
    assert meas["back_lower_torso"]["survey"] == own
    base = female[1].measurer.as_dict(female[1].measurer.values)
    mean = anthropometry.survey_means("female")

    def rise(m):
        return m["waist_height"] - m["inside_leg"]

    theirs = survey.columns["waistheightomphalion"][0] - survey.columns["crotchheight"][0]
    want = theirs + (base["back_lower_torso"] - rise(base)) / (
        mean["back_lower_torso"] - rise(mean)) * (own - theirs)
    assert meas["back_lower_torso"]["target"] == pytest.approx(want, abs=1e-3)
    assert main(["fit", str(template), "--targets", "ansur2:female:nobody", "--out",
                 str(out)]) == 2
    assert "no subject with SubjectId 'nobody'" in capsys.readouterr().err
    monkeypatch.setattr(anthropometry, "ANSUR2_DIR", tmp_path / "missing")
    assert main(["fit", str(template), "--targets", f"ansur2:female:{sid}", "--out",
                 str(out)]) == 2
    assert "ANSUR II data not found" in capsys.readouterr().err


def test_root_motion_scaling_keeps_the_stance_foot_planted(female):
    """Legs 10 % longer, same joint rotations: scaling the root's travel by the leg ratio keeps
    the stance foot on a path similar to the template's; without it the foot skates."""
    _, model = female
    p = np.ones(len(PARAMS))
    p[PARAM_ID["calf_length"]] = p[PARAM_ID["thigh_length"]] = 1.1
    scaled = avatar(model, p)
    rho = scaled.extras["leg_ratio"]
    with_it = stance_slide(model, scaled, leg_ratio=rho)
    without = stance_slide(model, avatar(model, p, root_motion=False), leg_ratio=rho)
    print(f"\nlegs +10 % (leg ratio {rho:.4f}): stance-foot slide {with_it.slide_mm.max():.1f} mm "
          f"with root motion scaled, {without.slide_mm.max():.1f} mm without; the template's "
          f"own sole moves {with_it.clip_mm.max():.1f} mm over its {with_it.stance_s[0]:.2f} s "
          "stance")
    assert with_it.slide_mm.max() < 0.2 * without.slide_mm.max()
    assert without.slide_mm.max() > 20.0
    assert stance_slide(model, model.template).slide_mm.max() == 0.0


MAKEHUMAN_FEMALE = SHARED / "models" / "makehuman" / "makehuman_female.glb"


@pytest.mark.parametrize("template_path,girths,lengths", [
    (ROOT / "scenes" / "mannequin_male.glb", 0.92, 0.96),
    (ROOT / "scenes" / "mannequin_female.glb", 1.08, 1.04),
    (MAKEHUMAN_FEMALE, 1.08, 1.04),
], ids=["male-thinner", "female-larger", "makehuman-female-larger"])
def test_a_written_avatar_measures_what_its_report_says(template_path, girths, lengths,
                                                         tmp_path, capsys):
    """The promise, checked as an outsider would: every girth scaled and the heights and arm
    lengths too (the rest held), written by `crowd fit`, then measured by `crowd measure` on
    the file, which knows nothing of the fit: every key within 1 mm of the report (the
    makehuman body needs ../shared). These were 4-41 mm apart when the fit measured with the
    template's frozen slices."""
    if not template_path.exists():
        pytest.skip(f"{template_path} not present (../shared/models/makehuman)")
    assert main(["measure", str(template_path), "--json"]) == 0
    base = json.loads(capsys.readouterr().out)["measurements"]
    targets = {k: v * girths for k, v in base.items() if k.endswith("_girth")}
    targets |= {k: base[k] * lengths for k in ("inside_leg", "body_height", "forearm_length",
                                               "upper_arm_length")}
    spec, out, report = tmp_path / "t.json", tmp_path / "a.glb", tmp_path / "r.json"
    spec.write_text(json.dumps({"terms": "template", **targets}))
    assert main(["fit", str(template_path), "--targets", str(spec), "--out", str(out),
                 "--report", str(report)]) == 0
    capsys.readouterr()
    doc = json.loads(report.read_text())
    assert main(["measure", str(out), "--json"]) == 0
    fresh = json.loads(capsys.readouterr().out)["measurements"]
    for k in KEYS:
        assert abs(fresh[k] - doc["measurements"][k]["achieved"]) <= 0.01, k
        if k in targets:
            assert abs(fresh[k] - targets[k]) <= 1.0, k


def test_a_partial_request_gives_a_plausible_person(template, tmp_path):
    """Only a stature on the female mannequin: every other key is the survey's prediction for
    a woman that tall, inside the survey's central 95% given her stature, and the bones grow
    alike (no neck taking the height, as when the other keys were held at the template's:
    neck 1.41 x). The report says which keys were asked for."""
    spec, out, report = tmp_path / "t.json", tmp_path / "a.glb", tmp_path / "r.json"
    spec.write_text(json.dumps({"body_height": 1700}))
    assert main(["fit", str(template), "--targets", str(spec), "--out", str(out),
                 "--report", str(report)]) == 0
    doc = json.loads(report.read_text())
    meas = doc["measurements"]
    assert [k for k, m in meas.items() if m["requested"]] == ["body_height"]
    assert all(m["source"] == "predicted" for k, m in meas.items() if k != "body_height")
    relative = anthropometry.relative_keys()
    for k, m in meas.items():
        if "survey_95" in m and k not in relative:
            lo, hi = m["survey_95"]
            assert lo <= m["achieved"] <= hi, (k, m)
    lengths = [v for k, v in doc["params"].items() if k.endswith("_length")]
    assert max(lengths) / min(lengths) <= 1.10
    assert doc["sex"] == "female" and abs(meas["body_height"]["error"]) <= 1.0


def test_a_csv_of_people_is_fitted_in_one_batch(template, tmp_path, capsys):
    """`crowd sample`'s CSV (survey terms, each row its own sex) fitted at once: an avatar and
    a report per person, measured afresh, and an index; the relative keys mapped to the
    template as for an ANSUR II subject, so a survey's chest breadth is not taken for the
    template's full chest width."""
    people = tmp_path / "people.csv"
    assert main(["sample", "--count", "3", "--seed", "4", "--out", str(people)]) == 0
    out_dir = tmp_path / "fitted"
    assert main(["fit", str(template), "--targets", str(people), "--out-dir",
                 str(out_dir)]) == 0
    capsys.readouterr()
    rows = (out_dir / "index.csv").read_text().splitlines()
    assert rows[0] == "id,sex,avatar,report,converged,max_error_mm" and len(rows) == 4
    sexes = [r.split(",")[1] for r in (people.read_text().splitlines()[1:])]
    for row, sex in zip(rows[1:], sexes, strict=True):
        pid, got_sex, glb, rep, conv, err = row.split(",")
        doc = json.loads((out_dir / rep).read_text())
        assert got_sex == sex == doc["sex"] and conv == "True" and float(err) <= 1.0
        assert doc["measured"].startswith("afresh on")
        cw = doc["measurements"]["chest_width"]
        assert cw["requested"] and cw["survey"] != cw["target"]
        assert gltf_io.load(out_dir / glb).num_vertices > 0
    assert main(["fit", str(template), "--targets", str(people), "--out",
                 str(tmp_path / "one.glb")]) == 2
    assert "--out-dir" in capsys.readouterr().err


def test_relative_keys_say_which_terms_they_are_in(template, tmp_path, capsys, female):
    """A JSON file with a relative key and no "terms" is refused with the choice named;
    "template" fits the value as given, "survey" maps it to the template."""
    spec, out = tmp_path / "t.json", tmp_path / "a.glb"
    spec.write_text(json.dumps({"chest_width": 300.0}))
    assert main(["fit", str(template), "--targets", str(spec), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert 'chest_width' in err and '"terms": "survey"' in err and '"terms": "template"' in err
    assert not out.exists()
    base = female[1].measurer.as_dict(female[1].measurer.values)
    mean = anthropometry.survey_means("female")
    for terms, want in (("template", 300.0), ("survey", 300.0 * base["chest_width"]
                                              / mean["chest_width"])):
        spec.write_text(json.dumps({"terms": terms, "chest_width": 300.0}))
        report = tmp_path / f"{terms}.json"
        assert main(["fit", str(template), "--targets", str(spec), "--out", str(out),
                     "--report", str(report)]) == 0
        m = json.loads(report.read_text())["measurements"]["chest_width"]
        assert m["target"] == pytest.approx(want, abs=1e-3) and abs(m["error"]) <= 1.0
    spec.write_text(json.dumps({"terms": "theirs", "chest_width": 300.0}))
    assert main(["fit", str(template), "--targets", str(spec), "--out", str(out)]) == 2
    assert "terms: expected one of 'survey', 'template'" in capsys.readouterr().err
