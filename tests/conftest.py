"""Fixtures shared by the tests; plain helper functions are in tests/helpers.py."""
from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture
def private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Archive caches under the test's tmp_path: no test sees another's cache entries."""
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'cache'))
