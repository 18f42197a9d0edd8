"""VRNN: a dynamic VAE over the episodes of a deployment, in the manner of LILAC (Xie et al. 2021).

Episode i of a deployment has a latent z_i. An LSTM carries h_{i-1} over the episodes before i:
the learned sequential prior p(z_i | h_{i-1}) is a ReLU layer and linear heads for mu and
log sigma^2 on h_{i-1}; the posterior q(z_i | x_i, h_{i-1}) a two-layer ReLU MLP on
concat(x_i, h_{i-1}), where x_i pools phi_x (a ReLU layer) over E transitions of episode i; then
h_i = LSTM(h_{i-1}, concat(x_i, phi_z(z_i))) (Chung et al. 2015). The decoder reconstructs the
reward (or, where the transition function changes, s' - s) of D *other* transitions of episode i
from their (s, a) and phi_z(z_i), which enters its second layer (borel.Decoder): encoding some
transitions and decoding others keeps the encoder from learning the reward or transition
function itself (paper, appendix C). Loss per episode: squared error + beta KL(q || p), the
target divided by its spread in the training data (borel.target_scale).

An episode's latent is the posterior mean with x_i pooled over all its valid steps and the
filter run on the posterior means; `forecasts` gives the prior's mean after each episode, the
method's own forecast of the next latent (LILAC's rolled-forward prior). Training filters whole
deployments from their first episode, so a forecast is only what was trained when it is made
the same way: after every episode before it, not after a window of the last few.

Departures: the paper's VRNN encodes one transition; this encoder pools E = 8 (E = 1 is in the
grid), so that the latent of a whole episode, pooled over all its steps, is close to what it was
trained on. At evaluation the paper conditions on a dataset latent of an episode with the same
true z (a semi-oracle); this module gives the posterior and the prior, and leaves that choice
to the caller. LILAC's SAC is TD3+BC here.

Reduced grid, drawn from the paper's table (units {128, 256}, decoder layers {2, 3},
beta {1e-4 .. 1e-7, 0}, d {4, 8}): units {128}, decoder layers {2}, beta {1e-4, 1e-5},
d {4, 8}, and E {1, 8}. Chosen: units 128 and 2 decoder layers (the cheaper ends, for a CPU),
d 4 (COSPA's), beta 1e-4, E 8; LSTM 64 units, D = 8, Adam 1e-3, 16 deployments (all their
episodes) per update. Not yet searched on the tasks: on tests/test_baselines.py's toy the
posterior mean's linear probe of z reaches about 0.9 after 600 updates.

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

from cospa_core.baselines.borel import Decoder, decoder_io, gaussian_kl, sample_steps
from cospa_core.config import VRNNConfig


class Gaussian(nn.Module):
    """`layers` ReLU layers, then linear heads: (mu, logvar), each [..., d]."""

    hidden: int
    layers: int
    latent_dim: int

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        for _ in range(self.layers):
            x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(self.latent_dim)(x), nn.Dense(self.latent_dim)(x)


class EpisodeStep(nn.Module):
    """One episode of the filter: prior, posterior, z, then the LSTM's next carry. An episode
    with no valid step keeps the carry."""

    hidden: int
    latent_dim: int
    lstm_size: int

    @nn.compact
    def __call__(self, carry: tuple[jax.Array, jax.Array],
                 inputs: tuple[jax.Array, jax.Array, jax.Array]
                 ) -> tuple[tuple[jax.Array, jax.Array], tuple[jax.Array, ...]]:
        pooled, valid, noise = inputs                     # [B, hidden], [B], [B, d]
        prior = Gaussian(self.hidden, 1, self.latent_dim, name='prior')
        prior_mu, prior_logvar = prior(carry[1])
        mu, logvar = Gaussian(self.hidden, 2, self.latent_dim, name='posterior')(
            jnp.concatenate([pooled, carry[1]], -1))
        z = mu + jnp.exp(0.5 * logvar) * noise
        phi_z = nn.relu(nn.Dense(self.hidden, name='phi_z')(z))
        new, _ = nn.OptimizedLSTMCell(self.lstm_size, name='lstm')(
            carry, jnp.concatenate([pooled, phi_z], -1))
        carry = jax.tree.map(lambda a, b: jnp.where(valid[:, None], a, b), new, carry)
        return carry, (mu, logvar, prior_mu, prior_logvar, phi_z, prior(carry[1])[0])


class Filter(nn.Module):
    """Transitions [B, M, S, F] of every episode (valid [B, M, S]) and noise [B, M, d] ->
    per episode (mu, logvar, prior mu, prior logvar, phi_z(z), the next episode's prior mu)."""

    hidden: int
    latent_dim: int
    lstm_size: int

    @nn.compact
    def __call__(self, x: jax.Array, valid: jax.Array, noise: jax.Array
                 ) -> tuple[jax.Array, ...]:
        phi_x = nn.relu(nn.Dense(self.hidden, name='phi_x')(x))
        weight = valid[..., None].astype(phi_x.dtype)
        pooled = (phi_x * weight).sum(-2) / jnp.maximum(weight.sum(-2), 1.0)   # [B, M, hidden]
        scan = nn.scan(EpisodeStep, variable_broadcast='params', split_rngs={'params': False},
                       in_axes=1, out_axes=1)
        zeros = jnp.zeros(x.shape[:1] + (self.lstm_size,), x.dtype)
        _, outputs = scan(self.hidden, self.latent_dim, self.lstm_size)(
            (zeros, zeros), (pooled, valid.any(-1), noise))
        return outputs


class VRNNState(NamedTuple):
    params: dict  # {'filter', 'decoder'}
    opt_state: optax.OptState
    key: jax.Array


class Batch(NamedTuple):
    """B deployments, all M episodes: E transitions to encode and D others to decode."""

    encoded: jax.Array        # [B, M, E, F], zero where invalid
    encoded_valid: jax.Array  # bool [B, M, E]
    decoded: jax.Array        # [B, M, D, F], zero where invalid
    decoded_valid: jax.Array  # bool [B, M, D]


def _networks(config: VRNNConfig, out: int) -> tuple[Filter, Decoder]:
    return (Filter(config.hidden, config.latent_dim, config.lstm_size),
            Decoder(config.hidden, config.decoder_layers, out))


@functools.partial(jax.jit, static_argnames=('config', 'feature_dim', 'obs_dim'))
def init(config: VRNNConfig, key: jax.Array, feature_dim: int, obs_dim: int) -> VRNNState:
    """Fresh parameters and optimiser state; vmap over keys for several seeds."""
    key, k_filter, k_dec = jax.random.split(key, 3)
    inputs, target = decoder_io(jnp.zeros((1, feature_dim)), obs_dim, config.decode)
    filter_, decoder = _networks(config, target.shape[-1])
    e = config.encoder_steps
    params = {
        'filter': filter_.init(k_filter, jnp.zeros((1, 1, e, feature_dim)),
                               jnp.ones((1, 1, e), bool), jnp.zeros((1, 1, config.latent_dim))),
        'decoder': decoder.init(k_dec, inputs, jnp.zeros((1, config.hidden))),
    }
    return VRNNState(params, optax.adam(config.lr).init(params), key)


def sample_batch(config: VRNNConfig, key: jax.Array, features: jax.Array,
                 mask: jax.Array) -> Batch:
    """B deployments drawn uniformly; in each episode E + D distinct valid steps, the first E
    encoded and the other D decoded."""
    steps = config.encoder_steps + config.decode_steps
    if mask.shape[-1] < steps:
        raise ValueError(f'episodes of {mask.shape[-1]} steps cannot hold encoder_steps + '
                         f'decode_steps = {steps} distinct steps')
    k_deployment, k_step = jax.random.split(key)
    deployment = jax.random.randint(k_deployment, (config.batch,), 0, features.shape[0])
    x, valid = features[deployment], mask[deployment]
    step, step_valid = sample_steps(k_step, valid, steps)
    x = jnp.take_along_axis(x, step[..., None], 2)
    x = jnp.where(step_valid[..., None], x, 0.0)
    e = config.encoder_steps
    return Batch(x[:, :, :e], step_valid[:, :, :e], x[:, :, e:], step_valid[:, :, e:])


def loss_fn(params: dict, config: VRNNConfig, batch: Batch, key: jax.Array, obs_dim: int,
            scale: jax.Array) -> tuple[jax.Array, dict]:
    """The negative ELBO per episode, averaged over the episodes with transitions to decode."""
    inputs, target = decoder_io(batch.decoded, obs_dim, config.decode)
    target = target / scale
    filter_, decoder = _networks(config, target.shape[-1])
    noise = jax.random.normal(key, batch.encoded.shape[:2] + (config.latent_dim,))
    mu, logvar, prior_mu, prior_logvar, phi_z, _ = filter_.apply(
        params['filter'], batch.encoded, batch.encoded_valid, noise)
    phi_z = jnp.broadcast_to(phi_z[:, :, None], inputs.shape[:3] + phi_z.shape[-1:])
    error = ((decoder.apply(params['decoder'], inputs, phi_z) - target) ** 2).sum(-1)
    weight = batch.decoded_valid.astype(error.dtype)
    reconstruction = (error * weight).sum(-1) / jnp.maximum(weight.sum(-1), 1.0)   # [B, M]
    kl = gaussian_kl(mu, logvar, prior_mu, prior_logvar)                          # [B, M]
    episodes = (batch.decoded_valid.any(-1) & batch.encoded_valid.any(-1)).astype(error.dtype)
    episodes = episodes / jnp.maximum(episodes.sum(), 1.0)
    loss = ((reconstruction + config.beta * kl) * episodes).sum()
    return loss, {'loss': loss, 'reconstruction': (reconstruction * episodes).sum(),
                  'kl': (kl * episodes).sum()}


def make_update(config: VRNNConfig, obs_dim: int, scale: jax.Array) -> Callable[
        [VRNNState, jax.Array, jax.Array], tuple[VRNNState, dict]]:
    """update(state, features, mask): updates_per_call Adam steps (lax.scan), batches sampled
    on the device; `scale` is the training data's borel.target_scale. Metrics are per update,
    [updates_per_call]."""
    optimizer = optax.adam(config.lr)

    def one_update(state: VRNNState, features: jax.Array, mask: jax.Array):
        key, batch_key, noise_key = jax.random.split(state.key, 3)
        batch = sample_batch(config, batch_key, features, mask)
        grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params, config, batch, noise_key,
                                                         obs_dim, scale)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        return VRNNState(optax.apply_updates(state.params, updates), opt_state, key), metrics

    def update(state: VRNNState, features: jax.Array, mask: jax.Array):
        return jax.lax.scan(lambda s, _: one_update(s, features, mask), state,
                            length=config.updates_per_call)

    return update


def _run_filter(config: VRNNConfig, params: dict, features: jax.Array, mask: jax.Array,
                chunk: int) -> tuple[jax.Array, jax.Array]:
    """(posterior means [N, M, d], the prior mean after each episode [N, M, d]): the filter on
    every valid step of each episode, z at the posterior mean."""
    filter_ = Filter(config.hidden, config.latent_dim, config.lstm_size)

    def run(args: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, jax.Array]:
        x, valid = args
        x = jnp.where(valid[..., None], x, 0.0)[None]
        noise = jnp.zeros((1, x.shape[1], config.latent_dim))
        mu, *_, next_prior = filter_.apply(params['filter'], x, valid[None], noise)
        return mu[0], next_prior[0]

    return jax.lax.map(run, (features, mask), batch_size=chunk)


@functools.partial(jax.jit, static_argnames=('config', 'chunk'))
def encode_episodes(config: VRNNConfig, params: dict, features: jax.Array, mask: jax.Array,
                    chunk: int = 64) -> jax.Array:
    """The posterior mean latent of every episode [N, M, d], filtering each deployment from its
    first episode."""
    return _run_filter(config, params, features, mask, chunk)[0]


@functools.partial(jax.jit, static_argnames=('config', 'chunk'))
def forecasts(config: VRNNConfig, params: dict, features: jax.Array, mask: jax.Array,
              chunk: int = 64) -> jax.Array:
    """The learned prior's mean after each episode [N, M, d]: [:, i] forecasts episode i + 1
    from episodes 0 .. i, the filter run from each deployment's first episode, as in training.
    An episode with no valid step keeps the carry, so with the episodes not yet played masked
    out, [:, -1] is the forecast after those played."""
    return _run_filter(config, params, features, mask, chunk)[1]
