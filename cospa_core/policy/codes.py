"""An episode's code and the next episode's forecast: what COSPA's policy computes once per episode.

CPC's encoder g_enc turns each transition into a vector, an episode's code is their masked mean,
standardised; the predictor forecasts the next code from a window of the last N_c. Training,
evaluation and the policy node all call these functions, so a policy is given the code it was
trained on. The Oracle's input, z standardised over the schedule's support, lives here too.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from cospa_core.config import CPCConfig, PipelineConfig, PredictorConfig
from cospa_core.deployments import Deployments, Normalizer, transition_features
from cospa_core.networks import MLP, Predictor
from cospa_core.tasks.interface import Task


@functools.partial(jax.jit, static_argnames=('config', 'chunk'))
def encode_episodes(config: CPCConfig, params: dict, features: jax.Array, mask: jax.Array,
                    chunk: int = 64) -> jax.Array:
    """z~ of every episode [N, M, d]: the mean of g_enc over all its valid steps (0 if none).

    Runs `chunk` deployments at a time, so N = 2000, M = 20, H = 50 fits in memory.
    """
    encoder = MLP(config.hidden, config.latent_dim)

    def encode(args: tuple[jax.Array, jax.Array]) -> jax.Array:
        x, m = args
        z = encoder.apply({'params': params['encoder']}, jnp.where(m[..., None], x, 0.0))
        w = m[..., None].astype(z.dtype)
        return (z * w).sum(-2) / jnp.maximum(w.sum(-2), 1.0)

    return jax.lax.map(encode, (features, mask), batch_size=chunk)


def episode_codes(config: PipelineConfig, arrays: dict, deployments: Deployments) -> jax.Array:
    """One seed's standardised CPC code of every episode, [N, M, d]."""
    features = Normalizer(**arrays['feature_norm'])(transition_features(deployments))
    latents = encode_episodes(config.cpc, arrays['cpc'], features, deployments.mask)
    return Normalizer(**arrays['latent_norm'])(latents)


def padded_window(codes: np.ndarray, n_context: int) -> np.ndarray:
    """The window [..., N_c, d] from the latest k codes [..., k, d], as a policy meets it.

    With k < N_c (the first episodes of a deployment) it is left-padded with the oldest code,
    and with no code at all it is the zero code, the training codes' mean (codes are
    standardised). The policy node, the closed loop and training share it."""
    codes = np.asarray(codes, np.float32)[..., -n_context:, :]
    k = codes.shape[-2]
    if k == 0:
        return np.zeros((*codes.shape[:-2], n_context, codes.shape[-1]), np.float32)
    pad = np.repeat(codes[..., :1, :], n_context - k, -2)
    return np.concatenate([pad, codes], -2)


def deployment_windows(codes: jax.Array, n_context: int) -> jax.Array:
    """[N, M, d] -> [N, M, N_c, d]: for every episode i, `padded_window` of the codes before
    it (the zero code for the first episode)."""
    m = codes.shape[1]
    index = jnp.clip(jnp.arange(m)[:, None] + jnp.arange(-n_context, 0)[None], 0, None)
    first = (jnp.arange(m) == 0)[None, :, None, None]
    return jnp.where(first, 0.0, codes[:, index])


def context_windows(latents: jax.Array, n_context: int) -> jax.Array:
    """[N, M, d] -> [N, M - N_c, N_c, d]: for each episode i >= N_c, the codes of i-N_c..i-1."""
    return deployment_windows(latents, n_context)[:, n_context:]


@functools.partial(jax.jit, static_argnames='config')
def predict(config: PredictorConfig, params: dict, windows: jax.Array) -> jax.Array:
    """The predicted next code [..., d] from windows of N_c codes [..., N_c, d]."""
    network = Predictor(windows.shape[-1], config.hidden, config.gru_size)
    return network.apply({'params': params}, windows)


def predicted_codes(config: PipelineConfig, arrays: dict, codes: jax.Array) -> jax.Array:
    """One seed's predicted code of each episode i >= N_c from the codes before it."""
    windows = context_windows(codes, config.predictor.context)
    return predict(config.predictor, arrays['predictor'], windows)


def hidden_feature(task: Task, hidden: np.ndarray) -> np.ndarray:
    """z standardised over the schedule's support, [..., 1]."""
    support = task.schedule.support()
    return ((np.asarray(hidden)[..., None] - support.mean()) / (support.std() + 1e-6)
            ).astype(np.float32)


def z_mean_codes(codes: np.ndarray, hidden: np.ndarray) -> np.ndarray:
    """codes [..., N, M, d] with each episode's code replaced by the mean code of the episodes
    that share its recorded z (hidden [N, M]): the code without its spread within one z, an
    ablation that reads z."""
    hidden = np.asarray(hidden)
    if not np.isfinite(hidden).all():
        raise ValueError('the z-mean code needs every episode\'s recorded z; this archive has '
                         'episodes without one (NaN)')
    out = np.empty_like(codes)
    for value in np.unique(hidden):
        at = hidden == value
        out[..., at, :] = codes[..., at, :].mean(-2, keepdims=True)
    return out
