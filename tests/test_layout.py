"""The package's layout: each stage imports only the stages before it (README's Layout).

Reads every module's imports with ast (those inside functions too) and fails on a crossing,
naming the importing module, the imported one and the line.
"""

from __future__ import annotations

import ast
from pathlib import Path

CROWD = Path(__file__).resolve().parents[1] / "crowd"
# The stages in pipeline order; "core" is the modules at the package's top level.
STAGES = ("core", "motion", "exchange", "analysis", "sizing", "mannequin", "view", "scene", "gpu",
          "app")
CORE = {"__init__", "errors", "memory", "template", "transforms", "mesh"}


def _module(path: Path) -> list[str]:
    parts = list(path.relative_to(CROWD.parent).with_suffix("").parts)
    return parts[:-1] if parts[-1] == "__init__" else parts


def _stage(parts: list[str]) -> str:
    """The stage of module crowd.<parts[1:]>."""
    if len(parts) == 1 or parts[1] in CORE:
        return "core"
    return parts[1]


def _imports(path: Path) -> list[tuple[list[str], int]]:
    """(imported module as parts, line) for every crowd import in the file."""
    me = _module(path)
    package = me if path.name == "__init__.py" else me[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[:len(package) - (node.level - 1)]
                target = base + (node.module.split(".") if node.module else [])
            elif node.module and node.module.split(".")[0] == "crowd":
                target = node.module.split(".")
            else:
                continue
            # "from . import x" imports the module x when x is one.
            for alias in node.names:
                sub = target + [alias.name]
                is_module = (CROWD.parent.joinpath(*sub).with_suffix(".py").exists()
                             or CROWD.parent.joinpath(*sub).is_dir())
                out.append((sub if is_module else target, node.lineno))
        elif isinstance(node, ast.Import):
            out += [(a.name.split("."), node.lineno) for a in node.names
                    if a.name.split(".")[0] == "crowd"]
    return out


def test_every_module_is_in_a_stage():
    stray = [str(p.relative_to(CROWD)) for p in CROWD.rglob("*.py")
             if _stage(_module(p)) not in STAGES]
    assert not stray, f"modules outside the stages {STAGES}: {stray}"


def test_each_stage_imports_only_the_stages_before_it():
    crossings = []
    for path in sorted(CROWD.rglob("*.py")):
        mine = STAGES.index(_stage(_module(path)))
        for target, line in _imports(path):
            theirs = _stage(target)
            if theirs in STAGES and STAGES.index(theirs) > mine:
                crossings.append(f"{path.relative_to(CROWD)}:{line} imports "
                                 f"{'.'.join(target)} ({theirs} comes after "
                                 f"{STAGES[mine]})")
    assert not crossings, "\n".join(crossings)


def test_the_check_sees_a_crossing(tmp_path, monkeypatch):
    """A module that imports a later stage, inside a function, is caught."""
    fake = tmp_path / "crowd"
    (fake / "motion").mkdir(parents=True)
    (fake / "gpu").mkdir()
    (fake / "gpu" / "passes.py").write_text("")
    (fake / "motion" / "pose.py").write_text("def f():\n    from ..gpu import passes\n")
    monkeypatch.setattr(__import__(__name__), "CROWD", fake)
    found = _imports(fake / "motion" / "pose.py")
    assert found == [(["crowd", "gpu", "passes"], 2)]
    assert STAGES.index(_stage(found[0][0])) > STAGES.index("motion")
