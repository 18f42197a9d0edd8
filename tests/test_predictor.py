"""The latent predictor learns periodic codes: its error is far below the codes' variance, on
full windows and on the padded windows of a deployment's first episodes."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cospa_core.learners import predictor
from cospa_core.learners.seed_training import train_seeds
from cospa_core.policy.codes import deployment_windows, padded_window, predict

CONFIG = predictor.PredictorConfig(hidden=64, batch=128, lr=3e-3, train_steps=1500,
                                   updates_per_call=100)


def periodic_latents(kind, n=64, m=20):
    """Per-deployment random phase, so only the context tells where the code is heading."""
    phase = np.random.default_rng(0).integers(0, 8, (n, 1)) + np.arange(m)
    if kind == 'triangle':  # period 8, with a quarter-period-shifted second dimension
        latents = np.stack([np.abs((phase % 8) - 4) / 2 - 1,
                            np.abs(((phase + 2) % 8) - 4) / 2 - 1], -1)
    else:
        latents = np.stack([phase % 2 * 2 - 1, -(phase % 2 * 2 - 1)], -1)
    return jnp.asarray(latents, jnp.float32)


@pytest.mark.parametrize('kind', ['triangle', 'alternating'])
def test_predictor_learns_a_periodic_code(kind):
    latents = periodic_latents(kind)
    state = jax.vmap(lambda k: predictor.init(CONFIG, k, latents.shape[-1]))(
        jax.random.split(jax.random.key(0), 1))
    state, history = train_seeds(predictor.make_update(CONFIG), state, (latents,), (None,),
                                 CONFIG.train_steps // CONFIG.updates_per_call, 'predictor', False)
    state = jax.tree.map(lambda x: x[0], state)
    metrics = {name: np.concatenate([m[name][0] for m in history]) for name in history[0]}
    assert metrics['loss'].shape == (CONFIG.train_steps,)
    windows = jnp.stack([latents[:, i - CONFIG.context:i] for i in range(CONFIG.context, 20)], 1)
    predicted = predict(CONFIG, state.params, windows)  # [N, M - N_c, d]
    assert predicted.shape == latents[:, CONFIG.context:].shape
    mse = float(jnp.mean((predicted - latents[:, CONFIG.context:]) ** 2))
    assert mse < 0.02 * float(latents.var())
    # One code tells the phase, so the padded windows of episodes 1..N_c-1 forecast as well.
    padded = predict(CONFIG, state.params, deployment_windows(
        latents, CONFIG.context))[:, 1:CONFIG.context]
    mse = float(jnp.mean((padded - latents[:, 1:CONFIG.context]) ** 2))
    assert mse < 0.02 * float(latents.var())


@pytest.mark.parametrize('full_windows_only', [False, True])
def test_training_windows_are_the_padded_windows_a_deployment_meets(full_windows_only):
    n, m, context = 4, 8, 3
    latents = (100 * np.arange(n)[:, None] + np.arange(m)[None] + 1.0)[..., None]  # 100 d + i + 1
    config = predictor.PredictorConfig(context=context, batch=512,
                                       full_windows_only=full_windows_only)
    windows, targets = predictor.sample_windows(
        config, jax.random.key(0), deployment_windows(jnp.asarray(latents), context),
        jnp.asarray(latents))
    deployment, episode = np.divmod(np.asarray(targets)[:, 0].astype(int) - 1, 100)
    for w, d, i in zip(np.asarray(windows), deployment, episode, strict=True):
        np.testing.assert_array_equal(w, padded_window(latents[d, :i], context))
    assert set(episode) == set(range(context if full_windows_only else 0, m))
