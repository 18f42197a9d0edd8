"""A tiny end-to-end pipeline: behaviour policy, data, CPC, predictor, TD3+BC, evaluation."""
import dataclasses
import json

import jax
import numpy as np
import pytest

from cospa_core.checkpoint import load_checkpoint
from cospa_core.configs import default_config
from cospa_core.pipeline import context_windows, fit_and_evaluate, generate_deployments
from cospa_core.report import write_run
from cospa_core.tasks import TASKS


@pytest.fixture(scope='module')
def tiny_run():
    task = TASKS['goal1d']
    config = default_config('goal1d', 'tiny')
    deployments, _, _ = generate_deployments(task, config, jax.random.key(0), progress=False)
    results = fit_and_evaluate(task, deployments, config, ('cospa', 'blind', 'oracle'),
                               jax.random.key(1), progress=False)
    return task, config, deployments, results


def test_generated_deployments_have_the_schedules_z(tiny_run):
    task, config, deployments, _ = tiny_run
    assert deployments.shape == (config.n_deployments, task.episodes_per_deployment, task.horizon)
    assert np.array_equal(deployments.hidden[0], [-1, 1] * 5)
    assert np.all(np.abs(deployments.action) <= task.max_action + 1e-7)
    # next_obs of step t is obs of step t+1
    assert np.allclose(deployments.next_obs[:, :, :-1], deployments.obs[:, :, 1:])


def test_pipeline_scores_every_method_and_oracle_beats_blind(tiny_run):
    _, config, _, results = tiny_run
    for name in ('cospa', 'blind', 'oracle'):
        assert results[name].open_loop.shape == (config.seeds,)
        assert np.isfinite(results[name].open_loop).all()
        assert results[name].curve_returns.shape[1] == config.seeds
    assert results['cospa'].closed_loop.shape == (config.seeds,)
    # Knowing the goal helps even with a tiny budget: Oracle above Blind on 1D-Goal.
    assert results['oracle'].open_loop.mean() > results['blind'].open_loop.mean()


def test_context_windows_are_the_previous_episodes():
    latents = np.arange(2 * 8, dtype=np.float32).reshape(2, 8, 1)
    windows = np.asarray(context_windows(latents, 3))
    assert windows.shape == (2, 5, 3, 1)
    assert np.array_equal(windows[0, 0, :, 0], [0, 1, 2])     # episode 3 sees 0, 1, 2
    assert np.array_equal(windows[1, -1, :, 0], [12, 13, 14])  # episode 7 sees 4, 5, 6


def test_results_folder_has_metrics_plots_and_loadable_checkpoints(tiny_run, tmp_path):
    task, config, deployments, results = tiny_run
    metrics = write_run(tmp_path, task, results, config)
    saved = json.loads((tmp_path / 'metrics.json').read_text())
    assert saved['methods']['oracle']['open_loop']['seeds'] == config.seeds
    assert metrics['methods']['cospa']['closed_loop']['seeds'] == config.seeds
    for png in ('learning_curves.png', 'latents.png', 'predicted_vs_inferred.png'):
        assert (tmp_path / png).read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    trees, meta = load_checkpoint(tmp_path / 'checkpoints' / 'cospa',
                                  expect={'task': 'goal1d', 'method': 'cospa'})
    assert {'actor', 'cpc', 'predictor', 'state_norm'} <= set(trees)
    assert meta['joint_names'] == ['x']


def test_oracle_requires_recorded_z(tiny_run):
    task, config, deployments, _ = tiny_run
    unknown = deployments._replace(hidden=np.full_like(deployments.hidden, np.nan))
    with pytest.raises(ValueError, match='true hidden parameter'):
        fit_and_evaluate(task, unknown, dataclasses.replace(config, seeds=1), ('oracle',),
                         progress=False)
