"""Fixtures shared by the tests; plain helper functions are in tests/helpers.py."""
from __future__ import annotations

from pathlib import Path

import pytest
from helpers import make_archive, small_task

from cospa_core.tasks import TASKS


@pytest.fixture
def private_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Archive caches under the test's tmp_path: no test sees another's cache entries."""
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path / 'cache'))


@pytest.fixture(scope='module')
def good(tmp_path_factory: pytest.TempPathFactory):
    """(path, arrays) of a clean archive of three small goal2d deployments (the `TASK` of the
    bad-bag tests), which those tests damage copies of."""
    path = tmp_path_factory.mktemp('good') / 'archive'
    return path, make_archive(path, small_task(TASKS['goal2d']), n=3)
