"""Offline TD3+BC on one-step bandits whose optimal action is known."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cospa_core.config import PipelineConfig
from cospa_core.learners import td3bc
from cospa_core.networks import Actor
from cospa_core.training.offline_rl import train_policies

CONFIG = td3bc.TD3BCConfig(hidden=(32, 32), batch_size=128, actor_lr=1e-3, critic_lr=1e-3,
                           train_steps=2000, updates_per_call=500)
N = 4096


def optimal_action(obs):
    return 0.5 * jnp.tanh(obs)


def bandit(key, behaviour):
    """One-step episodes (terminal), r = -(a - a*(s))^2, with actions drawn by `behaviour`."""
    obs_key, act_key = jax.random.split(key)
    obs = jax.random.normal(obs_key, (N, 1))
    action = behaviour(act_key, obs)
    reward = -((action - optimal_action(obs)) ** 2).sum(-1)
    return td3bc.Buffer(obs, action, reward, obs, jnp.ones(N, bool))


def policy_return(actor_params, buffer, config=CONFIG):
    action = td3bc.act(config, actor_params, buffer.obs)
    return float(-((action - optimal_action(buffer.obs)) ** 2).sum(-1).mean())


def train_one_seed(config, key, buffer):
    """One seed through the loop that trains every method's five (offline_rl.train_policies)."""
    state, _, _, losses = train_policies(PipelineConfig(td3bc=config, seeds=1), buffer, True,
                                         None, key, 'test', False)
    return jax.tree.map(lambda x: x[0], state), losses


def uniform(key, obs):
    return jax.random.uniform(key, obs.shape, minval=-1.0, maxval=1.0)


def test_td3bc_beats_noisy_behaviour_data():
    buffer = bandit(jax.random.key(0), uniform)
    state, metrics = train_one_seed(CONFIG, jax.random.key(1), buffer)
    behaviour = float(buffer.reward.mean())     # about -0.4
    learned = policy_return(state.actor, buffer)
    assert learned > behaviour + 0.3, (learned, behaviour)
    assert np.all(np.isfinite(metrics['critic_loss']))
    assert metrics['critic_loss'].shape == (CONFIG.train_steps // CONFIG.updates_per_call, 1)


def test_td3bc_imitates_when_alpha_is_zero():
    def biased(key, obs):                       # a deterministic, clearly suboptimal behaviour
        return -0.5 * jnp.tanh(obs) + 0.05 * jax.random.normal(key, obs.shape)

    config = td3bc.TD3BCConfig(**{**CONFIG.__dict__, 'alpha': 1e-6})
    buffer = bandit(jax.random.key(2), biased)
    state, _ = train_one_seed(config, jax.random.key(3), buffer)
    action = td3bc.act(config, state.actor, buffer.obs)
    assert float(jnp.abs(action + 0.5 * jnp.tanh(buffer.obs)).mean()) < 0.05


def test_td3bc_vmaps_over_seeds():
    buffer = bandit(jax.random.key(4), uniform)
    state, _, _, losses = train_policies(PipelineConfig(td3bc=CONFIG, seeds=2), buffer, True,
                                         None, jax.random.key(5), 'test', False)
    assert losses['critic_loss'].shape == (CONFIG.train_steps // CONFIG.updates_per_call, 2)
    actors = [jax.tree.map(lambda x, i=i: x[i], state.actor) for i in range(2)]
    first, second = (td3bc.act(CONFIG, actor, buffer.obs) for actor in actors)
    assert float(jnp.abs(first - second).max()) > 1e-4        # different seeds, different nets
    behaviour = float(buffer.reward.mean())
    for actor in actors:
        assert policy_return(actor, buffer) > behaviour + 0.3
    assert np.all(np.abs(np.asarray(first)) <= 1.0)


def test_pre_tanh_l2_keeps_an_actor_pushed_to_the_bound_out_of_saturation():
    """r = a: the critic pushes every action to +1 forever. Without the penalty the actor's
    pre-tanh output keeps growing, where tanh has no gradient left to bring it back."""
    obs = jax.random.normal(jax.random.key(6), (N, 1))
    action = uniform(jax.random.key(7), obs)
    buffer = td3bc.Buffer(obs, action, action[:, 0], obs, jnp.ones(N, bool))
    largest = {}
    for weight in (0.0, 0.01):
        config = td3bc.TD3BCConfig(**{**CONFIG.__dict__, 'pre_tanh_l2': weight})
        state, _ = train_one_seed(config, jax.random.key(8), buffer)
        pre_tanh = Actor(config.hidden, 1).apply(state.actor, obs, pre_tanh=True)
        largest[weight] = float(jnp.abs(pre_tanh).max())
        assert float(td3bc.act(config, state.actor, obs).mean()) > 0.9   # it still goes to +1
    assert largest[0.0] > 6.0 and largest[0.01] < 4.0, largest


def test_a_negative_pre_tanh_l2_is_refused():
    with pytest.raises(ValueError, match='pre_tanh_l2'):
        td3bc.TD3BCConfig(pre_tanh_l2=-0.01)
