"""Offline IQL: the expectile, and bandits where the best action in the data is known."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cospa_core.config import IQLConfig, PipelineConfig
from cospa_core.learners import iql, td3bc
from cospa_core.policy.deployed import config_from_dict
from cospa_core.training.configs import default_config
from cospa_core.training.offline_rl import train_policies

CONFIG = IQLConfig(hidden=(32, 32), batch_size=128, actor_lr=1e-3, critic_lr=1e-3,
                   value_lr=1e-3, train_steps=2000, updates_per_call=500)
N = 4096


def train_one_seed(config: IQLConfig, buffer: td3bc.Buffer):
    """One seed through the loop that trains every method's seeds (offline_rl.train_policies)."""
    config = PipelineConfig(iql=config, policy_learner='iql', seeds=1)
    state, _, _, losses = train_policies(config, buffer, True, None, jax.random.key(1), 'test',
                                         False)
    return jax.tree.map(lambda x: x[0], state), losses


def two_clusters(key, good: float = 0.5, bad: float = -0.5) -> td3bc.Buffer:
    """One-step episodes from one state: half the actions near `bad` (reward 0), half near
    `good` (reward 1). Imitation lands between them; the best action of the data is `good`."""
    pick_key, noise_key = jax.random.split(key)
    is_good = jax.random.bernoulli(pick_key, 0.5, (N,))
    action = jnp.where(is_good, good, bad)[:, None] + 0.02 * jax.random.normal(noise_key, (N, 1))
    obs = jnp.zeros((N, 1))
    return td3bc.Buffer(obs, action, is_good.astype(jnp.float32), obs, jnp.ones(N, bool))


def test_the_expectile_loss_weighs_under_and_overestimates_asymmetrically():
    diff = jnp.array([-2.0, -1.0, 0.0, 1.0, 2.0])
    loss = iql.expectile_loss(diff, 0.9)
    assert np.allclose(loss, [0.1 * 4, 0.1 * 1, 0.0, 0.9 * 1, 0.9 * 4])
    assert np.allclose(iql.expectile_loss(diff, 0.5), 0.5 * diff ** 2)


def test_the_value_is_the_expectile_of_the_datas_returns():
    """V(s) of a one-state bandit whose returns are 0 or 1, half each, at expectile 0.7 is
    0.7 (the minimiser of 0.7 (1 - v)^2 + 0.3 v^2 over v)."""
    state, _ = train_one_seed(dataclasses.replace(CONFIG, temperature=0.0),
                              two_clusters(jax.random.key(0)))
    value = iql._networks(CONFIG, 1)[2].apply(state.value, jnp.zeros((1, 1)))
    assert float(value[0]) == pytest.approx(0.7, abs=0.08)


@pytest.mark.parametrize('good', [0.5, -0.3])
def test_iql_picks_the_best_action_of_the_data_and_stays_in_it(good):
    buffer = two_clusters(jax.random.key(0), good=good, bad=-good)
    state, losses = train_one_seed(CONFIG, buffer)
    action = float(iql.act(CONFIG, state.actor, jnp.zeros((1, 1)))[0, 0])
    assert action == pytest.approx(good, abs=0.1)
    assert np.isfinite(losses['value_loss']).all()


def test_without_a_temperature_iql_imitates():
    """beta = 0 weighs every action alike: the actor lands at the data's mean, 0."""
    state, _ = train_one_seed(dataclasses.replace(CONFIG, temperature=0.0),
                              two_clusters(jax.random.key(0)))
    assert float(iql.act(CONFIG, state.actor, jnp.zeros((1, 1)))[0, 0]) == pytest.approx(
        0.0, abs=0.1)


def test_the_policy_learner_is_chosen_by_configuration_and_survives_a_checkpoint():
    config = default_config('goal1d', policy_learner='iql')
    assert config.policy is config.iql
    # IQL trains at the task's TD3+BC budget, widths and batch
    assert (config.iql.train_steps, config.iql.hidden, config.iql.batch_size) == (
        config.td3bc.train_steps, config.td3bc.hidden, config.td3bc.batch_size)
    assert config_from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match='policy_learner'):
        default_config('goal1d', policy_learner='cql')
