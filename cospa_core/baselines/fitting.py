"""The paper's baselines as the policy's input: VRNN, BOReL-- and ContraBAR--, for all seeds.

Each learner (vrnn.py, borel.py, contrabar.py) trains on the standardised transitions of the
training deployments; this module turns its trained parameters into what TD3+BC sees beside
the state, in training and in evaluation. The baselines come in two kinds (paper, appendix C):

- VRNN keeps a latent per episode, as COSPA does. TD3+BC trains on the posterior mean of each
  training episode; in evaluation episode i gets the learned prior's forecast after the N_c
  episodes before it (the paper gives VRNN a dataset latent of the same true z instead, a
  semi-oracle that a robot does not have).
- BOReL-- and ContraBAR-- hold a belief within the episode being played: step t sees the
  belief after the episode's first min(t, T) transitions, frozen after T. Nothing carries over
  from earlier episodes, so their closed loop is their open loop.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cospa_core.analysis import diagnostics
from cospa_core.analysis.probe import class_ids, linear_probe_accuracy
from cospa_core.analysis.stats import summarize
from cospa_core.baselines import borel, contrabar, vrnn
from cospa_core.config import PipelineConfig
from cospa_core.deployments import Deployments, Normalizer, transition_features
from cospa_core.learners.seed_training import train_seeds
from cospa_core.methods import WITHIN_EPISODE
from cospa_core.sim.point_mass import BeliefFn
from cospa_core.tasks.interface import Task

LEARNERS = {'vrnn': vrnn, 'borel': borel, 'contrabar': contrabar}


def learner_config(config: PipelineConfig, method: str) -> Any:
    """The method's learner configuration: config.vrnn, config.borel or config.contrabar."""
    return getattr(config, method)


def init_fn(method: str, cfg: Any, feature_dim: int, obs_dim: int) -> Callable[[jax.Array], Any]:
    """init(key) -> a fresh state of `method`'s learner."""
    return lambda key: LEARNERS[method].init(cfg, key, feature_dim, obs_dim)


def update_fn(method: str, cfg: Any, features: jax.Array, mask: jax.Array,
              obs_dim: int) -> Callable:
    """update(state, features, mask) of `method`'s learner, the VAEs' decoder target scaled by
    its spread in these training features."""
    if method == 'contrabar':
        return contrabar.make_update(cfg)
    scale = borel.target_scale(features, mask, obs_dim, cfg.decode)
    return LEARNERS[method].make_update(cfg, obs_dim, scale)


def beliefs_after_steps(method: str, cfg: Any, params: dict, features: jax.Array,
                        mask: jax.Array) -> jax.Array:
    """One seed's within-episode belief after t = 0 .. T of each episode's steps: [T+1, N, M, d]."""
    steps = jnp.arange(mask.shape[-1])
    return jnp.stack([LEARNERS[method].encode_episodes(cfg, params, features, mask & (steps < t))
                      for t in range(cfg.inference_steps + 1)])


def per_step_inputs(beliefs: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Beliefs [..., T+1, N, M, d] as the inputs of s_t and of s_{t+1}: two [..., N, M, H, d]."""
    last = beliefs.shape[-4] - 1
    steps = np.arange(horizon)
    at = np.moveaxis(beliefs[..., np.minimum(steps, last), :, :, :], -4, -2)
    after = np.moveaxis(beliefs[..., np.minimum(steps + 1, last), :, :, :], -4, -2)
    return at, after


def fit(task: Task, method: str, train: Deployments, held: Deployments, config: PipelineConfig,
        key: jax.Array, progress: bool
        ) -> tuple[np.ndarray, np.ndarray | None, dict[str, Any], dict[str, Any], dict[str, Any]]:
    """Train `method`'s learner for every seed on the training deployments.

    Returns (the input of each training state, [S, N, M, d] per episode or [S, N, M, H, d] per
    step; that of each next state, per step, or None when it is the same; arrays with a seed
    axis; diagnostics that need no z, plus the probe where z is recorded; plot extras).
    """
    cfg = learner_config(config, method)
    feature_norm = Normalizer.fit(transition_features(train), train.mask)
    features_train = feature_norm(transition_features(train))
    features_held = feature_norm(transition_features(held))
    mask_train = jnp.asarray(train.mask)
    init = init_fn(method, cfg, features_train.shape[-1], task.obs_dim)
    update = update_fn(method, cfg, features_train, mask_train, task.obs_dim)
    state = jax.vmap(init)(jax.random.split(key, config.seeds))
    state, history = train_seeds(update, state, (features_train, mask_train),
                                 (None, None), cfg.train_steps // cfg.updates_per_call,
                                 method, progress)
    params = state.params
    encode = jax.vmap(lambda p, f, m: LEARNERS[method].encode_episodes(cfg, p, f, m),
                      in_axes=(0, None, None))
    latents_train = np.asarray(encode(params, features_train, jnp.asarray(train.mask)))
    latents_held = np.asarray(encode(params, features_held, jnp.asarray(held.mask)))
    next_inputs = None
    if method in WITHIN_EPISODE:
        beliefs = np.asarray(jax.vmap(beliefs_after_steps, in_axes=(None, None, 0, None, None))(
            method, cfg, params, features_train, jnp.asarray(train.mask)))
        inputs, next_inputs = per_step_inputs(beliefs, task.horizon)
    else:
        inputs = latents_train
    arrays = jax.tree.map(np.asarray, {
        method: params,
        'feature_norm': {k: jnp.broadcast_to(v, (config.seeds, *v.shape))
                         for k, v in feature_norm._asdict().items()}})
    final = {name: np.asarray(value).mean(-1) for name, value in history[-1].items()}
    report = {f'{method}_{name}_train': summarize(value) for name, value in final.items()}
    report['code_separation'] = [diagnostics.code_separation(latents_held[s], seed=s)
                                 for s in range(config.seeds)]
    if np.isfinite(train.hidden).all() and np.isfinite(held.hidden).all():
        support = task.schedule.support()
        d = cfg.latent_dim
        report['probe_accuracy'] = summarize(np.array([linear_probe_accuracy(
            latents_train[s].reshape(-1, d), class_ids(train.hidden.reshape(-1), support),
            latents_held[s].reshape(-1, d), class_ids(held.hidden.reshape(-1), support))
            for s in range(config.seeds)]))
    extras = {'held_full_hidden': held.hidden, 'held_latents': latents_held[0]}
    return inputs, next_inputs, arrays, report, extras


def forecast_inputs(config: PipelineConfig, policy: dict, held: Deployments) -> np.ndarray:
    """VRNN's input for every held-out episode i >= N_c: its prior's forecast after episodes
    0 .. i-1 of the same deployment (the filter runs from the first episode, as in training),
    [S, N, M - N_c, d]."""
    cfg, n_context, m = config.vrnn, config.predictor.context, held.shape[1]

    def one(params: dict, norm: dict) -> jax.Array:
        features = Normalizer(**norm)(transition_features(held))
        return vrnn.forecasts(cfg, params, features, jnp.asarray(held.mask))[:, n_context - 1:m - 1]

    return np.asarray(jax.vmap(one)(policy['vrnn'], policy['feature_norm']))


def belief_function(method: str, config: PipelineConfig, policy: dict) -> BeliefFn:
    """One seed's belief over an episode's first transitions, for deployments.belief_rollout."""
    cfg, norm = learner_config(config, method), Normalizer(**policy['feature_norm'])

    def belief(prefix: jax.Array, valid: jax.Array) -> jax.Array:
        return LEARNERS[method].encode_episodes(cfg, policy[method], norm(prefix)[None, None],
                                                valid[None, None])[0, 0]

    return belief
