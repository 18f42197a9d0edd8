"""ContraBAR-- (Choshen & Tamar 2023 without hard negatives): a CPC belief within one episode.

g_enc (an MLP, the paper's MLPEnc) encodes every transition's (a, r, s') into e_t, ContraBAR's
step input (a_{t-1}, r_t, s_t): the target e_{t+k} then repeats nothing b_t has seen (with s in
it, e_{t+1} would hold the s_{t+1} that e_t ends in, and f_1 could copy it). A GRU of d units
over e_0 .. e_t is the belief b_t. From b_t, one classifier f_k per lookahead k = 1 .. K must
pick e_{t+k} of the same episode among the e_{t+k} of the other episodes in the batch, all at
the same t (InfoNCE, softmax cross-entropy; cpc.score_pairs and cpc.contrastive_loss). Only the
first T steps are encoded: an episode's belief is b_{T-1}, frozen after T steps (paper,
appendix C), and it is what the policy sees.

What makes it "--": negatives are other episodes' transitions drawn uniformly (ContraBAR's
'fast' sampler); no hard negatives, which need relabelled rewards or simulated transitions. The
paper notes the consequence: e_{t+k} can be told apart by where the state is, a transition
model, without a belief over z. Other departures: no action-GRU over the actions between t and
t+k (the paper uses it only where the transition function changes, and it is left out of the
reduced grid), all in-batch episodes are negatives instead of 15 (an episode drawn twice is
not its own negative), and one t per update.

Reduced grid, drawn from the paper's table (units {64, 128, 256}, encoder {SplitEnc, MLPEnc},
encoder layers {1, 2}, d {2, 4, 8}): MLPEnc only (the paper found it better on the 2D tasks),
units {128}, layers {1, 2}, d {4, 8}. Chosen: MLPEnc, 128 units, 2 layers, d 4 (COSPA's);
K = 10, ContraBAR's lookahead; T = 10; Adam 1e-3 (ContraBAR's 1e-4 is slower to train than a
CPU budget allows). Not yet searched on the tasks: on tests/test_baselines.py's toy the belief's
linear probe of z reaches about 0.7 (chance 0.5), the transition-model shortcut above.

Inputs are standardised transition features [N, M, H, F] (deployments.transition_features +
Normalizer) and the step mask [N, M, H]; masked steps never enter, so padding may hold anything.
"""
from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from cospa_core.baselines.borel import Recurrent
from cospa_core.config import ContraBARConfig
from cospa_core.learners.cpc import contrastive_loss, score_pairs
from cospa_core.networks import MLP


class TransitionEncoder(nn.Module):
    """g_enc: `layers` ReLU layers and a linear output of d, per transition."""

    hidden: int
    layers: int
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for _ in range(self.layers):
            x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(self.out)(x)


class ContraBARState(NamedTuple):
    params: dict  # {'encoder', 'belief', 'classifiers'}; classifiers stacked over k, [K, ...]
    opt_state: optax.OptState
    key: jax.Array


class Batch(NamedTuple):
    """Episodes' first T + K steps, and the step t every row predicts from."""

    features: jax.Array  # [B, T + K, F], zero where invalid
    valid: jax.Array     # bool [B, T + K]
    t: jax.Array         # int []: a step below T
    episode: jax.Array   # int [B]: which episode each row is


def _networks(config: ContraBARConfig) -> tuple[TransitionEncoder, Recurrent, MLP]:
    return (TransitionEncoder(config.hidden, config.encoder_layers, config.latent_dim),
            Recurrent(config.latent_dim), MLP(config.hidden, 1))


def step_inputs(params: dict, features: jax.Array) -> jax.Array:
    """(a, r, s') of each transition concat(s, a, r, s'): its last columns, as many as g_enc
    takes."""
    return features[..., -params['encoder']['Dense_0']['kernel'].shape[0]:]


@functools.partial(jax.jit, static_argnames=('config', 'feature_dim', 'obs_dim'))
def init(config: ContraBARConfig, key: jax.Array, feature_dim: int,
         obs_dim: int) -> ContraBARState:
    """Fresh parameters and optimiser state; vmap over keys for several seeds."""
    encoder, belief, classifier = _networks(config)
    key, k_enc, k_bel, k_cls = jax.random.split(key, 4)
    d, t = config.latent_dim, config.inference_steps
    params = {
        'encoder': encoder.init(k_enc, jnp.zeros((1, feature_dim - obs_dim)))['params'],
        'belief': belief.init(k_bel, jnp.zeros((1, t, d)), jnp.ones((1, t), bool))['params'],
        'classifiers': jax.vmap(lambda k: classifier.init(k, jnp.zeros((1, 2 * d)))['params'])(
            jax.random.split(k_cls, config.lookahead)),
    }
    return ContraBARState(params, optax.adam(config.lr).init(params), key)


def sample_batch(config: ContraBARConfig, key: jax.Array, features: jax.Array,
                 mask: jax.Array) -> Batch:
    """B episodes drawn uniformly from all N x M, and one step t < T for all of them."""
    n, m, h, f = features.shape
    steps = config.inference_steps + config.lookahead
    if h < steps:
        raise ValueError(f'episodes of {h} steps cannot hold inference_steps + lookahead = '
                         f'{steps}')
    k_episode, k_step = jax.random.split(key)
    episode = jax.random.randint(k_episode, (config.batch,), 0, n * m)
    x = features.reshape(n * m, h, f)[episode, :steps]
    valid = mask.reshape(n * m, h)[episode, :steps]
    t = jax.random.randint(k_step, (), 0, config.inference_steps)
    return Batch(jnp.where(valid[..., None], x, 0.0), valid, t, episode)


def loss_fn(params: dict, config: ContraBARConfig, batch: Batch) -> tuple[jax.Array, dict]:
    """InfoNCE of b_t against e_{t+k} of every episode in the batch, averaged over k."""
    encoder, belief, _ = _networks(config)
    e = encoder.apply({'params': params['encoder']},
                      step_inputs(params, batch.features))                   # [B, T + K, d]
    t_max = config.inference_steps
    b = belief.apply({'params': params['belief']}, e[:, :t_max], batch.valid[:, :t_max])
    rows = jnp.arange(batch.episode.shape[0])
    c = b[:, batch.t]                                                        # [B, d]
    target = batch.t + jnp.arange(1, config.lookahead + 1)                   # [K]
    x = jnp.moveaxis(e[:, target], 1, 0)                                     # [K, B, d]
    target_valid = batch.valid[:, target].T                                  # [K, B]
    logits = jax.vmap(score_pairs, in_axes=(0, None, 0, None))(params['classifiers'], c, x,
                                                                None)         # [K, B, B]
    row_valid = batch.valid[:, batch.t] & target_valid
    # A row's positive, and no other copy of its own episode, among the candidates.
    distinct = (batch.episode[:, None] != batch.episode[None, :]) | jnp.eye(len(rows), dtype=bool)

    def one_k(logits_k: jax.Array, valid_k: jax.Array, row_valid_k: jax.Array):
        return contrastive_loss(logits_k, valid_k[None, :] & distinct, rows, row_valid_k)

    losses, metrics = jax.vmap(one_k)(logits, target_valid, row_valid)
    loss = losses.mean()
    return loss, {'loss': loss, 'accuracy': metrics['accuracy'].mean()}


def make_update(config: ContraBARConfig) -> Callable[[ContraBARState, jax.Array, jax.Array],
                                                     tuple[ContraBARState, dict]]:
    """update(state, features, mask): updates_per_call Adam steps (lax.scan), batches sampled
    on the device. Metrics are per update, [updates_per_call]."""
    optimizer = optax.adam(config.lr)

    def one_update(state: ContraBARState, features: jax.Array, mask: jax.Array):
        key, batch_key = jax.random.split(state.key)
        batch = sample_batch(config, batch_key, features, mask)
        grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params, config, batch)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        return ContraBARState(optax.apply_updates(state.params, updates), opt_state, key), metrics

    def update(state: ContraBARState, features: jax.Array, mask: jax.Array):
        return jax.lax.scan(lambda s, _: one_update(s, features, mask), state,
                            length=config.updates_per_call)

    return update


@functools.partial(jax.jit, static_argnames=('config', 'chunk'))
def encode_episodes(config: ContraBARConfig, params: dict, features: jax.Array,
                    mask: jax.Array, chunk: int = 64) -> jax.Array:
    """The belief of every episode [N, M, d]: the GRU after its first T valid steps (0 if none).
    A mask of an episode's first t steps gives the belief after t steps, as a policy would hold
    it during the episode."""
    encoder, belief, _ = _networks(config)
    t = config.inference_steps

    def encode(args: tuple[jax.Array, jax.Array]) -> jax.Array:
        x, valid = args[0][..., :t, :], args[1][..., :t]
        e = encoder.apply({'params': params['encoder']},
                          step_inputs(params, jnp.where(valid[..., None], x, 0.0)))
        return belief.apply({'params': params['belief']}, e, valid)[..., -1, :]

    return jax.lax.map(encode, (features, mask), batch_size=chunk)
