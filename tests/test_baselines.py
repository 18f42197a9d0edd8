"""The baselines' representation learners (VRNN, BOReL--, ContraBAR--) on a toy 1D-Goal dataset.

Random actions on 1D-Goal with z flipping between -1 and 1 every episode: the reward -|s - z|
at a known s gives z away, so every learner can recover the episode's z. Each learner trains
two seeds in one vmapped program for a few hundred updates with tiny networks.
"""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cospa_core.analysis.probe import linear_probe_accuracy
from cospa_core.baselines import borel, contrabar, vrnn
from cospa_core.deployments import Normalizer, transition_features
from cospa_core.sim.point_mass import rollout
from cospa_core.tasks.registry import TASKS
from cospa_core.tasks.schedules import sample_hidden_parameters

N, M, H, TRAIN = 64, 6, 20, 48   # deployments, episodes, steps; the first TRAIN train the probe
UPDATES = 100
CALLS = 6

# Tiny networks; BOReL's beta is above the paper's grid, which makes its belief linear in z
# within this short training (1e-4: probe about 0.67).
CONFIGS = {
    'borel': borel.BORELConfig(hidden=32, gru_size=16, decode_steps=8, batch=32, beta=1e-2,
                               lr=3e-3, train_steps=CALLS * UPDATES, updates_per_call=UPDATES),
    'contrabar': contrabar.ContraBARConfig(hidden=32, lookahead=5, batch=32, lr=3e-3,
                                           train_steps=CALLS * UPDATES,
                                           updates_per_call=UPDATES),
    'vrnn': vrnn.VRNNConfig(hidden=32, lstm_size=16, decode_steps=4, batch=8, lr=3e-3,
                            train_steps=CALLS * UPDATES, updates_per_call=UPDATES),
}
MODULES = {'borel': borel, 'contrabar': contrabar, 'vrnn': vrnn}


def toy_deployments():
    """Standardised transition features [N, M, H, F], the mask and z's class [N, M]."""
    task = dataclasses.replace(TASKS['goal1d'], horizon=H, episodes_per_deployment=M)
    hidden = sample_hidden_parameters(jax.random.key(0), task.schedule, N, M, True)

    def act(obs, episode_input, key):
        return jax.random.uniform(key, obs.shape, minval=-task.max_action,
                                  maxval=task.max_action)

    d = rollout(task, act, jax.random.key(1), hidden)
    features = transition_features(d)
    return Normalizer.fit(features, d.mask)(features), d.mask, np.asarray(hidden > 0, int)


def learner(method: str):
    """(init(key), update) of a method on the toy's features (obs_dim 1)."""
    config, module = CONFIGS[method], MODULES[method]
    update = (module.make_update(config) if method == 'contrabar'
              else module.make_update(config, 1, jnp.ones(1)))
    return (lambda key, f: module.init(config, key, f, 1)), update


@pytest.fixture(scope='module')
def data():
    return toy_deployments()


@pytest.fixture(scope='module', params=sorted(MODULES))
def trained(request, data):
    method = request.param
    features, mask, _ = data
    init, update = learner(method)
    state = jax.vmap(lambda k: init(k, features.shape[-1]))(jax.random.split(jax.random.key(2), 2))
    update = jax.jit(jax.vmap(update, in_axes=(0, None, None)))
    losses = []
    for _ in range(CALLS):
        state, metrics = update(state, features, mask)
        losses.append(np.asarray(metrics['loss']))
    return method, state, np.concatenate(losses, 1)


def test_trains_two_seeds_in_one_vmapped_program(trained):
    _, state, losses = trained
    assert losses.shape == (2, CALLS * UPDATES) and np.isfinite(losses).all()
    first, second = (jax.tree.map(lambda x, s=s: x[s], state.params) for s in range(2))
    differs = jax.tree.map(lambda a, b: not np.array_equal(a, b), first, second)
    assert all(jax.tree.leaves(differs))                       # each seed its own networks


def test_loss_decreases(trained):
    _, _, losses = trained
    start, end = losses[:, :10].mean(1), losses[:, -100:].mean(1)
    assert np.all(end < 0.5 * start), (start, end)


def test_encode_gives_a_finite_latent_per_episode_and_ignores_padding(trained, data):
    method, state, _ = trained
    features, mask, _ = data
    config, module = CONFIGS[method], MODULES[method]
    params = jax.tree.map(lambda x: x[0], state.params)
    codes = module.encode_episodes(config, params, features, mask)
    assert codes.shape == (N, M, config.latent_dim) and np.isfinite(codes).all()
    short = mask & (np.arange(H) < 5)          # episodes ended inside the inference window ...
    padded = np.where(short[..., None], features, np.nan)  # ... and NaN after the end
    np.testing.assert_allclose(module.encode_episodes(config, params, padded, short),
                               module.encode_episodes(config, params, features, short),
                               rtol=1e-5, atol=1e-6)
    if method == 'vrnn':                                       # its learned prior's forecast
        forecast = vrnn.forecasts(config, params, features, mask)
        assert forecast.shape == (N, M, config.latent_dim) and np.isfinite(forecast).all()
        # Episodes not yet played, masked out, leave the forecast after those played.
        played = mask & (np.arange(M) < M - 2)[:, None]
        np.testing.assert_allclose(
            vrnn.forecasts(config, params, features, played)[:, -1],
            vrnn.forecasts(config, params, features[:, :M - 2], mask[:, :M - 2])[:, -1],
            rtol=1e-5, atol=1e-6)


def test_linear_probe_separates_the_two_z_values(trained, data):
    method, state, _ = trained
    features, mask, labels = data
    config, module = CONFIGS[method], MODULES[method]
    codes = np.asarray(module.encode_episodes(config, jax.tree.map(lambda x: x[0], state.params),
                                              features, mask))
    d = config.latent_dim
    accuracy = linear_probe_accuracy(codes[:TRAIN].reshape(-1, d), labels[:TRAIN].ravel(),
                                     codes[TRAIN:].reshape(-1, d), labels[TRAIN:].ravel())
    assert accuracy > 0.6, (method, accuracy)                  # chance: 0.5


def test_contrabar_encodes_a_transition_without_the_state_it_starts_from(data):
    """ContraBAR's step input is (a, r, s'): its targets repeat nothing the belief has seen."""
    features, mask, _ = data
    config = CONFIGS['contrabar']
    params = contrabar.init(config, jax.random.key(0), features.shape[-1], 1).params
    belief = np.asarray(contrabar.encode_episodes(config, params, features, mask))
    moved_s = np.asarray(features).copy()
    moved_s[..., 0] += 5.0                                    # s (obs_dim 1)
    np.testing.assert_array_equal(
        contrabar.encode_episodes(config, params, moved_s, mask), belief)
    moved_next = np.asarray(features).copy()
    moved_next[..., -1] += 5.0                                # s'
    assert not np.allclose(contrabar.encode_episodes(config, params, moved_next, mask), belief)


def test_the_vae_target_is_scaled_by_its_spread_over_the_valid_steps():
    """Each dimension of the decoder's target is divided by its spread, so that none drowns
    the others (the Ant's s' - s spreads 0.18 to 1.3); masked steps (padding) never count."""
    rng = np.random.default_rng(0)
    obs, act = 2, 1
    s = rng.normal(size=(4, 3, 50, obs))
    delta = np.stack([0.01 * rng.normal(size=s.shape[:-1]), np.full(s.shape[:-1], 0.5)], -1)
    reward = 3.0 * rng.normal(size=(*s.shape[:-1], 1))
    features = np.concatenate([s, rng.normal(size=(*s.shape[:-1], act)), reward, s + delta], -1)
    mask = np.ones(s.shape[:-1], bool)
    mask[:, :, 40:] = False
    features[~mask] = np.nan
    scale = np.asarray(borel.target_scale(jnp.asarray(features, jnp.float32), jnp.asarray(mask),
                                          obs, 'next_obs'))
    valid = delta[mask]
    np.testing.assert_allclose(scale, [valid[:, 0].std(), 1.0], rtol=1e-3)  # constant: 1
    reward_scale = borel.target_scale(jnp.asarray(features, jnp.float32), jnp.asarray(mask), obs,
                                      'reward')
    np.testing.assert_allclose(reward_scale, [reward[mask].std()], rtol=1e-3)


def test_normalizer_fits_on_valid_steps_whatever_the_padding_holds():
    rng = np.random.default_rng(1)
    x = rng.normal(3.0, 2.0, size=(5, 40, 3)).astype(np.float32)
    mask = np.arange(40) < 30
    mask = np.broadcast_to(mask, (5, 40))
    norm = Normalizer.fit(jnp.asarray(np.where(mask[..., None], x, np.nan)), jnp.asarray(mask))
    np.testing.assert_allclose(norm.mean, x[mask].mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.std, x[mask].std(0), rtol=1e-4)
