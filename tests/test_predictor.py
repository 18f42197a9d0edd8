"""The latent predictor learns periodic codes: its error is far below the codes' variance."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cospa_core import predictor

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
    state, metrics = predictor.train(CONFIG, jax.random.key(0), latents)
    assert metrics['loss'].shape == (CONFIG.train_steps,)
    windows = jnp.stack([latents[:, i - CONFIG.context:i] for i in range(CONFIG.context, 20)], 1)
    predicted = predictor.predict(CONFIG, state.params, windows)  # [N, M - N_c, d]
    assert predicted.shape == latents[:, CONFIG.context:].shape
    mse = float(jnp.mean((predicted - latents[:, CONFIG.context:]) ** 2))
    assert mse < 0.02 * float(latents.var())
