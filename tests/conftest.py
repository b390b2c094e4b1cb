"""Shared test fixtures: where the third-party sample models live, and the GL error flag
checked round every test.

The models are not in the repository; they sit in the shared folder beside it (`../shared`),
with their licences in `models/*/ATTRIBUTION.txt`. Tests that need them skip when it is absent.
"""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MODELS = SHARED / "models"
MODELS_MISSING = "../shared/models not present (tests need the third-party sample models)"


@pytest.fixture(scope="session")
def models_dir() -> Path:
    """The sample-model folder (`khronos/`, `makehuman/`); skips the test when it is absent."""
    if not MODELS.is_dir():
        pytest.skip(MODELS_MISSING)
    return MODELS


@pytest.fixture(autouse=True)
def gl_error_flag():
    """Every test starts and ends with the shared headless context's GL error flag clear, as
    moderngl's own tests check it: a pass that sets it (an out-of-range binding a driver only
    flags) fails its own test, not a later one."""
    from crowd.gpu import context

    def flag(when: str) -> None:
        if context.headless.cache_info().currsize:      # only once some test made it
            err = context.headless().error              # reading it clears it
            assert err == "GL_NO_ERROR", f"GL error flag {when} the test: {err}"

    flag("set before")
    yield
    flag("left set by")
