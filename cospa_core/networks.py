"""The actor and twin critic shared by the online behaviour TD3 and offline TD3+BC (and the
twin critic by SAC, whose Gaussian actor's mean is this actor).

Actions live in a normalised box [-1, 1]^act_dim; callers scale by the task's max_action.
Hidden layers use orthogonal init with gain sqrt(2) (ReLU); both Q heads use the same init
(the reference initialises its q2 head differently, which is an accident, not a choice).
"""
from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

HIDDEN_INIT = nn.initializers.orthogonal(math.sqrt(2.0))
HEAD_INIT = nn.initializers.orthogonal(1.0)


class Actor(nn.Module):
    """Deterministic policy s -> tanh(MLP(s)) in [-1, 1]."""

    hidden: tuple[int, ...]
    act_dim: int

    @nn.compact
    def __call__(self, obs: jax.Array, pre_tanh: bool = False) -> jax.Array:
        """The action; with `pre_tanh`, the output layer's value before the tanh."""
        x = obs
        for width in self.hidden:
            x = nn.relu(nn.Dense(width, kernel_init=HIDDEN_INIT)(x))
        x = nn.Dense(self.act_dim, kernel_init=HEAD_INIT, name='out')(x)
        return x if pre_tanh else jnp.tanh(x)


def actor_act_dim(actor_params: dict) -> int:
    """The action dimension an Actor's parameters were built for."""
    return actor_params['params']['out']['bias'].shape[-1]


class QNetwork(nn.Module):
    """Q(s, a) as an MLP on concat(s, action_scale * a); Dense -> LayerNorm -> ReLU when
    layer_norm. action_scale = the task's max_action feeds the action in the task's units."""

    hidden: tuple[int, ...]
    layer_norm: bool = False
    action_scale: float = 1.0

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        return scalar_mlp(jnp.concatenate([obs, self.action_scale * action], -1), self.hidden,
                          self.layer_norm)


class StateValue(nn.Module):
    """V(s), as QNetwork without the action: IQL's value."""

    hidden: tuple[int, ...]
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return scalar_mlp(obs, self.hidden, self.layer_norm)


def scalar_mlp(x: jax.Array, hidden: tuple[int, ...], layer_norm: bool) -> jax.Array:
    """Dense (-> LayerNorm) -> ReLU per hidden width, then one scalar; called inside a compact
    module, whose layers it creates."""
    for width in hidden:
        x = nn.Dense(width, kernel_init=HIDDEN_INIT)(x)
        if layer_norm:
            x = nn.LayerNorm()(x)
        x = nn.relu(x)
    return nn.Dense(1, kernel_init=HEAD_INIT)(x)[..., 0]


class DoubleCritic(nn.Module):
    """Two independent Q networks, (q1, q2), each [...] for inputs [..., dim]."""

    hidden: tuple[int, ...]
    layer_norm: bool = False
    action_scale: float = 1.0

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        q1 = QNetwork(self.hidden, self.layer_norm, self.action_scale, name='q1')(obs, action)
        q2 = QNetwork(self.hidden, self.layer_norm, self.action_scale, name='q2')(obs, action)
        return q1, q2


class MLP(nn.Module):
    """Two ReLU hidden layers and a linear output: g_enc (out = d) and f (out = 1)."""

    hidden: int
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.relu(nn.Dense(self.hidden)(x))
        x = nn.relu(nn.Dense(self.hidden)(x))
        return nn.Dense(self.out)(x)


class Predictor(nn.Module):
    """windows [..., N_c, d] -> the next code [..., d]."""

    latent_dim: int
    hidden: int
    gru_size: int

    @nn.compact
    def __call__(self, windows: jax.Array) -> jax.Array:
        x = nn.relu(nn.Dense(self.hidden)(windows))
        x = nn.relu(nn.Dense(self.hidden)(x))
        cell = nn.GRUCell(self.gru_size)
        carry = jnp.zeros(x.shape[:-2] + (self.gru_size,), x.dtype)
        for t in range(x.shape[-2]):
            carry, _ = cell(carry, x[..., t, :])
        return nn.Dense(self.latent_dim)(carry)
