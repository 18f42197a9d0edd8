"""Deployment arrays: the one in-memory form of a dataset, [N deployments, M episodes, H steps].

Everything that trains reads `Deployments`; bags are decoded into it and generated data is
played into it (cospa_core.sim). `hidden` is the true z of each episode: privileged, for the
Oracle baseline and for evaluation only, and NaN where unknown (a real robot).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from cospa_core.tasks.interface import RobotState, Task


class Deployments(NamedTuple):
    """Transitions of N deployments of M episodes of H steps."""

    obs: jax.Array       # float32 [N, M, H, obs_dim]
    action: jax.Array    # float32 [N, M, H, act_dim]
    reward: jax.Array    # float32 [N, M, H]
    next_obs: jax.Array  # float32 [N, M, H, obs_dim]
    mask: jax.Array      # bool [N, M, H]: the step happened (False after an early end)
    terminal: jax.Array  # bool [N, M, H]: s' is terminal (no bootstrap); time limits are not
    hidden: jax.Array    # float32 [N, M]: true z of each episode, NaN when unknown

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.reward.shape)

    def select(self, index: np.ndarray | slice) -> Deployments:
        """The deployments at `index` (along axis 0)."""
        return Deployments(*(x[index] for x in self))

    def to_numpy(self) -> Deployments:
        return Deployments(*(np.asarray(x) for x in self))


def transition_arrays(task: Task, *batch: int) -> dict[str, np.ndarray]:
    """Zeroed training arrays [*batch, H, ...] of the task (Deployments' fields but hidden)."""
    shape = (*batch, task.horizon)
    return {'obs': np.zeros((*shape, task.obs_dim), np.float32),
            'action': np.zeros((*shape, task.act_dim), np.float32),
            'reward': np.zeros(shape, np.float32),
            'next_obs': np.zeros((*shape, task.obs_dim), np.float32),
            'mask': np.zeros(shape, bool), 'terminal': np.zeros(shape, bool)}


def episode_transitions(states: RobotState, commands: np.ndarray, rewards: np.ndarray | None,
                        task: Task) -> dict[str, np.ndarray]:
    """One episode's messages as training arrays [H, ...], through the task's own functions.

    states s_0..s_T [T+1, .] and commands c_0..c_{T-1} [T, J] as a robot published them (a
    bag, or a simulator in process); rewards [T] where recorded, else the task's reward of the
    messages. Steps after a fall are masked and the transition into it is terminal. The
    messages are taken in float32, as the bag reader stores them, so that both agree exactly.
    """
    states = RobotState(*(np.asarray(x, np.float32) for x in states))
    commands = np.asarray(commands, np.float32)
    out = transition_arrays(task)
    steps = len(commands)
    obs = task.observation(states, commands)
    reward = rewards if rewards is not None else task.reward(states, commands)
    fell = np.flatnonzero(task.terminated(RobotState(*(x[1:] for x in states))))
    k = steps if not len(fell) else int(fell[0]) + 1
    out['obs'][:k], out['next_obs'][:k] = obs[:k], obs[1:k + 1]
    out['action'][:k] = task.action(commands[:k])
    out['reward'][:k] = reward[:k]
    out['mask'][:k] = True
    out['terminal'][k - 1] = bool(len(fell))
    return out


def join(parts: Sequence[Deployments]) -> Deployments:
    """Several datasets of the same M and H as one, in order."""
    shapes = {p.shape[1:] for p in parts}
    if len(shapes) != 1:
        raise ValueError(f'datasets of different episodes x steps {sorted(shapes)} cannot be '
                         'trained together')
    fields = zip(*parts, strict=True)
    return Deployments(*(np.concatenate([np.asarray(x) for x in xs]) for xs in fields))


def split(deployments: Deployments | Sequence[Deployments],
          fraction: float) -> tuple[Deployments, Deployments]:
    """(first, rest) by deployment index; the first `fraction` of deployments go to training.

    Several datasets (archives trained together) are split each and joined, so that each is
    held out in the same proportion, whatever their sizes.
    """
    if not isinstance(deployments, Deployments):
        pairs = [split(part, fraction) for part in deployments]
        return join([p[0] for p in pairs]), join([p[1] for p in pairs])
    n_first = _training_count(deployments.shape[0], fraction)
    return deployments.select(slice(0, n_first)), deployments.select(slice(n_first, None))


def _training_count(n: int, fraction: float) -> int:
    """How many of n deployments `split` trains on."""
    n_first = int(round(n * fraction))
    if not 0 < n_first < n:
        raise ValueError(f'cannot split {n} deployments at {fraction}: '
                         f'training and evaluation each need at least one')
    return n_first


def split_archive_ids(deployments: Deployments | Sequence[Deployments],
                  fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """For each deployment of `split(deployments, fraction)`'s (training, held out), the index
    of the archive (dataset) it came from: all 0 for a single one."""
    parts = [deployments] if isinstance(deployments, Deployments) else list(deployments)
    sizes = [(n := part.shape[0], _training_count(n, fraction)) for part in parts]
    return (np.concatenate([np.full(first, i) for i, (_, first) in enumerate(sizes)]),
            np.concatenate([np.full(n - first, i) for i, (n, first) in enumerate(sizes)]))


def transition_features(d: Deployments) -> jax.Array:
    """concat(s, a, r, s') per step: [..., 2*obs_dim + act_dim + 1]. The CPC encoder's input."""
    return jnp.concatenate([d.obs, d.action, d.reward[..., None], d.next_obs], -1)


class Normalizer(NamedTuple):
    """Per-dimension standardisation statistics, fitted on valid steps only."""

    mean: jax.Array
    std: jax.Array

    @staticmethod
    def fit(x: jax.Array, mask: jax.Array | None = None, eps: float = 1e-6) -> Normalizer:
        x = x.reshape(-1, x.shape[-1])
        w = (jnp.ones(x.shape[0]) if mask is None else mask.reshape(-1)).astype(x.dtype)
        count = jnp.maximum(w.sum(), 1.0)
        valid = w[:, None] > 0
        x = jnp.where(valid, x, 0.0)  # padding may hold anything, NaN included
        mean = x.sum(0) / count
        var = jnp.where(valid, (x - mean) ** 2, 0.0).sum(0) / count
        return Normalizer(mean, jnp.sqrt(var) + eps)

    def __call__(self, x: jax.Array) -> jax.Array:
        return (x - self.mean) / self.std


def episode_returns(d: Deployments) -> jax.Array:
    """Undiscounted return of each episode, [N, M]."""
    return jnp.where(d.mask, d.reward, 0.0).sum(-1)
