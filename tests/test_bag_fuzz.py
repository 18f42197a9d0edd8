"""Property: a damaged bag is read exactly as the clean one, or refused naming the bag; never
anything else. benchmarks/bag_fuzz.py runs the same cases by the ten thousand."""
from __future__ import annotations

import shutil

import pytest
from helpers import FUZZ_KINDS, fuzz_clean_archive, fuzz_outcome, mutate_bag, small_task
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from cospa_core.tasks.registry import TASKS
from cospa_ros.bag_format import read_archive

TASK = small_task(TASKS['goal2d'], horizon=8, episodes=4)


@pytest.fixture(scope='module')
def clean(tmp_path_factory):
    path = tmp_path_factory.mktemp('fuzz')
    fuzz_clean_archive(path, TASK)
    return path / 'clean', read_archive(path / 'clean', cache=False, progress=False).deployments


@seed(20260610)
@settings(max_examples=300, deadline=None, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(FUZZ_KINDS), data=st.data())
def test_damaged_bag_is_read_identically_or_refused(clean, tmp_path_factory, kind, data):
    source, deployments = clean
    archive = tmp_path_factory.mktemp('case')
    shutil.copytree(source, archive, dirs_exist_ok=True)
    mutate_bag(archive / 'deployment_00000', kind,
               lambda n: data.draw(st.integers(0, n - 1)) if n > 1 else 0)
    outcome, detail = fuzz_outcome(archive, deployments)
    assert outcome in ('identical', 'refused'), f'{kind}: {outcome}: {detail}'
