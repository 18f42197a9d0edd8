"""Hidden-parameter schedules: how z changes from one episode to the next within a deployment.

A deployment is a sequence of M episodes; z is constant within an episode and follows the
schedule between episodes. Periodic shapes start at phase 0 in every deployment by default
(the paper's way, which makes z a function of the episode index); `random_phase` draws the
phase per deployment instead.
"""
from __future__ import annotations

from dataclasses import dataclass
from numbers import Integral, Real

import jax
import jax.numpy as jnp
import numpy as np

SHAPES = ('sawtooth', 'triangle', 'flipflop', 'cycle')


@dataclass(frozen=True)
class Schedule:
    """A hidden-parameter schedule.

    shape: 'sawtooth' (low + (high-low) * (i mod P) / P), 'triangle' (a triangle wave of period
    P, P % 4 == 0, centred on (low+high)/2), 'flipflop' (z in {low, high}, a Markov chain that
    switches with probability 1 - sigma/2), or 'cycle' (the listed `values`, in order).
    """

    shape: str
    low: float = 0.0
    high: float = 1.0
    period: int = 2
    sigma: float = 0.0
    values: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ValueError(f'schedule shape {self.shape!r} is not one of {SHAPES}')
        if isinstance(self.period, bool) or not isinstance(self.period, Integral) or (
                self.period < 1):
            raise ValueError(f'schedule period must be a positive integer, got {self.period!r}')
        numbers = {'low': self.low, 'high': self.high, 'sigma': self.sigma}
        numbers.update({f'values[{i}]': v for i, v in enumerate(self.values)})
        for name, value in numbers.items():
            if isinstance(value, bool) or not isinstance(value, Real) or not np.isfinite(value):
                raise ValueError(f'schedule {name} must be a finite number, got {value!r}')
        if self.shape == 'triangle' and self.period % 4:
            raise ValueError(
                f'a triangle schedule needs a period divisible by 4, not {self.period}')
        if self.shape == 'cycle' and not self.values:
            raise ValueError("a 'cycle' schedule needs a non-empty list of values")
        if self.shape == 'flipflop' and not 0.0 <= self.sigma <= 1.0:
            raise ValueError(f'flipflop sigma must lie in [0, 1], got {self.sigma}')

    def table(self) -> np.ndarray:
        """The z of each phase of one period (for 'flipflop': the two states)."""
        if self.shape == 'sawtooth':
            i = np.arange(self.period)
            return (self.low + (self.high - self.low) * i / self.period).astype(np.float32)
        if self.shape == 'triangle':
            quarter = np.linspace(0.0, 1.0, self.period // 4 + 1)
            half = np.concatenate([quarter, quarter[-2:0:-1]])
            wave = np.concatenate([half, -half])
            mean, amp = (self.low + self.high) / 2, (self.high - self.low) / 2
            return (mean + amp * wave).astype(np.float32)
        if self.shape == 'flipflop':
            return np.array([self.low, self.high], np.float32)
        return np.asarray(self.values, np.float32)

    def support(self) -> np.ndarray:
        """The distinct values z can take, sorted."""
        return np.unique(self.table())


def sample_hidden_parameters(key: jax.Array, schedule: Schedule, n_deployments: int,
                             n_episodes: int, random_phase: bool = False) -> jax.Array:
    """The true z of every episode of `n_deployments` deployments: float32 [N, M]."""
    table = jnp.asarray(schedule.table())
    phase_key, flip_key = jax.random.split(key)
    if schedule.shape == 'flipflop':
        start = (jax.random.bernoulli(phase_key, 0.5, (n_deployments, 1)).astype(jnp.int32)
                 if random_phase else jnp.zeros((n_deployments, 1), jnp.int32))
        flips = jax.random.bernoulli(flip_key, 1.0 - schedule.sigma / 2,
                                     (n_deployments, n_episodes - 1)).astype(jnp.int32)
        state = (start + jnp.concatenate([jnp.zeros_like(start), jnp.cumsum(flips, 1)], 1)) % 2
        return table[state]
    period = table.shape[0]
    phase = (jax.random.randint(phase_key, (n_deployments, 1), 0, period)
             if random_phase else jnp.zeros((n_deployments, 1), jnp.int32))
    return table[(phase + jnp.arange(n_episodes)[None]) % period]
