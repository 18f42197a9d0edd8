"""The policy learner (TD3+BC, or IQL or ReBRAC where configured) on states augmented with
each method's episode input, every seed in one program.

A method's input (COSPA's code, the true z, a baseline's belief, or nothing) is tiled over its
episode's steps; buffers are standardised per seed; all seeds train at once (vmap), and each
seed's health is judged on its own buffer (cospa_core.analysis.diagnostics.seed_health).
`MethodResult` holds what a method's fit leaves: its seeds' arrays, diagnostics and scores.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from cospa_core.analysis import diagnostics
from cospa_core.config import PipelineConfig
from cospa_core.deployments import (
    Deployments,
    Normalizer,
)
from cospa_core.learners import iql, rebrac, td3bc
from cospa_core.learners.seed_training import train_seeds
from cospa_core.tasks.interface import Task


@dataclass
class MethodResult:
    """One method's trained seeds: their policies, diagnostics and (once evaluated) scores."""

    method: str
    policy: dict[str, Any]                  # arrays, leading axis = seed
    diagnostics: dict[str, Any]             # z-free training diagnostics
    health: list[dict[str, Any]]            # per seed: diagnostics.seed_health
    curve_steps: np.ndarray                 # [evals] TD3+BC updates at each evaluation
    curve_returns: np.ndarray               # [evals, seeds]; empty without z
    open_loop: np.ndarray | None = None     # [seeds] mean return per seed
    closed_loop: np.ndarray | None = None   # [seeds]: the methods with a context (evaluate)
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def healthy_seeds(self) -> list[int]:
        return [s for s, h in enumerate(self.health) if h['healthy']]


def noisy_hidden(task: Task, hidden: np.ndarray, p: float, seeds: int,
                 key: jax.Array) -> np.ndarray:
    """[seeds, *hidden.shape]: z replaced per episode by a uniform draw from the support, with
    the probability that makes P(z~ = z) = p."""
    support = task.schedule.support()
    k = support.size
    sigma = min(1.0, (1.0 - p) * k / (k - 1))   # P(z~ = z) = 1 - sigma (k - 1) / k
    swap_key, pick_key = jax.random.split(key)
    swap = jax.random.bernoulli(swap_key, sigma, (seeds, *hidden.shape))
    pick = jax.random.choice(pick_key, jnp.asarray(support), (seeds, *hidden.shape))
    return np.asarray(jnp.where(swap, pick, jnp.asarray(hidden)[None]))


def _states(obs: np.ndarray, augmentation: np.ndarray) -> np.ndarray:
    """concat(s, augmentation): per step [N, M, H, k], or per episode [N, M, k], tiled over its
    steps."""
    if augmentation.ndim < obs.ndim:
        augmentation = augmentation[..., None, :]
    tiled = np.broadcast_to(augmentation, (*obs.shape[:-1], augmentation.shape[-1]))
    return np.concatenate([obs, tiled], -1)


# The offline policy learners by PipelineConfig.policy_learner: each has init, make_update, act
# and q_value over the same Buffer.
POLICY_LEARNERS = {'td3bc': td3bc, 'iql': iql, 'rebrac': rebrac}
LEARNER_NAMES = {'td3bc': 'TD3+BC', 'iql': 'IQL', 'rebrac': 'ReBRAC'}


def build_buffers(task: Task, train: Deployments, augmentation: np.ndarray,
                  next_augmentation: np.ndarray | None = None
                  ) -> tuple[td3bc.Buffer, Normalizer, bool]:
    """TD3+BC buffers of standardised states and actions in [-1, 1], and the state normalisers.

    `augmentation` [S, N, M, k] per episode or [S, N, M, H, k] per step; `next_augmentation`
    that of s' where it differs (a belief that moved within the episode). With the same
    augmentation for every seed (Blind, Oracle) one buffer [T, ...] is shared by all seeds;
    otherwise each seed has its own, [S, T, ...]. Normalisers are per seed.
    """
    seeds = augmentation.shape[0]
    shared = next_augmentation is None and bool(np.array_equal(
        augmentation, np.broadcast_to(augmentation[:1], augmentation.shape)))
    per_buffer = augmentation[:1] if shared else augmentation
    per_next = per_buffer if next_augmentation is None else next_augmentation
    valid = np.asarray(train.mask).reshape(-1)

    def flat_states(x: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        states = np.stack([_states(x, a) for a in inputs])
        return states.reshape(states.shape[0], -1, states.shape[-1])[:, valid]

    obs, next_obs = flat_states(train.obs, per_buffer), flat_states(train.next_obs, per_next)
    mean, std = obs.mean(1), obs.std(1) + 1e-6

    def flat(x: np.ndarray) -> np.ndarray:
        return np.asarray(x).reshape(-1, *x.shape[3:])[valid]

    # The data's action at s': the next step's, where that step is in the data.
    action, mask = np.asarray(train.action), np.asarray(train.mask, bool)
    next_action = np.concatenate([action[:, :, 1:], np.zeros_like(action[:, :, :1])], 2)
    next_known = np.concatenate([mask[:, :, 1:], np.zeros_like(mask[:, :, :1])], 2)
    n = (len(per_buffer), valid.sum())
    buffer = td3bc.Buffer(
        obs=jnp.asarray((obs - mean[:, None]) / std[:, None], jnp.float32),
        action=jnp.asarray(np.broadcast_to(flat(action) / task.max_action, (*n, task.act_dim))),
        reward=jnp.asarray(np.broadcast_to(flat(train.reward), n)),
        next_obs=jnp.asarray((next_obs - mean[:, None]) / std[:, None], jnp.float32),
        terminal=jnp.asarray(np.broadcast_to(flat(train.terminal), n)),
        next_action=jnp.asarray(np.broadcast_to(flat(next_action) / task.max_action,
                                                (*n, task.act_dim))),
        next_action_known=jnp.asarray(np.broadcast_to(flat(next_known), n)))
    if shared:
        buffer = jax.tree.map(lambda x: x[0], buffer)
    norm = Normalizer(jnp.asarray(np.broadcast_to(mean, (seeds, mean.shape[-1]))),
                      jnp.asarray(np.broadcast_to(std, (seeds, std.shape[-1]))))
    return buffer, norm, shared


def train_policies(config: PipelineConfig, buffer: td3bc.Buffer, shared: bool,
                   evaluate: Callable | None, key: jax.Array, desc: str, progress: bool
                   ) -> tuple[Any, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The policy learner for all seeds at once (vmap); with `evaluate`, a learning curve every
    `eval_every` calls. Returns (state, curve steps, curve [evals, S], losses [calls, S])."""
    cfg, learner = config.policy, POLICY_LEARNERS[config.policy_learner]
    obs_dim, act_dim = buffer.obs.shape[-1], buffer.action.shape[-1]
    state = jax.jit(jax.vmap(lambda k: learner.init(cfg, k, obs_dim, act_dim)))(
        jax.random.split(key, config.seeds))
    n_calls = cfg.train_steps // cfg.updates_per_call
    steps, curve = [], []

    def record_curve(call: int, state: Any) -> None:
        if evaluate is not None and (call % config.eval_every == 0 or call == n_calls):
            steps.append(call * cfg.updates_per_call)
            curve.append(np.asarray(evaluate(state.actor)))

    name = LEARNER_NAMES[config.policy_learner]
    state, history = train_seeds(learner.make_update(cfg), state, (buffer,),
                                 (None if shared else 0,), n_calls, f'{name} {desc}', progress,
                                 record_curve)
    losses = {name: np.stack([m[name] for m in history]) for name in history[0]}
    curve = np.stack(curve) if curve else np.zeros((0, config.seeds), np.float32)
    return state, np.array(steps, int), curve, losses


def policy_health(config: PipelineConfig, state: Any,
                   buffer: td3bc.Buffer, shared: bool, max_rows: int = 20_000
                   ) -> list[dict[str, Any]]:
    """diagnostics.seed_health of every seed on (up to max_rows of) its training buffer."""
    rows = np.linspace(0, buffer.reward.shape[-1] - 1, min(max_rows, buffer.reward.shape[-1]),
                       dtype=int)
    sample = jax.tree.map(lambda x: x[rows] if shared else x[:, rows], buffer)

    learner = POLICY_LEARNERS[config.policy_learner]

    def one(actor: dict, critic: dict, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        pi = learner.act(config.policy, actor, obs)
        return pi, learner.q_value(config.policy, critic, obs, pi)

    pi, q = jax.jit(jax.vmap(one, in_axes=(0, 0, None if shared else 0)))(
        state.actor, state.critic, sample.obs)
    data_actions = np.broadcast_to(np.asarray(sample.action), pi.shape)
    reward = np.asarray(buffer.reward)
    return [diagnostics.seed_health(np.asarray(pi[s]), data_actions[s], np.asarray(q[s]),
                                    (float(reward.min()), float(reward.max())),
                                    config.policy.gamma)
            for s in range(config.seeds)]
