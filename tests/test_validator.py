"""Files we write pass the Khronos glTF-Validator with no errors.

Needs Node.js and the npm package gltf-validator in .venv/node (make setup installs it when
npm is there); skips with a reason otherwise.
"""

import json
import os
import shutil
import subprocess
import warnings
from pathlib import Path

import pytest

from conftest import MODELS, MODELS_MISSING
from crowd.exchange import gltf_io

ROOT = Path(__file__).resolve().parents[1]
NODE_MODULES = ROOT / ".venv" / "node" / "node_modules"
pytestmark = pytest.mark.skipif(
    shutil.which("node") is None or not (NODE_MODULES / "gltf-validator").is_dir(),
    reason="needs node and gltf-validator in .venv/node (make setup installs them)")


def validate(path: Path) -> dict:
    res = subprocess.run(["node", str(ROOT / "tools" / "validate_gltf.cjs"), str(path)],
                         env=dict(os.environ, NODE_PATH=str(NODE_MODULES)),
                         capture_output=True, text=True, check=True, timeout=120)
    return json.loads(res.stdout)


def errors(report: dict) -> list[str]:
    return [f"{m['code']} at {m.get('pointer')}: {m['message']}"
            for m in report["issues"]["messages"] if m["severity"] == 0]


@pytest.mark.skipif(not MODELS.is_dir(), reason=MODELS_MISSING)
@pytest.mark.parametrize("rel", ["khronos/SimpleSkin.gltf", "khronos/CesiumMan.glb",
                                 "khronos/RiggedFigure.glb", "makehuman/makehuman_female.glb"])
def test_saved_sample_models_validate(rel, tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tpl = gltf_io.load(MODELS / rel)
    out = tmp_path / "out.glb"
    gltf_io.save(tpl, out)
    report = validate(out)
    assert report["issues"]["numErrors"] == 0, errors(report)


@pytest.mark.parametrize("name", ["mannequin_female.glb", "mannequin_male_tpose.glb"])
def test_shipped_mannequins_validate(name):
    from crowd.exchange.resources import scenes_dir

    report = validate(scenes_dir() / name)
    assert report["issues"]["numErrors"] == 0, errors(report)


def test_cli_mannequin_output_validates(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "m.glb"
    subprocess.run([sys.executable, "-m", "crowd.app.cli", "mannequin", "--sex", "male", "--pose",
                    "t", "--out", str(out)], check=True, capture_output=True, timeout=600)
    report = validate(out)
    assert report["issues"]["numErrors"] == 0, errors(report)
    t = gltf_io.load(out)
    assert t.extras["sex"] == "male" and t.extras["pose"] == "t"
