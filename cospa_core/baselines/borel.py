"""BOReL-- (Dorfman et al. 2021 without its remedies): a VariBAD-style VAE belief over one episode.

A recurrent encoder (two ReLU layers on each transition concat(s, a, r, s'), a GRU, linear heads
for mu and log sigma^2) turns the first T transitions of an episode into posteriors q_0 .. q_T
(q_0 from the zero carry: the prior belief). As in VariBAD, every posterior decodes transitions
of the whole episode, past and future: a sample z_t ~ q_t and (s, a) of D other steps go into a
decoder of the reward (or, where the transition function changes, of s' - s) whose latent
enters at its second layer (paper, appendix C). Loss: the squared error plus
beta KL(q_t || q_{t-1}), with q_{-1} = N(0, I). An episode's belief is mu_T: the paper freezes
the latent after the first T steps, and the policy sees mu only.

What makes it "--": no reward relabelling (it needs every task's reward function) and no policy
replaying (it needs a behaviour policy per z); the VAE is trained offline once, then TD3+BC runs
on (s, mu), as in the notes' minus variant (TD3+BC instead of BOReL's SAC, for a fair
comparison). Other departures: D decoded steps are drawn per episode, not the whole trajectory,
and all T + 1 ELBO terms are kept (VariBAD subsamples them).

Reduced grid, drawn from the paper's table (units {128, 256}, decoder layers {2, 3},
beta {1e-4 .. 1e-7, 0}, d {4, 8}): units {128}, decoder layers {2}, beta {1e-4, 1e-5}, d {4, 8}.
Chosen: units 128 and 2 decoder layers (the cheaper ends, for a CPU), d 4 (COSPA's), beta 1e-4.
Not yet searched on the tasks: on tests/test_baselines.py's toy (600 updates, tiny networks)
beta 1e-4 and 1e-5 gave a linear probe of z of about 0.67, and 1e-2, outside the paper's grid,
0.92 (the KL to the previous belief keeps mu smooth in z). T = 10, the paper's shortest
truncation; D = 16; Adam 1e-3, VariBAD's VAE learning rate. The decoder's target is divided
by its per-dimension standard deviation over the training steps (`target_scale`), so that every
dimension weighs alike: in Ant-Weight's data the spread of s' - s (standardised states) runs
from 0.18 (the orientation) to 1.3 (the velocities), and unscaled the velocities would drown
the orientation.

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

from cospa_core.config import BORELConfig


def decoder_io(features: jax.Array, obs_dim: int, decode: str) -> tuple[jax.Array, jax.Array]:
    """(decoder input (s, a), target r or s' - s) of transition features concat(s, a, r, s'),
    before `target_scale`."""
    split = features.shape[-1] - obs_dim - 1   # obs_dim + act_dim
    state_action = features[..., :split]
    if decode == 'reward':
        return state_action, features[..., split:split + 1]
    return state_action, features[..., -obs_dim:] - features[..., :obs_dim]


@functools.partial(jax.jit, static_argnames=('obs_dim', 'decode'))
def target_scale(features: jax.Array, mask: jax.Array, obs_dim: int, decode: str) -> jax.Array:
    """The decoder target's standard deviation per dimension over the valid steps (1 where it
    is constant): the decoder reconstructs target / target_scale."""
    _, target = decoder_io(features, obs_dim, decode)
    valid = mask[..., None].astype(bool)
    axes = tuple(range(target.ndim - 1))
    count = jnp.maximum(valid.sum(axes), 1.0)
    target = jnp.where(valid, target, 0.0)  # padding may hold anything, NaN included
    mean = target.sum(axes) / count
    var = jnp.where(valid, (target - mean) ** 2, 0.0).sum(axes) / count
    std = jnp.sqrt(var)
    return jnp.where(std > 1e-6, std, 1.0)


def sample_steps(key: jax.Array, mask: jax.Array, count: int) -> tuple[jax.Array, jax.Array]:
    """`count` distinct steps of each episode, valid ones first, in random order: (step index
    [..., count], valid [..., count]); an episode with fewer valid steps pads with invalid ones."""
    score = jnp.where(mask, jax.random.uniform(key, mask.shape), -1.0)
    _, step = jax.lax.top_k(score, count)
    return step, jnp.take_along_axis(mask, step, -1)


def gaussian_kl(mu: jax.Array, logvar: jax.Array, prior_mu: jax.Array,
                prior_logvar: jax.Array) -> jax.Array:
    """KL(N(mu, e^logvar) || N(prior_mu, e^prior_logvar)) of diagonal Gaussians, summed over d."""
    return 0.5 * (prior_logvar - logvar + (jnp.exp(logvar) + (mu - prior_mu) ** 2)
                  / jnp.exp(prior_logvar) - 1.0).sum(-1)


class _MaskedGRUStep(nn.Module):
    size: int

    @nn.compact
    def __call__(self, carry: jax.Array, inputs: tuple[jax.Array, jax.Array]):
        x, valid = inputs
        new, _ = nn.GRUCell(self.size)(carry, x)
        carry = jnp.where(valid[..., None], new, carry)
        return carry, carry


class Recurrent(nn.Module):
    """A GRU over steps [..., T, e] from a zero carry; a step outside `valid` keeps the carry,
    so a belief stays frozen after an episode's last valid step. All carries [..., T, size]."""

    size: int

    @nn.compact
    def __call__(self, x: jax.Array, valid: jax.Array) -> jax.Array:
        scan = nn.scan(_MaskedGRUStep, variable_broadcast='params', split_rngs={'params': False})
        carry = jnp.zeros(x.shape[:-2] + (self.size,), x.dtype)
        _, carries = scan(self.size)(carry, (jnp.moveaxis(x, -2, 0), jnp.moveaxis(valid, -1, 0)))
        return jnp.moveaxis(carries, 0, -2)


class Encoder(nn.Module):
    """Transitions [..., T, F] -> (mu, logvar) of q_0 .. q_T, each [..., T + 1, d]."""

    hidden: int
    gru_size: int
    latent_dim: int

    @nn.compact
    def __call__(self, x: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = nn.relu(nn.Dense(self.hidden)(x))
        x = nn.relu(nn.Dense(self.hidden)(x))
        carries = Recurrent(self.gru_size)(x, valid)
        carries = jnp.concatenate([jnp.zeros_like(carries[..., :1, :]), carries], -2)
        return nn.Dense(self.latent_dim)(carries), nn.Dense(self.latent_dim)(carries)


class Decoder(nn.Module):
    """(s, a) [..., in] and a latent [..., d] -> the target [..., out]; the latent enters the
    second of `layers` ReLU layers (paper, appendix C)."""

    hidden: int
    layers: int
    out: int

    @nn.compact
    def __call__(self, x: jax.Array, z: jax.Array) -> jax.Array:
        x = nn.relu(nn.Dense(self.hidden)(x))
        x = jnp.concatenate([x, z], -1)
        for _ in range(self.layers - 1):
            x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(self.out)(x)


class BORELState(NamedTuple):
    params: dict  # {'encoder', 'decoder'}
    opt_state: optax.OptState
    key: jax.Array


class Batch(NamedTuple):
    """Episodes: their first T steps for the encoder and D steps anywhere for the decoder."""

    encoded: jax.Array         # [B, T, F]
    encoded_valid: jax.Array   # bool [B, T]
    decoded: jax.Array         # [B, D, F]
    decoded_valid: jax.Array   # bool [B, D]


def _networks(config: BORELConfig, out: int) -> tuple[Encoder, Decoder]:
    return (Encoder(config.hidden, config.gru_size, config.latent_dim),
            Decoder(config.hidden, config.decoder_layers, out))


@functools.partial(jax.jit, static_argnames=('config', 'feature_dim', 'obs_dim'))
def init(config: BORELConfig, key: jax.Array, feature_dim: int, obs_dim: int) -> BORELState:
    """Fresh parameters and optimiser state; vmap over keys for several seeds."""
    key, k_enc, k_dec = jax.random.split(key, 3)
    inputs, target = decoder_io(jnp.zeros((1, feature_dim)), obs_dim, config.decode)
    encoder, decoder = _networks(config, target.shape[-1])
    t = config.inference_steps
    params = {
        'encoder': encoder.init(k_enc, jnp.zeros((1, t, feature_dim)), jnp.ones((1, t), bool)),
        'decoder': decoder.init(k_dec, inputs, jnp.zeros((1, config.latent_dim))),
    }
    return BORELState(params, optax.adam(config.lr).init(params), key)


def sample_batch(config: BORELConfig, key: jax.Array, features: jax.Array,
                 mask: jax.Array) -> Batch:
    """B episodes drawn uniformly from all N x M; D distinct valid steps of each to decode."""
    n, m, h, f = features.shape
    t = config.inference_steps
    if h < t:
        raise ValueError(f'episodes of {h} steps are shorter than inference_steps = {t}')
    k_episode, k_step = jax.random.split(key)
    episode = jax.random.randint(k_episode, (config.batch,), 0, n * m)
    x, valid = features.reshape(n * m, h, f)[episode], mask.reshape(n * m, h)[episode]
    step, decoded_valid = sample_steps(k_step, valid, config.decode_steps)
    decoded = jnp.take_along_axis(x, step[..., None], 1)
    return Batch(jnp.where(valid[:, :t, None], x[:, :t], 0.0), valid[:, :t],
                 jnp.where(decoded_valid[..., None], decoded, 0.0), decoded_valid)


def loss_fn(params: dict, config: BORELConfig, batch: Batch, key: jax.Array, obs_dim: int,
            scale: jax.Array) -> tuple[jax.Array, dict]:
    """The negative ELBO of a batch, averaged over its T + 1 posteriors and valid episodes."""
    inputs, target = decoder_io(batch.decoded, obs_dim, config.decode)
    target = target / scale
    encoder, decoder = _networks(config, target.shape[-1])
    mu, logvar = encoder.apply(params['encoder'], batch.encoded, batch.encoded_valid)
    z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape)        # [B, T + 1, d]
    shape = z.shape[:2] + inputs.shape[1:]                                     # [B, T + 1, D, .]
    predicted = decoder.apply(params['decoder'], jnp.broadcast_to(inputs[:, None], shape),
                              jnp.broadcast_to(z[:, :, None], shape[:3] + z.shape[-1:]))
    error = ((predicted - target[:, None]) ** 2).sum(-1)                      # [B, T + 1, D]
    weight = batch.decoded_valid[:, None].astype(error.dtype)
    reconstruction = (error * weight).sum(-1) / jnp.maximum(weight.sum(-1), 1.0)
    previous_mu = jnp.concatenate([jnp.zeros_like(mu[:, :1]), mu[:, :-1]], 1)
    previous_logvar = jnp.concatenate([jnp.zeros_like(logvar[:, :1]), logvar[:, :-1]], 1)
    kl = gaussian_kl(mu, logvar, previous_mu, previous_logvar)               # [B, T + 1]
    rows = batch.decoded_valid.any(-1).astype(error.dtype)
    rows = rows / jnp.maximum(rows.sum(), 1.0)
    per_row = (reconstruction + config.beta * kl).mean(-1)
    loss = (per_row * rows).sum()
    return loss, {'loss': loss, 'reconstruction': (reconstruction.mean(-1) * rows).sum(),
                  'kl': (kl.mean(-1) * rows).sum()}


def make_update(config: BORELConfig, obs_dim: int, scale: jax.Array) -> Callable[
        [BORELState, jax.Array, jax.Array], tuple[BORELState, dict]]:
    """update(state, features, mask): updates_per_call Adam steps (lax.scan), batches sampled
    on the device; `scale` is the training data's `target_scale`. Metrics are per update,
    [updates_per_call]."""
    optimizer = optax.adam(config.lr)

    def one_update(state: BORELState, features: jax.Array, mask: jax.Array):
        key, batch_key, noise_key = jax.random.split(state.key, 3)
        batch = sample_batch(config, batch_key, features, mask)
        grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params, config, batch, noise_key,
                                                         obs_dim, scale)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        return BORELState(optax.apply_updates(state.params, updates), opt_state, key), metrics

    def update(state: BORELState, features: jax.Array, mask: jax.Array):
        return jax.lax.scan(lambda s, _: one_update(s, features, mask), state,
                            length=config.updates_per_call)

    return update


@functools.partial(jax.jit, static_argnames=('config', 'chunk'))
def encode_episodes(config: BORELConfig, params: dict, features: jax.Array, mask: jax.Array,
                    chunk: int = 64) -> jax.Array:
    """The belief mu_T of every episode [N, M, d]: after its first T valid steps (the prior
    belief if none). A mask of an episode's first t steps gives the belief after t steps, as a
    policy would hold it during the episode."""
    encoder = Encoder(config.hidden, config.gru_size, config.latent_dim)
    t = config.inference_steps

    def encode(args: tuple[jax.Array, jax.Array]) -> jax.Array:
        x, valid = args[0][..., :t, :], args[1][..., :t]
        mu, _ = encoder.apply(params['encoder'], jnp.where(valid[..., None], x, 0.0), valid)
        return mu[..., -1, :]

    return jax.lax.map(encode, (features, mask), batch_size=chunk)
