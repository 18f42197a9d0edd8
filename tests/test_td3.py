"""The online behaviour TD3: it learns the blind behaviour on 1D-Goal, and its act_fn is bounded."""
import jax
import jax.numpy as jnp
import numpy as np

from cospa_core.deployments import episode_returns
from cospa_core.learners import td3
from cospa_core.networks import Actor
from cospa_core.sim.point_mass import rollout
from cospa_core.tasks.registry import TASKS
from cospa_core.tasks.schedules import sample_hidden_parameters

TASK = TASKS['goal1d']
CONFIG = td3.TD3Config(total_env_steps=60_000, hidden=(64, 64))


def test_td3_beats_random_policy_on_goal1d():
    params, metrics = td3.train_behaviour(TASK, CONFIG, jax.random.key(0))
    assert metrics['episode_return'].shape == metrics['env_steps'].shape
    assert np.all(np.isfinite(metrics['critic_loss']))
    hidden = sample_hidden_parameters(jax.random.key(1), TASK.schedule, 50,
                                      TASK.episodes_per_deployment)

    def random_policy(obs, episode_input, key):
        return jax.random.uniform(key, obs.shape, minval=-TASK.max_action,
                                  maxval=TASK.max_action)

    policy = td3.behaviour_act_fn(CONFIG, params, TASK.max_action, noise_std=0.0)
    learned = float(episode_returns(rollout(TASK, policy, jax.random.key(2), hidden)).mean())
    random = float(episode_returns(rollout(TASK, random_policy, jax.random.key(2), hidden)).mean())
    assert learned > random + 6.0, (learned, random)    # about -53 against -66 (Blind: -51)


def test_init_and_update_are_pure_and_append_to_the_buffer():
    config = td3.TD3Config(n_envs=4, total_env_steps=256, warmup_env_steps=64, hidden=(16, 16))
    update = jax.jit(td3.make_update(TASK, config))

    def run(seed: int) -> td3.TrainState:
        state = td3.init(TASK, config, jax.random.key(seed))
        assert int(state.size) == config.warmup_iterations * config.transitions_per_iteration
        for _ in range(2):
            state, metrics = update(state)
        assert int(metrics['env_steps']) == int(state.size)
        return state

    state = run(0)
    same = jax.tree.map(lambda a, b: bool(jnp.array_equal(a, b, equal_nan=True)), state,
                        run(0))
    assert all(jax.tree.leaves(same))                     # a seed fixes the whole run
    assert not jnp.array_equal(state.learner.actor['params']['Dense_0']['kernel'],
                               run(1).learner.actor['params']['Dense_0']['kernel'])
    size = int(state.size)
    assert size == 4 * config.transitions_per_iteration < TASK.horizon * config.n_envs
    # Row t * n_envs + e is env e's step t: within an episode each s' is the next row's s,
    # across the warmup/update boundary too. Rows past `size` are untouched.
    steps = jax.tree.map(lambda x: x[:size].reshape(-1, config.n_envs, *x.shape[1:]),
                         state.buffer)
    assert np.array_equal(steps.next_obs[:-1], steps.obs[1:])
    assert not np.any(np.asarray(state.buffer.obs[size:]))


def test_act_fn_respects_action_bounds():
    key = jax.random.key(3)
    params = Actor(CONFIG.hidden, 2).init(key, jnp.zeros((1, 2)))
    act_fn = td3.behaviour_act_fn(CONFIG, params, max_action=0.1, noise_std=5.0)
    obs = 100.0 * jax.random.normal(key, (256, 2))
    actions = jax.vmap(act_fn, in_axes=(0, None, 0))(obs, jnp.zeros(0),
                                                     jax.random.split(key, 256))
    assert actions.shape == (256, 2)
    assert float(jnp.abs(actions).max()) <= 0.1 + 1e-7
    assert float(jnp.abs(actions).max()) > 0.09                # the noise reaches the bounds


def test_record_deployments_draws_each_episodes_noise_from_the_levels():
    """With behaviour_noise_levels each episode plays at one level: its actions' deviation from
    the noiseless actor is 0 at level 0 and large at level 1, and both levels occur in one
    deployment; without levels every episode has the behaviour's own noise."""
    from cospa_core.config import PipelineConfig
    from cospa_core.training.generate import record_deployments
    task = TASKS['goal2d']
    params = Actor(CONFIG.hidden, task.act_dim).init(jax.random.key(0), jnp.zeros((1, 2)))
    noiseless = td3.behaviour_act_fn(CONFIG, params, task.max_action, noise_std=0.0)

    def deviation(config: PipelineConfig) -> np.ndarray:
        played = record_deployments(task, config, params, jax.random.key(1), jax.random.key(2))
        clean = jax.vmap(lambda o: noiseless(o, jnp.zeros(0), jax.random.key(0)))(
            jnp.asarray(played.obs).reshape(-1, task.obs_dim)).reshape(played.action.shape)
        return np.abs(np.asarray(played.action) - np.asarray(clean)).max((-1, -2))  # [N, M]

    base = PipelineConfig(behaviour=CONFIG, n_deployments=6)
    mixed = deviation(PipelineConfig(behaviour=CONFIG, n_deployments=6,
                                     behaviour_noise_levels=(0.0, 1.0)))
    assert mixed.shape == (6, task.episodes_per_deployment)
    quiet, loud = mixed < 1e-6, mixed > 0.5 * task.max_action
    assert (quiet | loud).all() and (quiet.any(1) & loud.any(1)).all()
    own = deviation(base)        # expl_noise 0.1: every episode noisy, none near the bounds
    assert (own > 1e-3).all() and (own < 0.5 * task.max_action).all()
