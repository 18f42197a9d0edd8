"""Contrastive predictive coding over episodes (paper section 3 and appendix B.1).

g_enc encodes every transition concat(s, a, r, s'); an episode's code z~_i is the masked mean of
its transition encodings. The GRU g_ar summarises the codes of the N_cpc context episodes
i-N_cpc+1 .. i into c_i, and the classifier f(c_i, z~) must pick the same deployment's episode
i+k among the episodes i+k of the other deployments in the batch (InfoNCE, softmax
cross-entropy). Where several archives train together (a behaviour policy's and the deployed
policy's own), the negatives come from the row's own archive only: otherwise which policy
played an episode would tell the positive apart, and the code would learn the policy beside z.
The episode codes, not c_i, are the inferred hidden parameter. Unlike the reference code,
g_ar really has gru_size units (not d) and the loss is softmax InfoNCE over all in-batch
negatives (its sigmoid loss and 10 shared negatives remain options).

With `dynamics_weight` > 0 (not the paper's) a forward model also reads the code: from half of
each episode's sampled steps it must predict the other half's (r, s' - s) given (s, a). InfoNCE
alone only asks that episodes of different drift be told apart, so it may space the drift's
values about alike, as one-hot does; the forward model, a smooth function of the code, pulls
the codes of similar dynamics together. On Barkour-Wear it lays the wear levels out in z's order,
and yet COSPA's return does not rise (docs/results.md, "How z enters the policy").

Inputs are standardised transition features [N, M, H, F] and a step mask [N, M, H]
(deployments.transition_features + Normalizer). Steps outside the mask never enter the
computation, so padding may hold anything, NaN included.
"""
from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from cospa_core.config import CPCConfig
from cospa_core.networks import MLP

PAIRS_PER_BLOCK = 4096  # (row, candidate) pairs scored at once: [4096, hidden] fits in cache


class Context(nn.Module):
    """g_ar: a GRU run over the context codes [..., T, d] from a zero carry; the last carry."""

    size: int

    @nn.compact
    def __call__(self, codes: jax.Array) -> jax.Array:
        cell = nn.GRUCell(self.size)
        carry = jnp.zeros(codes.shape[:-2] + (self.size,), codes.dtype)
        for t in range(codes.shape[-2]):
            carry, _ = cell(carry, codes[..., t, :])
        return carry


class CPCState(NamedTuple):
    params: dict  # {'encoder', 'context', 'classifier'}
    opt_state: optax.OptState
    key: jax.Array


class Batch(NamedTuple):
    """One update's rows: N_cpc context episodes and the positive episode of one deployment."""

    features: jax.Array    # [B, N_cpc + 1, S, F]: sampled valid steps, zero where none
    valid: jax.Array       # bool [B, N_cpc + 1]: the episode has a valid step
    deployment: jax.Array  # int [B]
    archive: jax.Array     # int [B]: the archive of the row's deployment
    candidates: jax.Array  # int [B, C]: the rows whose positive is a candidate of row b
    labels: jax.Array      # int [B]: the column of row b's own positive in candidates


def _networks(config: CPCConfig) -> tuple[MLP, Context, MLP]:
    return MLP(config.hidden, config.latent_dim), Context(config.gru_size), MLP(config.hidden, 1)


@functools.partial(jax.jit, static_argnames=('config', 'feature_dim', 'obs_dim'))
def init(config: CPCConfig, key: jax.Array, feature_dim: int,
         obs_dim: int | None = None) -> CPCState:
    """Fresh parameters and optimiser state; vmap over keys for several seeds. `obs_dim`
    splits concat(s, a, r, s') for the forward model, which only dynamics_weight > 0 has."""
    encoder, context, classifier = _networks(config)
    d = config.latent_dim
    params = {}
    if config.dynamics_weight > 0:
        if obs_dim is None:
            raise ValueError('dynamics_weight > 0: init needs obs_dim, to split the features')
        # Its output size, r and s' - s, tells dynamics_loss where s' starts.
        params['dynamics'] = MLP(config.hidden, obs_dim + 1).init(
            jax.random.fold_in(key, 1), jnp.zeros((1, feature_dim - obs_dim - 1 + d)))['params']
    key, k_enc, k_ctx, k_cls = jax.random.split(key, 4)
    params.update({
        'encoder': encoder.init(k_enc, jnp.zeros((1, feature_dim)))['params'],
        'context': context.init(k_ctx, jnp.zeros((1, config.context, d)))['params'],
        'classifier': classifier.init(k_cls, jnp.zeros((1, config.gru_size + d)))['params'],
    })
    return CPCState(params, optax.adam(config.lr).init(params), key)


def sample_batch(config: CPCConfig, key: jax.Array, features: jax.Array,
                 mask: jax.Array, archive: jax.Array | None = None) -> Batch:
    """Rows of (deployment, i ~ U{N_cpc-1 .. M-1-k}) (0-based), with S valid steps drawn with
    replacement from each of the row's episodes i-N_cpc+1 .. i and i+k. `archive` [N] is the
    archive of each deployment (default: one archive)."""
    n, m, h = mask.shape
    if m < config.context + config.offset:
        raise ValueError(f'{m} episodes per deployment cannot hold {config.context} context '
                         f'episodes and a positive {config.offset} later')
    b, s = config.batch, config.steps_per_episode
    k_dep, k_ep, k_step, k_neg = jax.random.split(key, 4)
    deployment = jax.random.randint(k_dep, (b,), 0, n)
    i = jax.random.randint(k_ep, (b, 1), config.context - 1, m - config.offset)
    episode = jnp.concatenate([i + jnp.arange(1 - config.context, 1), i + config.offset], 1)
    step_mask = mask[deployment[:, None], episode]  # [B, E, H]
    count = step_mask.sum(-1)
    # The r-th valid step (r uniform below the count) is the first whose running count exceeds r.
    rank = jax.random.randint(k_step, count.shape + (s,), 0, jnp.maximum(count, 1)[..., None])
    step = (jnp.cumsum(step_mask, -1)[..., None, :] <= rank[..., None]).sum(-1)
    x = features[deployment[:, None, None], episode[..., None], jnp.minimum(step, h - 1)]
    valid = count > 0
    x = jnp.where(valid[..., None, None], x, 0.0)
    rows = jnp.arange(b)
    if config.n_negatives is None:
        candidates, labels = jnp.broadcast_to(rows, (b, b)), rows
    else:  # the reference's scheme: offsets shared by the batch, never the row itself
        offsets = 1 + jax.random.permutation(k_neg, b - 1)[:config.n_negatives]
        candidates = (rows[:, None] + jnp.concatenate([jnp.zeros(1, int), offsets])) % b
        labels = jnp.zeros(b, int)
    archive = jnp.zeros(n, int) if archive is None else archive
    return Batch(x, valid, deployment, archive[deployment], candidates, labels)


def score_pairs(classifier_params: dict, c: jax.Array, x: jax.Array,
                candidates: jax.Array | None) -> jax.Array:
    """f(c_b, x_j) for each row b and each j in candidates[b] (None: every row), [B, C].

    f's first layer is linear in concat(c, x), so W_c c + bias and W_x x are computed once per row
    and broadcast-added; concat(c, x) never materialises for the B x C pairs. The pairs are
    scored a few rows at a time, each block rematerialised in the backward pass, so that the
    [rows, C, hidden] activations stay in cache: about 3x faster than one [B, C, hidden] pass.
    """
    first, second, out = (classifier_params[f'Dense_{j}'] for j in range(3))
    hc = c @ first['kernel'][:c.shape[-1]] + first['bias']
    hx = x @ first['kernel'][c.shape[-1]:]
    b = c.shape[0]
    n_candidates = b if candidates is None else candidates.shape[1]
    rows = math.gcd(b, max(1, PAIRS_PER_BLOCK // n_candidates))

    def block(hc_rows: jax.Array, hx_rows: jax.Array) -> jax.Array:
        h = nn.relu(hc_rows[:, None] + hx_rows)
        h = nn.relu(h @ second['kernel'] + second['bias'])
        return (h @ out['kernel'] + out['bias'])[..., 0]

    hc_blocks = hc.reshape(b // rows, rows, -1)
    if candidates is None:
        scores = jax.lax.map(jax.checkpoint(lambda h: block(h, hx[None])), hc_blocks)
    else:
        scores = jax.lax.map(jax.checkpoint(lambda args: block(args[0], hx[args[1]])),
                             (hc_blocks, candidates.reshape(b // rows, rows, -1)))
    return scores.reshape(b, n_candidates)


def contrastive_loss(logits: jax.Array, valid: jax.Array, labels: jax.Array,
                     row_valid: jax.Array, kind: str = 'infonce') -> tuple[jax.Array, dict]:
    """Mean loss over valid rows of logits [B, C] whose positive sits in column labels[b].

    valid [B, C] marks the candidates that count; row_valid [B] the rows that count.
    """
    is_positive = jnp.arange(logits.shape[1]) == labels[:, None]
    valid = valid | is_positive  # keeps masked rows finite; they get weight 0 below
    positive = jnp.take_along_axis(logits, labels[:, None], 1)[:, 0]
    if kind == 'infonce':
        per_row = jax.nn.logsumexp(logits, axis=1, where=valid) - positive
    else:
        bce = optax.sigmoid_binary_cross_entropy(logits, is_positive.astype(logits.dtype))
        per_row = jnp.where(valid, bce, 0.0).sum(1) / valid.sum(1)
    correct = jnp.argmax(jnp.where(valid, logits, -jnp.inf), 1) == labels
    weight = row_valid / jnp.maximum(row_valid.sum(), 1)
    loss = (per_row * weight).sum()
    return loss, {'loss': loss, 'accuracy': (correct * weight).sum()}


def dynamics_loss(params: dict, config: CPCConfig, batch: Batch) -> jax.Array:
    """The forward model's mean squared error on (r, s' - s) of each valid episode's second
    half of steps, given (s, a) and the code of its first half, which never sees them."""
    encoder = MLP(config.hidden, config.latent_dim)
    obs_dim = params['dynamics']['Dense_2']['bias'].shape[0] - 1
    half = config.steps_per_episode // 2
    code = encoder.apply({'params': params['encoder']}, batch.features[..., :half, :]).mean(-2)
    seen = batch.features[..., half:, :]
    state_action, reward = seen[..., :-obs_dim - 1], seen[..., -obs_dim - 1:-obs_dim]
    target = jnp.concatenate([reward, seen[..., -obs_dim:] - seen[..., :obs_dim]], -1)
    code = jnp.broadcast_to(code[..., None, :], seen.shape[:-1] + code.shape[-1:])
    forecast = MLP(config.hidden, obs_dim + 1).apply(
        {'params': params['dynamics']}, jnp.concatenate([state_action, code], -1))
    weight = batch.valid.astype(seen.dtype)
    error = ((forecast - target) ** 2).mean((-2, -1))  # [B, E]
    return (error * weight).sum() / jnp.maximum(weight.sum(), 1.0)


def loss_fn(params: dict, config: CPCConfig, batch: Batch) -> tuple[jax.Array, dict]:
    """The CPC loss of one batch; negatives from the row's own deployment, or from another
    archive than the row's, are dropped. With dynamics_weight > 0, plus the forward model's."""
    encoder, context, _ = _networks(config)
    codes = encoder.apply({'params': params['encoder']}, batch.features).mean(-2)  # [B, E, d]
    c = context.apply({'params': params['context']}, codes[:, :-1])
    logits = score_pairs(params['classifier'], c, codes[:, -1],
                         None if config.n_negatives is None else batch.candidates)
    same_deployment = batch.deployment[batch.candidates] == batch.deployment[:, None]
    own = jnp.arange(batch.candidates.shape[1]) == batch.labels[:, None]
    same_archive = batch.archive[batch.candidates] == batch.archive[:, None]
    candidate_valid = batch.valid[batch.candidates, -1] & (own | (~same_deployment & same_archive))
    loss, metrics = contrastive_loss(logits, candidate_valid, batch.labels,
                                     batch.valid.all(-1), config.loss)
    if config.dynamics_weight > 0:
        dynamics = dynamics_loss(params, config, batch)
        loss, metrics = loss + config.dynamics_weight * dynamics, {**metrics, 'dynamics': dynamics}
    return loss, metrics


def make_update(config: CPCConfig) -> Callable[..., tuple[CPCState, dict]]:
    """update(state, features, mask, archive=None): updates_per_call Adam steps (lax.scan),
    batches sampled on the device. Metrics are per update, [updates_per_call]."""
    optimizer = optax.adam(config.lr)

    def one_update(state: CPCState, features: jax.Array, mask: jax.Array,
                   archive: jax.Array | None):
        key, batch_key = jax.random.split(state.key)
        batch = sample_batch(config, batch_key, features, mask, archive)
        grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params, config, batch)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        return CPCState(optax.apply_updates(state.params, updates), opt_state, key), metrics

    def update(state: CPCState, features: jax.Array, mask: jax.Array,
               archive: jax.Array | None = None):
        return jax.lax.scan(lambda s, _: one_update(s, features, mask, archive), state,
                            length=config.updates_per_call)

    return update
