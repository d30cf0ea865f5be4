"""Fixtures for the LAM tests (factories live in factories.py)."""

from __future__ import annotations

import pytest

from villax_models.lam import LatentActionModel

from .factories import make_model


@pytest.fixture(scope="module")
def tiny() -> LatentActionModel:
    return make_model()
