"""Where the files the package ships are: shaders and the default mannequins.

In a source checkout they sit at the repository's top level (`shaders/`, `scenes/`); an
installed wheel carries them inside the package (`crowd/shaders`, `crowd/scenes`, see
pyproject's force-include). The installed copy wins when both exist.
"""

from __future__ import annotations

from pathlib import Path

from ..errors import CrowdError

_PACKAGE = Path(__file__).resolve().parents[1]  # crowd/, this file being crowd/exchange/


def _find(name: str) -> Path:
    for cand in (_PACKAGE / name, _PACKAGE.parent / name):
        if cand.is_dir():
            return cand
    raise CrowdError(f"the package's {name}/ folder is missing (looked in {_PACKAGE} and "
                     f"{_PACKAGE.parent}); reinstall crowd")


def shaders_dir() -> Path:
    return _find("shaders")


def scenes_dir() -> Path:
    return _find("scenes")


def default_template_path(sex: str = "female", pose: str = "a") -> Path:
    """The shipped mannequin file for `sex` ('female' | 'male') bound in `pose` ('a' | 't')."""
    if sex not in ("female", "male") or pose not in ("a", "t"):
        raise ValueError(f"default template: sex must be female|male and pose a|t, "
                         f"got {sex!r}, {pose!r}")
    suffix = "_tpose" if pose == "t" else ""
    return scenes_dir() / f"mannequin_{sex}{suffix}.glb"
