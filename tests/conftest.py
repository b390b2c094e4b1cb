"""Shared test fixtures: where the third-party sample models live.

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
