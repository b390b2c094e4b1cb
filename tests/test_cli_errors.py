"""Bad command lines and bad files end in one line on stderr and exit 2, never a traceback, and
write nothing (issue 23, part 1). Each case runs `crowd.app.cli.main(argv)` in-process."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest

from crowd.app import cli
from crowd.exchange import gltf_io

ROOT = Path(__file__).resolve().parents[1]
SCENES = ROOT / "scenes"
FEMALE = SCENES / "mannequin_female.glb"


def _broken_template(out: Path, node: int, field: str, value) -> Path:
    """The female mannequin written to `out` with one node's rest transform replaced in the
    GLB's JSON chunk (so that the bad value reaches our reader as written)."""
    gltf_io.save(gltf_io.load(FEMALE), out)
    data = out.read_bytes()
    # GLB: 12-byte header, then the JSON chunk (length, type, bytes).
    n = int.from_bytes(data[12:16], "little")
    doc = json.loads(data[20:20 + n])
    doc["nodes"][node][field] = value
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    rest = data[20 + n:]
    body = len(text).to_bytes(4, "little") + data[16:20] + text + rest
    total = 12 + len(body)
    out.write_bytes(data[:8] + total.to_bytes(4, "little") + body)
    return out


def _changed_template(out: Path, change) -> Path:
    """The female mannequin saved to `out` after change(template) edits its arrays."""
    tpl = gltf_io.load(FEMALE)
    change(tpl)
    gltf_io.save(tpl, out)
    return out


def _far_vertex(t) -> None:
    t.positions[0] = (3e38, 0.0, 0.0)


def _huge_inverse_bind(t) -> None:
    t.inverse_bind[0, :3, :3] *= 1e30


def _deep(kind: str, depth: int = 100_000) -> str:
    if kind == "json":
        return "[" * depth + "]" * depth
    return "a = " + "[" * depth + "]" * depth + "\n"


def _cases(tmp_path: Path) -> dict[str, list[str]]:
    _broken_template(tmp_path / "zero_scale.glb", 1, "scale", [0.0, 0.0, 0.0])
    _broken_template(tmp_path / "huge.glb", 1, "translation", [1e308, 0.0, 0.0])
    _changed_template(tmp_path / "far.glb", _far_vertex)
    _changed_template(tmp_path / "ibm.glb", _huge_inverse_bind)
    deep_json = tmp_path / "deep.json"
    deep_json.write_text(_deep("json"))
    deep_toml = tmp_path / "deep.toml"
    deep_toml.write_text(_deep("toml"))
    small = (SCENES / "small.toml").read_text()

    def scene(name: str, line: str, instead: str) -> Path:
        """scenes/small.toml with one line changed, beside copies of its mannequins."""
        assert line in small
        (tmp_path / name).write_text(small.replace(line, instead))
        return tmp_path / name

    inf_weights = scene("inf.toml", "weights = [0.5, 0.5]", "weights = [inf, 1.0]")
    far_eye = scene("far_eye.toml", "eye = [0.0, 3.2, 11.0]", "eye = [0.0, 3.2, 1e30]")
    away = scene("away.toml", "target = [0.0, 0.9, 0.0]", "target = [0.0, 0.9, 50.0]")
    nan_phase = scene("nan.toml", 'phase = "random"', "phase = nan")
    passwd = scene("passwd.toml", 'female = "mannequin_female.glb"', 'female = "/etc/passwd"')
    os.mkfifo(tmp_path / "fifo.glb")
    os.mkfifo(tmp_path / "fifo.toml")
    os.mkfifo(tmp_path / "fifo.csv")
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps({"body_height": 1650.0}))
    shutil.copy(FEMALE, tmp_path / "mannequin_female.glb")
    shutil.copy(SCENES / "mannequin_male.glb", tmp_path / "mannequin_male.glb")
    out = tmp_path / "out"
    return {
        "zero scale, measure": ["measure", str(tmp_path / "zero_scale.glb")],
        "zero scale, segment": ["segment", str(tmp_path / "zero_scale.glb"),
                                "--out", str(out / "seg.png")],
        "float32 overflow": ["measure", str(tmp_path / "huge.glb")],
        "vertex at 3e38": ["render", "--template", str(tmp_path / "far.glb"),
                           "--out", str(out / "r.png")],
        "inverse bind x 1e30": ["render", "--template", str(tmp_path / "ibm.glb"),
                                "--out", str(out / "r.png")],
        "endless file": ["measure", "/dev/zero"],
        "a FIFO": ["measure", str(tmp_path / "fifo.glb")],
        "unknown clip": ["render", "--clip", "moonwalk", "--out", str(out / "r.png")],
        "no instances": ["render", "--scene", str(SCENES / "small.toml"), "--instances", "0",
                         "--out", str(out / "c.png")],
        "inf weights": ["render", "--scene", str(inf_weights), "--out", str(out / "c.png")],
        "eye at 1e30": ["render", "--scene", str(far_eye), "--out", str(out / "c.png")],
        "nobody in view": ["render", "--scene", str(away), "--out", str(out / "c.png")],
        "nan phase": ["render", "--scene", str(nan_phase), "--out", str(out / "c.png")],
        "nan time": ["render", "--time", "nan", "--out", str(out / "r.png")],
        "inf time": ["render", "--time", "inf", "--out", str(out / "r.png")],
        "deep targets": ["fit", str(FEMALE), "--targets", str(deep_json),
                         "--out", str(out / "a.glb")],
        "deep roles": ["measure", str(FEMALE), "--roles", str(deep_toml)],
        "deep scene": ["render", "--scene", str(deep_toml), "--out", str(out / "c.png")],
        "negative seed": ["sample", "--count", "3", "--seed", "-1",
                          "--out", str(out / "p.csv")],
        "out under a file": ["sample", "--count", "3", "--out", str(FEMALE) + "/x.csv"],
        "report over the targets": ["fit", str(FEMALE), "--targets", str(targets),
                                    "--out", str(out / "a.glb"), "--report", str(targets)],
        "fit to .gltf": ["fit", str(FEMALE), "--targets", "ansur2:female:10037",
                         "--out", str(out / "a.gltf")],
        "mannequin to .gltf": ["mannequin", "--sex", "female", "--out", str(out / "m.gltf")],
        "zero frames": ["bench", "--instances", "2", "--frames", "0"],
        "scene template not glTF": ["render", "--scene", str(passwd),
                                    "--out", str(out / "c.png")],
        "endless scene": ["render", "--scene", "/dev/zero", "--out", str(out / "c.png")],
        "a FIFO scene": ["render", "--scene", str(tmp_path / "fifo.toml"),
                         "--out", str(out / "c.png")],
        "endless targets": ["fit", str(FEMALE), "--targets", "/dev/zero",
                            "--out", str(out / "a.glb")],
        "a FIFO of targets": ["fit", str(FEMALE), "--targets", str(tmp_path / "fifo.csv"),
                              "--out", str(out / "a.glb")],
        "endless roles": ["measure", str(FEMALE), "--roles", "/dev/zero"],
        "report under a file": ["fit", str(FEMALE), "--targets", str(targets),
                                "--out", str(out / "a.glb"), "--report", str(FEMALE) + "/r.json"],
        "ten million instances": ["render", "--scene", str(SCENES / "small.toml"),
                                  "--instances", "10000000", "--out", str(out / "c.png")],
        "a hundred million samples": ["sample", "--count", "100000000",
                                      "--out", str(out / "p.csv")],
    }


CASE_NAMES = ["zero scale, measure", "zero scale, segment", "float32 overflow",
              "vertex at 3e38", "inverse bind x 1e30", "endless file", "a FIFO", "unknown clip",
              "no instances", "inf weights", "eye at 1e30", "nobody in view", "nan phase",
              "nan time", "inf time",
              "deep targets", "deep roles", "deep scene",
              "negative seed", "out under a file", "report over the targets", "fit to .gltf",
              "mannequin to .gltf",
              "zero frames", "scene template not glTF", "endless scene", "a FIFO scene",
              "endless targets", "a FIFO of targets", "endless roles",
              "report under a file", "ten million instances", "a hundred million samples"]


@pytest.mark.parametrize("case", CASE_NAMES)
def test_a_bad_command_line_exits_2_with_one_line(case, tmp_path, capsys):
    argv = _cases(tmp_path)[case]
    before = {p for p in tmp_path.rglob("*")}
    rc = cli.main(argv)
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (case, rc, err)
    assert "Traceback" not in err
    assert len(lines) == 1 and lines[0].startswith(f"crowd {argv[0]}: error: "), lines
    assert {p for p in tmp_path.rglob("*")} == before, "something was written"


def test_ctrl_c_exits_130_with_one_line(monkeypatch, capsys):
    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "cmd_sample", interrupted)
    assert cli.main(["sample", "--count", "3"]) == 130
    err = capsys.readouterr().err
    assert err.strip() == "crowd sample: interrupted"


def test_gpu_buffers_beyond_this_machine_are_refused(monkeypatch):
    """On a software renderer the crowd's buffers are this machine's memory: a crowd that
    needs more than is available is refused before any buffer is made, with both numbers."""
    import numpy as np

    from crowd import memory
    from crowd.errors import CrowdError
    from crowd.gpu import context
    from crowd.gpu.passes import CrowdGPU
    from crowd.motion.pose import Crowd, bake_clips

    if not context.is_software(context.headless()):
        pytest.skip("GPU buffers are the device's memory, not this machine's")
    tpl = gltf_io.load(FEMALE)
    gpu = CrowdGPU(tpl, bake_clips(tpl, ["walk"]))
    n = 500
    crowd = Crowd(clip=np.zeros(n, int), phase=np.zeros(n), speed=np.ones(n),
                  position=np.zeros((n, 3)), heading=np.zeros(n))
    monkeypatch.setattr(memory, "available_bytes", lambda: 100 << 20)
    with pytest.raises(CrowdError, match=r"500 people of mannequin_female.glb on llvmpipe.* "
                                         r"need about [0-9.]+ GB of memory; this machine has "
                                         r"0\.1 GB available"):
        gpu.set_crowd(crowd)
    monkeypatch.undo()
    gpu.set_crowd(crowd)     # room enough here
    gpu.release()


def test_a_fit_that_cannot_write_its_report_writes_nothing(tmp_path, monkeypatch, capsys):
    """All or nothing: when the report cannot be written after the fit (here: the write
    fails), neither file is left, nor the hidden avatar it was measured as; an existing
    avatar it replaces keeps its mode."""
    from crowd.sizing import export

    targets = tmp_path / "in" / "t.json"
    targets.parent.mkdir()
    targets.write_text(json.dumps({"body_height": 1650.0}))
    tmp_path = tmp_path / "out"
    tmp_path.mkdir()
    out, report = tmp_path / "a.glb", tmp_path / "a.json"
    argv = ["fit", str(FEMALE), "--targets", str(targets), "--out", str(out),
            "--report", str(report)]

    def fail(path, text):
        raise OSError(28, "No space left on device", str(path))

    monkeypatch.setattr(export, "atomic_write_text", fail)
    assert cli.main(argv) == 2
    assert "No space left" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    out.write_bytes(b"old")
    out.chmod(0o600)
    assert cli.main(argv) == 0
    assert out.stat().st_mode & 0o777 == 0o600 and report.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.glb", "a.json"]
    assert gltf_io.load(out).num_vertices > 1000
