"""COSPA's representation: CPC over episodes, then the predictor, for every seed at once.

Returns the codes TD3+BC trains on, the arrays a checkpoint keeps (encoder, predictor,
normalisers, the drift monitor's reference) and diagnostics that need no z: held-out CPC
accuracy and predictor error, how well the codes cluster, and, where z is recorded, the
linear probe.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cospa_core.analysis import diagnostics
from cospa_core.analysis.probe import class_ids, linear_probe_accuracy
from cospa_core.analysis.stats import summarize
from cospa_core.config import PipelineConfig
from cospa_core.deployments import (
    Deployments,
    Normalizer,
    transition_features,
)
from cospa_core.learners import cpc, predictor
from cospa_core.learners.seed_training import train_seeds
from cospa_core.policy.codes import (
    context_windows,
    deployment_windows,
    encode_episodes,
    predict,
    z_mean_codes,
)
from cospa_core.policy.drift import drift_reference
from cospa_core.tasks.interface import Task

CPC_EVAL_BATCHES = 8  # held-out CPC accuracy: the mean over this many sampled batches


def _held_out_cpc_accuracy(config: PipelineConfig, params: dict, features: jax.Array,
                           mask: jax.Array, archive: jax.Array, key: jax.Array) -> jax.Array:
    """One seed's CPC accuracy on batches drawn from held-out deployments."""
    def one(k: jax.Array) -> jax.Array:
        batch = cpc.sample_batch(config.cpc, k, features, mask, archive)
        return cpc.loss_fn(params, config.cpc, batch)[1]['accuracy']
    return jax.vmap(one)(jax.random.split(key, CPC_EVAL_BATCHES)).mean()


# Every seed's, as one program (compiled once per configuration and shape, not op by op).
_held_out_cpc_accuracy_seeds = jax.jit(jax.vmap(_held_out_cpc_accuracy,
                                                in_axes=(None, 0, None, None, None, 0)),
                                       static_argnums=0)


def fit_cospa(task: Task, train: Deployments, held: Deployments,
              config: PipelineConfig, key: jax.Array, progress: bool,
              archives: tuple[np.ndarray, np.ndarray] | None = None
              ) -> tuple[np.ndarray, dict[str, Any], dict[str, Any], dict[str, Any]]:
    """CPC and the predictor for all seeds at once, on the training deployments.

    `archives`: the archive of each (training, held-out) deployment, for CPC's negatives
    (default: one archive). Returns (the training episodes' codes for TD3+BC [S, N, M, d], as
    `config.policy_code` says; arrays with a seed axis; diagnostics; plot extras).
    """
    if archives is None:
        archives = (np.zeros(train.shape[0], int), np.zeros(held.shape[0], int))
    archive_train, archive_held = (jnp.asarray(a) for a in archives)
    feature_norm = Normalizer.fit(transition_features(train), train.mask)
    features_train = feature_norm(transition_features(train))
    features_held = feature_norm(transition_features(held))
    seeds = config.seeds
    cpc_keys, pred_keys = jax.random.split(key, (2, seeds))
    held_out_keys = jax.random.split(jax.random.fold_in(key, 1), seeds)  # not CPC's own draws
    mask_train = jnp.asarray(train.mask)

    cpc_state = jax.vmap(lambda k: cpc.init(config.cpc, k, features_train.shape[-1],
                                            train.obs.shape[-1]))(cpc_keys)
    cpc_state, cpc_history = train_seeds(
        cpc.make_update(config.cpc), cpc_state, (features_train, mask_train, archive_train),
        (None, None, None),
        config.cpc.train_steps // config.cpc.updates_per_call, 'CPC', progress)

    def encode(params: dict, features: jax.Array, mask: jax.Array) -> jax.Array:
        return encode_episodes(config.cpc, params, features, mask)

    encode_seeds = jax.vmap(encode, in_axes=(0, None, None))
    latents_train = encode_seeds(cpc_state.params, features_train, mask_train)  # [S, N, M, d]
    latents_held = encode_seeds(cpc_state.params, features_held, held.mask)
    latent_norm = jax.vmap(Normalizer.fit)(latents_train)
    codes_train = jax.vmap(lambda n, x: n(x))(latent_norm, latents_train)
    codes_held = jax.vmap(lambda n, x: n(x))(latent_norm, latents_held)

    pred_state = jax.vmap(lambda k: predictor.init(config.predictor, k, config.cpc.latent_dim))(
        pred_keys)
    pred_state, pred_history = train_seeds(
        predictor.make_update(config.predictor), pred_state, (codes_train,), (0,),
        config.predictor.train_steps // config.predictor.updates_per_call, 'predictor', progress)
    n_context = config.predictor.context
    prediction = jax.vmap(lambda p, c: predict(
        config.predictor, p, context_windows(c, n_context)))(pred_state.params, codes_held)
    target = codes_held[:, :, n_context:]
    held_accuracy = _held_out_cpc_accuracy_seeds(
        config, cpc_state.params, features_held, jnp.asarray(held.mask), archive_held,
        held_out_keys)

    references = [drift_reference(np.asarray(codes_train[s]),
                                              np.asarray(codes_held[s]), seed=s)
                  for s in range(seeds)]
    arrays = {'cpc': cpc_state.params, 'predictor': pred_state.params,
              'feature_norm': {k: jnp.broadcast_to(v, (seeds, *v.shape))
                               for k, v in feature_norm._asdict().items()},
              'latent_norm': latent_norm._asdict(),
              'drift': {'codes': np.stack([r[0] for r in references]),
                        'threshold': np.array([r[1] for r in references], np.float32)}}
    arrays = jax.tree.map(np.asarray, arrays)
    policy_codes = codes_train
    if config.policy_code == 'predicted':
        policy_codes = jax.vmap(lambda p, c: predict(
            config.predictor, p, deployment_windows(c, n_context)))(pred_state.params, codes_train)
    elif config.policy_code == 'z_mean':
        policy_codes = z_mean_codes(np.asarray(codes_train), train.hidden)
    report = {
        'cpc_accuracy_train': summarize(np.asarray(cpc_history[-1]['accuracy']).mean(-1)),
        'cpc_accuracy_held_out': summarize(np.asarray(held_accuracy)),
        'predictor_mse_train': summarize(np.asarray(pred_history[-1]['loss']).mean(-1)),
        'predictor_mse_held_out': summarize(np.asarray(((prediction - target) ** 2)
                                                       .mean((1, 2, 3)))),
        'code_separation': [diagnostics.code_separation(np.asarray(codes_held[s]), seed=s)
                            for s in range(seeds)]}
    if np.isfinite(train.hidden).all() and np.isfinite(held.hidden).all():
        support = task.schedule.support()
        d = config.cpc.latent_dim
        report['probe_accuracy'] = summarize(np.array([linear_probe_accuracy(
            np.asarray(latents_train[s]).reshape(-1, d),
            class_ids(train.hidden.reshape(-1), support),
            np.asarray(latents_held[s]).reshape(-1, d),
            class_ids(held.hidden.reshape(-1), support)) for s in range(seeds)]))
    extras = {'inferred': np.asarray(target[0]), 'predicted': np.asarray(prediction[0]),
              'held_full_hidden': held.hidden, 'held_latents': np.asarray(latents_held[0])}
    return np.asarray(policy_codes), arrays, report, extras
