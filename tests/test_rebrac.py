"""Offline ReBRAC: the critic's target pays the BC penalty at s', where the data's a' is known."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cospa_core.config import POLICY_LEARNERS, PipelineConfig, ReBRACConfig
from cospa_core.deployments import Deployments
from cospa_core.learners import rebrac, td3bc
from cospa_core.policy.deployed import config_from_dict
from cospa_core.tasks.registry import get_task
from cospa_core.training.configs import default_config
from cospa_core.training.offline_rl import build_buffers, train_policies
from cospa_ros.cli.parser import build_parser

CONFIG = ReBRACConfig(hidden=(64, 64), batch_size=256, actor_lr=1e-3, critic_lr=1e-3,
                      gamma=0.9, policy_noise=0.0, noise_clip=0.0, critic_beta=0.5,
                      train_steps=4000, updates_per_call=500)
N = 3000


def train_one_seed(config: ReBRACConfig, buffer: td3bc.Buffer, learner: str = 'rebrac'):
    """One seed through the loop that trains every method's seeds (offline_rl.train_policies)."""
    pipeline = PipelineConfig(**{learner: config}, policy_learner=learner, seeds=1)
    state, _, _, _ = train_policies(pipeline, buffer, True, None, jax.random.key(1), 'test',
                                    False)
    return jax.tree.map(lambda x: x[0], state)


def chain(key: jax.Array) -> td3bc.Buffer:
    """From s = 1, any action a ends the episode with reward a. From s = 0 and from s = 2 the
    reward is 0 and s' = 1, where the data's next action was -1: known after s = 0, not after
    s = 2. Actions uniform in [-1, 1]."""
    start = jnp.repeat(jnp.array([1.0, 0.0, 2.0]), N // 3)
    action = jax.random.uniform(key, (N, 1), minval=-1.0, maxval=1.0)
    at_end = start == 1.0
    return td3bc.Buffer(
        obs=start[:, None], action=action, reward=jnp.where(at_end, action[:, 0], 0.0),
        next_obs=jnp.ones((N, 1)), terminal=at_end,
        next_action=-jnp.ones((N, 1)), next_action_known=start == 0.0)


def test_the_critics_target_pays_the_bc_penalty_where_the_next_action_is_known():
    """Q(1, a) = a; Q(0, .) = gamma (pi'(1) - beta (pi'(1) + 1)^2), pi'(1) the target actor's
    action at s' = 1; Q(2, .) = gamma pi'(1), TD3+BC's target, as the data has no a' there."""
    state = train_one_seed(CONFIG, chain(jax.random.key(0)))
    next_action = float(rebrac.act(CONFIG, state.actor_target, jnp.ones((1, 1)))[0, 0])
    obs, action = jnp.array([[1.0], [1.0], [0.0], [2.0]]), jnp.array([[-0.5], [0.5], [0.], [0.]])
    q = np.asarray(rebrac.q_value(CONFIG, state.critic, obs, action))
    penalised = CONFIG.gamma * (next_action - CONFIG.critic_beta * (next_action + 1.0) ** 2)
    np.testing.assert_allclose(q, [-0.5, 0.5, penalised, CONFIG.gamma * next_action], atol=0.1)
    assert q[3] - q[2] > 0.5  # the penalty is large here: (pi'(1) + 1)^2 > 1 for pi'(1) > 0
    assert next_action > 0.0


def test_the_penalty_is_in_normalised_units_summed_over_the_action_and_zero_where_a_is_unknown():
    """beta |a' - a'_data|^2 in [-1, 1] units, whatever the task's bound (CORL's betas carry
    over); 0 where the data has no a', whatever the distance; at beta = 0, TD3+BC's target."""
    config = dataclasses.replace(CONFIG, max_action=0.1, critic_beta=2.0)
    batch = chain(jax.random.key(0))._replace(
        next_action=jnp.array([[0.5, -0.5], [0.5, -0.5], [1.0, 1.0]]),
        next_action_known=jnp.array([True, False, True]))
    ours = jnp.array([[1.0, 0.5], [1.0, 0.5], [1.0, 1.0]])
    np.testing.assert_allclose(rebrac.critic_penalty(config)(ours, batch),
                               [2.0 * (0.25 + 1.0), 0.0, 0.0], rtol=1e-6)
    off = dataclasses.replace(config, critic_beta=0.0)
    np.testing.assert_array_equal(rebrac.critic_penalty(off)(ours, batch), [0.0, 0.0, 0.0])


def test_a_buffer_without_next_actions_is_refused_with_how_to_build_one():
    buffer = chain(jax.random.key(0))._replace(next_action=None, next_action_known=None)
    with pytest.raises(ValueError, match='build_buffers'):
        train_one_seed(dataclasses.replace(CONFIG, train_steps=500), buffer)


def test_the_buffers_next_action_is_the_next_steps_within_the_episode():
    """Two episodes of H = 3 steps, the second ended after 2: a' is a_{t+1}, known except at
    each episode's last step that happened."""
    task = get_task('goal1d')
    action = np.arange(6, dtype=np.float32).reshape(1, 2, 3, 1) * 0.01
    mask = np.array([[[True, True, True], [True, True, False]]])
    zeros = np.zeros((1, 2, 3), np.float32)
    deployments = Deployments(obs=np.zeros((1, 2, 3, task.obs_dim), np.float32), action=action,
                              reward=zeros, next_obs=np.zeros((1, 2, 3, task.obs_dim), np.float32),
                              mask=mask, terminal=zeros.astype(bool), hidden=np.zeros((1, 2)))
    buffer, _, shared = build_buffers(task, deployments, np.zeros((1, 1, 2, 0), np.float32))
    assert shared
    known = np.asarray(buffer.next_action_known)
    np.testing.assert_array_equal(known, [True, True, False, True, False])
    np.testing.assert_allclose(np.asarray(buffer.next_action)[known, 0] * task.max_action,
                               [0.01, 0.02, 0.04], atol=1e-7)


def test_rebrac_is_chosen_by_configuration_and_the_cli_offers_every_learner():
    config = default_config('goal1d', policy_learner='rebrac')
    assert config.policy is config.rebrac and config.rebrac.critic_beta == 0.5
    assert (config.rebrac.train_steps, config.rebrac.alpha) == (config.td3bc.train_steps,
                                                                config.td3bc.alpha)
    assert config_from_dict(config.to_dict()) == config
    train = build_parser()._subparsers._group_actions[0].choices['train']
    choices = next(a.choices for a in train._actions if a.dest == 'policy_learner')
    assert tuple(choices) == POLICY_LEARNERS
    with pytest.raises(ValueError, match='critic_beta'):
        ReBRACConfig(critic_beta=-1.0)
