"""Fixtures shared by the tests; plain helper functions are in tests/helpers.py."""
from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

# One XLA compilation cache for the whole run, set before JAX is imported: the tests, and the
# CLI and node processes they start, compile many of the same small programs. The first pytest
# process makes it and xdist's workers inherit it; each run starts empty, so no test depends
# on an earlier run.
if 'COSPA_TEST_XLA_CACHE' not in os.environ:
    os.environ['COSPA_TEST_XLA_CACHE'] = tempfile.mkdtemp(prefix='cospa-test-xla-')
    atexit.register(shutil.rmtree, os.environ['COSPA_TEST_XLA_CACHE'], ignore_errors=True)
os.environ['JAX_COMPILATION_CACHE_DIR'] = os.environ['COSPA_TEST_XLA_CACHE']
os.environ['JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS'] = '0.2'
# XLA's CPU backend at its lowest optimisation level, here only: the suite compiles hundreds of
# small programs and runs each briefly, so compiling is most of its time (tests/test_td3bc.py
# and test_cpc.py took 167 s against 238 s, side by side on the same machine). The product
# keeps XLA's default, and the end-to-end test runs it so (helpers.product_env): its first
# deployment's return fell below the behaviour's at the lowest level.
if 'COSPA_PRODUCT_XLA_FLAGS' not in os.environ:  # the first pytest process; workers inherit
    os.environ['COSPA_PRODUCT_XLA_FLAGS'] = os.environ.get('XLA_FLAGS', '')
    os.environ['XLA_FLAGS'] = ' '.join(filter(None, (os.environ['COSPA_PRODUCT_XLA_FLAGS'],
                                                     '--xla_backend_optimization_level=0')))

import pytest  # noqa: E402
from helpers import make_archive, small_task  # noqa: E402

from cospa_core.tasks.registry import TASKS  # noqa: E402

LONGEST_FIRST = ('test_end_to_end.py',)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The end-to-end test (minutes) first: with `-n 2 --dist loadfile` it runs beside the
    rest of the suite instead of after it."""
    items.sort(key=lambda item: item.path.name not in LONGEST_FIRST)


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


@pytest.fixture(scope='session')
def short_goal1d():
    """(task, config, deployments): 30 goal1d deployments of 20-step episodes, recorded with z
    by the tiny behaviour policy; the trainer tests write them as bags, with z or without."""
    import dataclasses

    import jax

    from cospa_core.training.configs import default_config
    from cospa_core.training.generate import generate_deployments

    task = dataclasses.replace(TASKS['goal1d'], horizon=20)
    config = dataclasses.replace(default_config(task, 'tiny'), n_deployments=30, seeds=1)
    deployments, _, _ = generate_deployments(task, config, jax.random.key(5), progress=False)
    return task, config, deployments


@pytest.fixture(scope='session')
def tiny_goal1d_cospa(tmp_path_factory: pytest.TempPathFactory):
    """A one-seed COSPA checkpoint at the tiny budget on 40 random-command goal1d deployments,
    no z recorded (the policy node's backend and code-only tests)."""
    import jax
    import numpy as np

    from cospa_core.policy.deployed import save_policy_checkpoint
    from cospa_core.sim.point_mass import rollout
    from cospa_core.tasks.schedules import sample_hidden_parameters
    from cospa_core.training.configs import default_config
    from cospa_core.training.pipeline import fit

    task = TASKS['goal1d']
    config = default_config(task, 'tiny', n_deployments=40, seeds=1)
    hidden = sample_hidden_parameters(jax.random.key(1), task.schedule, 40,
                                      task.episodes_per_deployment, False)

    def act(obs: jax.Array, episode_input: jax.Array, key: jax.Array) -> jax.Array:
        return jax.random.uniform(key, (task.act_dim,), minval=-task.max_action,
                                  maxval=task.max_action)
    d = rollout(task, act, jax.random.key(2), np.asarray(hidden, np.float32)).to_numpy()
    d = d._replace(hidden=np.full_like(d.hidden, np.nan))
    results, _ = fit(task, d, config, ('cospa',), jax.random.key(0), progress=False)
    return save_policy_checkpoint(tmp_path_factory.mktemp('policy') / 'cospa', task, config,
                                  results['cospa'], [0])
