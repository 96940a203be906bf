"""The anticipax pytest plugin (registered by installing anticipax): fixtures for users' own
tests. ``anticipax_default`` is ``(character, clip)``, the embedded DeepMimic humanoid3d and its
walk (session-scoped, loaded once); ``anticipax_character`` and ``anticipax_clip`` are its parts.
The assertion helpers are in :mod:`anticipax.testing`."""

import pytest

from .data import load_default


@pytest.fixture(scope="session")
def anticipax_default():
    return load_default()


@pytest.fixture(scope="session")
def anticipax_character(anticipax_default):
    return anticipax_default[0]


@pytest.fixture(scope="session")
def anticipax_clip(anticipax_default):
    return anticipax_default[1]
