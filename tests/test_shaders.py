"""The GLSL loader: version line, sorted defines, includes once, cycles refused, locations."""

import moderngl
import pytest

from crowd.gpu import context, shaders


def write(root, name, text):
    p = root / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(text)


def test_defines_follow_version_sorted(tmp_path):
    write(tmp_path, "a.comp", "#version 430\nvoid main() {}\n")
    src, files = shaders.assemble("a.comp", {"ZETA": 2, "ALPHA": 1.5, "USE_X": True},
                                  root=tmp_path)
    lines = src.splitlines()
    assert lines[0] == "#version 430"
    assert lines[1:4] == ["#define ALPHA 1.5", "#define USE_X 1", "#define ZETA 2"]
    assert files == ["a.comp"]


def test_include_once_and_line_markers(tmp_path):
    write(tmp_path, "common/x.glsl", "float x() { return 1.0; }\n")
    write(tmp_path, "common/y.glsl", '#include "common/x.glsl"\nfloat y() { return x(); }\n')
    write(tmp_path, "a.comp", '#version 430\n#include "common/x.glsl"\n'
                              '#include "common/y.glsl"\nvoid main() {}\n')
    src, files = shaders.assemble("a.comp", root=tmp_path)
    assert src.count("float x()") == 1
    assert files == ["a.comp", "common/x.glsl", "common/y.glsl"]
    assert "#line 1 1" in src and "#line 1 2" in src and "#line 4 0" in src


def test_cycle_refused(tmp_path):
    write(tmp_path, "p.glsl", '#include "q.glsl"\n')
    write(tmp_path, "q.glsl", '#include "p.glsl"\n')
    write(tmp_path, "a.comp", '#version 430\n#include "p.glsl"\n')
    with pytest.raises(shaders.ShaderError, match="cycle: a.comp -> p.glsl -> q.glsl -> p.glsl"):
        shaders.assemble("a.comp", root=tmp_path)


def test_missing_version_and_missing_include(tmp_path):
    write(tmp_path, "nov.comp", "void main() {}\n")
    with pytest.raises(shaders.ShaderError, match="must start with #version"):
        shaders.assemble("nov.comp", root=tmp_path)
    write(tmp_path, "a.comp", '#version 430\n#include "nope.glsl"\n')
    with pytest.raises(shaders.ShaderError, match="nope.glsl: no such shader file"):
        shaders.assemble("a.comp", root=tmp_path)


def test_include_may_not_escape(tmp_path):
    (tmp_path / "sh").mkdir()
    write(tmp_path, "secret.glsl", "float s;\n")
    write(tmp_path / "sh", "a.comp", '#version 430\n#include "../secret.glsl"\n')
    with pytest.raises(shaders.ShaderError, match="leaves the shaders folder"):
        shaders.assemble("a.comp", root=tmp_path / "sh")


def test_driver_error_points_at_the_included_file(tmp_path, monkeypatch):
    write(tmp_path, "common/bad.glsl", "float ok() { return 1.0; }\nfloat bad() { return nope; }\n")
    write(tmp_path, "bad.comp", '#version 430\nlayout(local_size_x = 1) in;\n'
                                '#include "common/bad.glsl"\nvoid main() {}\n')
    monkeypatch.setattr(shaders, "shaders_dir", lambda: tmp_path)
    ctx = context.headless()
    with pytest.raises(shaders.ShaderError, match=r"common/bad\.glsl:2"):
        shaders.compute(ctx, "bad.comp")


def test_shipped_shaders_compile():
    ctx = context.headless()
    prog = shaders.program(ctx, "mesh.vert", "mesh.frag")
    assert isinstance(prog, moderngl.Program)
    assert shaders.program(ctx, "mesh.vert", "mesh.frag") is prog  # cached
    context.check_gl_error(ctx, "compile")
