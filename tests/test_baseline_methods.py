"""The baselines as methods of the pipeline: trained, scored and checkpointed as COSPA is.

What a belief policy sees while it plays must be what it was trained on; a baseline's run
must give figures for every seed, keep its checkpoint, and be scored again from it alike.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import small_task

from cospa_core.analysis.report import write_run
from cospa_core.baselines import borel, contrabar
from cospa_core.baselines import fitting as baselines
from cospa_core.deployments import Normalizer, transition_features
from cospa_core.methods import BASELINES, WITHIN_EPISODE
from cospa_core.policy.checkpoint import CheckpointError, load_checkpoint
from cospa_core.policy.deployed import config_from_dict, load_policy
from cospa_core.sim.point_mass import belief_rollout, rollout
from cospa_core.tasks.registry import TASKS
from cospa_core.tasks.schedules import sample_hidden_parameters
from cospa_core.training.configs import default_config
from cospa_core.training.evaluate import evaluate, evaluation_key
from cospa_core.training.offline_rl import MethodResult
from cospa_core.training.pipeline import fit_and_evaluate

BELIEF_CONFIGS = {
    'borel': borel.BORELConfig(hidden=16, gru_size=8, decode_steps=4, inference_steps=4),
    'contrabar': contrabar.ContraBARConfig(hidden=16, lookahead=3, inference_steps=4),
}


@pytest.mark.parametrize('method', sorted(BELIEF_CONFIGS))
def test_a_belief_policy_plays_on_the_belief_it_is_trained_on(method):
    task = small_task(TASKS['goal2d'], horizon=9, episodes=2)
    cfg = BELIEF_CONFIGS[method]
    config = dataclasses.replace(default_config(task, 'tiny'), **{method: cfg})
    feature_dim = 2 * task.obs_dim + task.act_dim + 1
    keys = jax.random.split(jax.random.key(3), 5)
    init = baselines.init_fn(method, cfg, feature_dim, task.obs_dim)
    params = init(keys[0]).params
    norm = Normalizer(jax.random.normal(keys[1], (feature_dim,)),
                      1.0 + jax.random.uniform(keys[2], (feature_dim,)))
    policy = {method: params, 'feature_norm': norm._asdict()}
    weights = 3.0 * jax.random.normal(keys[3], (cfg.latent_dim + task.obs_dim, task.act_dim))

    def act(obs, belief, key):     # an action that shows the belief it was given
        return task.max_action * jnp.tanh(jnp.concatenate([belief, obs]) @ weights)

    hidden = jnp.asarray(np.random.default_rng(0).uniform(0, 6, (4, 2)), jnp.float32)
    played = belief_rollout(task, act, baselines.belief_function(method, config, policy),
                            keys[4], hidden, cfg.inference_steps)
    beliefs = baselines.beliefs_after_steps(method, cfg, params,
                                            norm(transition_features(played)), played.mask)
    at, after = baselines.per_step_inputs(np.asarray(beliefs), task.horizon)
    expected = jax.vmap(jax.vmap(jax.vmap(act, in_axes=(0, 0, None)), in_axes=(0, 0, None)),
                        in_axes=(0, 0, None))(played.obs, jnp.asarray(at), None)
    np.testing.assert_allclose(played.action, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(after[:, :, :-1], at[:, :, 1:])      # s' sees the next belief
    frozen = at[:, :, cfg.inference_steps:]
    np.testing.assert_array_equal(frozen, np.broadcast_to(frozen[:, :, :1], frozen.shape))
    assert not np.allclose(at[:, :, 0], at[:, :, cfg.inference_steps])  # it moved before T


@pytest.fixture(scope='module')
def baseline_run(tmp_path_factory):
    task = TASKS['goal1d']
    config = default_config(task, 'tiny')
    config = dataclasses.replace(   # half the tiny budget: this checks the plumbing
        config, td3bc=dataclasses.replace(config.td3bc, train_steps=200),
        **{m: dataclasses.replace(getattr(config, m), train_steps=100)
           for m in BASELINES})
    hidden = sample_hidden_parameters(jax.random.key(0), task.schedule, 40,
                                      task.episodes_per_deployment)

    def explore(obs, episode_input, key):   # a random behaviour policy: no TD3 to train
        return jax.random.uniform(key, obs.shape, minval=-task.max_action,
                                  maxval=task.max_action)

    deployments = rollout(task, explore, jax.random.key(1), hidden)
    key = jax.random.key(5)
    results, held = fit_and_evaluate(task, deployments, config, BASELINES, key,
                                     progress=False)
    out = tmp_path_factory.mktemp('baselines')
    write_run(out, task, results, config, {})
    return task, config, key, results, held, out


def test_every_baseline_is_scored_open_and_closed_loop_with_z_free_diagnostics(baseline_run):
    _, config, _, results, _, _ = baseline_run
    for method in BASELINES:
        result = results[method]
        assert result.open_loop.shape == (config.seeds,) and np.isfinite(result.open_loop).all()
        assert np.isfinite(result.closed_loop).all()
        if method in WITHIN_EPISODE:      # no context: its own episodes are all
            np.testing.assert_array_equal(result.closed_loop, result.open_loop)
        assert 0.0 <= result.diagnostics['probe_accuracy']['mean'] <= 1.0
        assert len(result.diagnostics['code_separation']) == config.seeds
        assert result.curve_returns.shape[1] == config.seeds


def test_a_baseline_checkpoint_scores_alike_and_is_refused_by_the_policy_node(baseline_run):
    task, config, key, results, held, out = baseline_run
    checked = 0
    for method in BASELINES:
        kept = results[method].healthy_seeds
        if not kept:  # every seed failed: the method gets no checkpoint
            assert not (out / 'checkpoints' / method).exists(), method
            continue
        checked += 1
        trees, meta = load_checkpoint(out / 'checkpoints' / method)
        assert meta['method'] == method
        reloaded = MethodResult(method, trees, {}, [], np.zeros(0, int), np.zeros((0, 0)))
        scored = evaluate(task, config_from_dict(meta['config']), reloaded, held,
                          evaluation_key(key, method))
        np.testing.assert_allclose(scored.open_loop, results[method].open_loop[kept],
                                   rtol=1e-5)
        with pytest.raises(CheckpointError, match='baseline'):
            load_policy(out / 'checkpoints' / method)
    assert checked, 'no baseline kept a healthy seed: nothing was reloaded'
