"""An installed (non-editable) crowd finds its shaders and scenes without the source tree."""

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    pytest.importorskip("hatchling", reason="building the wheel needs hatchling (test extra)")
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(out), str(ROOT)], check=True)
    (whl,) = out.glob("crowd-*.whl")
    return whl


def test_wheel_carries_shaders_and_scenes(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {p.relative_to(ROOT / "shaders").as_posix() for p in (ROOT / "shaders").rglob("*")
               if p.is_file()}
    assert shipped and {f"crowd/shaders/{s}" for s in shipped} <= names
    scenes = {p.name for p in (ROOT / "scenes").glob("*.glb")}
    assert {f"crowd/scenes/{s}" for s in scenes} <= names


def test_installed_package_compiles_its_shaders(wheel, tmp_path):
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                    str(target), str(wheel)], check=True)
    code = ("import crowd.exchange.resources as r, crowd.gpu.shaders as s, crowd.gpu.context as c;"
            "print(r.shaders_dir()); s.program(c.headless(), 'mesh.vert', 'mesh.frag')")
    env = dict(os.environ, PYTHONPATH=str(target))
    res = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, check=True,
                         capture_output=True, text=True)
    assert Path(res.stdout.strip()) == target / "crowd" / "shaders"
