"""Barkour-Weight's behaviour policy: a trotting gait, tuned on the task's reward, as an MLP.

The gait. Diagonal legs (front-left with hind-right, front-right with hind-left) move in
antiphase: each knee target follows the cosine of a phase and each hip its sine, around a
crouched posture, so that each foot traces an ellipse. The gait needs no clock of its own: the
stacked observation holds the last two actions, and the diagonal difference of their knee
targets is cos(phi_{t-1}) and cos(phi_{t-2}), from which sin(phi_{t-1}) follows (a sinusoid's
two-step recurrence); the gait advances the phase by 2 pi f dt. Three feedback terms, each
the same on both legs of a diagonal difference so that it cancels from the phase:
* pitch (gravity along the base's x axis) tilts the hips, front against hind;
* yaw rate steers, left hips against right;
* the knees' mean tracking error (measured angle - target) deepens the crouch: how much the
  payload it does not know presses the robot down.

The parameters were found by the cross-entropy method on the task's reward over every payload,
half the episodes with the behaviour's exploration noise, blind to z
(benchmarks/barkour_gait.py, which prints the figures per payload). `distill` then fits the
actor network that every behaviour checkpoint holds to the gait, on the states the network
itself visits (DAgger), so that the policy node and the recorder run it as any other policy.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from cospa_core.networks import Actor
from cospa_core.sim.rollout import play_episodes, to_deployments
from cospa_core.tasks.legged import (
    BARKOUR_ACTION_SCALE,
    BARKOUR_FRAME_DIM,
    MujocoTask,
)

LEGS = 4
EXPLORATION_NOISE = 0.1  # the behaviour's noise when recording, as the Ant's TD3
DIAGONAL = np.array([1.0, -1.0, -1.0, 1.0])  # legs FL, HL, FR, HR: +1 with FL, -1 against it
FRONT, HIND, LEFT, RIGHT = [0, 2], [1, 3], [0, 1], [2, 3]


@dataclass(frozen=True)
class GaitParameters:
    """The gait's numbers, in policy action units (target = home + 0.3 action)."""

    frequency: float = 4.357       # Hz of the trot
    hip_amplitude: float = -0.113  # hip sine (its sign is the walking direction)
    knee_amplitude: float = 0.689  # knee cosine
    hip_offset: float = -0.774     # crouch: the hips' mean
    knee_offset: float = -0.075    # the knees' mean
    pitch_gain: float = -0.669     # hips, front against hind, per unit of gravity along x
    load_gain: float = -1.153      # knees, per rad of their mean tracking error
    yaw_gain: float = -1.139       # hips, left against right, per unit of observed yaw rate


def gait_metadata(params: GaitParameters) -> dict:
    """What a behaviour checkpoint of the distilled gait records of its learner."""
    return {'algorithm': 'gait distilled by DAgger (cospa_core/behaviour/gait.py)',
            'gait': asdict(params)}


def _frames(obs: np.ndarray, action_dim: int) -> tuple[np.ndarray, ...]:
    """(a_{t-2}, a_{t-1}, frame_t) of stacked observations (o_{t-2}, a_{t-2}, o_{t-1},
    a_{t-1}, o_t)."""
    f, a = BARKOUR_FRAME_DIM, action_dim
    return obs[..., f:f + a], obs[..., 2 * f + a:2 * f + 2 * a], obs[..., 2 * f + 2 * a:]


def gait_action(obs: np.ndarray, params: GaitParameters, control_dt: float) -> np.ndarray:
    """The gait's actions [..., 12] in [-1, 1] for stacked observations [..., 72]."""
    p = params
    a2, a1, now = _frames(np.asarray(obs, np.float64), 3 * LEGS)
    a1, a2 = a1.reshape(*a1.shape[:-1], LEGS, 3), a2.reshape(*a2.shape[:-1], LEGS, 3)
    delta = 2 * np.pi * p.frequency * control_dt
    cos1 = (a1[..., 2] @ DIAGONAL) / (LEGS * p.knee_amplitude)
    cos2 = (a2[..., 2] @ DIAGONAL) / (LEGS * p.knee_amplitude)
    sin1 = (cos2 - cos1 * np.cos(delta)) / np.sin(delta)
    phase = np.arctan2(sin1, cos1) + delta
    yaw_rate, pitch = now[..., 0], now[..., 1]  # 0.25 yaw rate; gravity along the base's x
    joints = now[..., 4:].reshape(*now.shape[:-1], LEGS, 3)
    load = (joints[..., 2] - BARKOUR_ACTION_SCALE * a1[..., 2]).mean(-1)
    action = np.zeros((*phase.shape, LEGS, 3))
    action[..., 1] = p.hip_offset + DIAGONAL * p.hip_amplitude * np.sin(phase)[..., None]
    action[..., 2] = (p.knee_offset + p.load_gain * load[..., None]
                      + DIAGONAL * p.knee_amplitude * np.cos(phase)[..., None])
    action[..., FRONT, 1] += p.pitch_gain * pitch[..., None]
    action[..., HIND, 1] -= p.pitch_gain * pitch[..., None]
    action[..., LEFT, 1] += p.yaw_gain * yaw_rate[..., None]
    action[..., RIGHT, 1] -= p.yaw_gain * yaw_rate[..., None]
    return np.clip(action.reshape(*phase.shape, 3 * LEGS), -1.0, 1.0)


def cem_sample(mean: np.ndarray, std: np.ndarray, population: int,
               rng: np.random.Generator) -> np.ndarray:
    """The cross-entropy method's candidates [population, D] around `mean`."""
    return mean + std * rng.standard_normal((population, len(mean)))


def cem_update(candidates: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The next (mean, std): those of the best quarter (at least two), std floored at 0.01 so
    that the search never stops moving."""
    elite = candidates[np.argsort(scores)[-max(2, len(scores) // 4):]]
    return elite.mean(0), elite.std(0) + 0.01


def noisy(policy: Callable[[np.ndarray], np.ndarray], noise: float, seed: int
          ) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """A batch policy (sim.rollout.BatchPolicy) of `policy` plus Gaussian noise, clipped."""
    rng = np.random.default_rng(seed)

    def act(obs: np.ndarray, _inputs: np.ndarray) -> np.ndarray:
        action = policy(obs)
        return np.clip(action + noise * rng.standard_normal(action.shape), -1.0, 1.0)
    return act


def distill(task: MujocoTask, params: GaitParameters, hidden: tuple[int, ...] = (256, 256),
            rounds: int = 3, episodes: int = 40, noise: float = EXPLORATION_NOISE,
            steps: int = 4000,
            seed: int = 0, progress: bool = True) -> tuple[dict, list[float]]:
    """Actor parameters that imitate the gait on the states they visit themselves (DAgger),
    and the imitation loss (mean squared action error) of each round.

    Round 0 plays the gait; each later round plays the actor fitted so far, with `noise`, and
    the gait labels every state visited; the actor is refitted on all states so far.
    """
    gait = lambda obs: gait_action(obs, params, task.control_dt)  # noqa: E731
    actor = Actor(hidden, task.act_dim)
    key = jax.random.key(seed)
    variables = actor.init(key, jnp.zeros((1, task.obs_dim)))
    optimizer = optax.adam(1e-3)
    forward = jax.jit(actor.apply)

    @jax.jit
    def fit(variables, opt_state, states, labels, key):
        def step(carry, key):
            variables, opt_state = carry
            rows = jax.random.randint(key, (1024,), 0, states.shape[0])
            loss, grads = jax.value_and_grad(lambda v: jnp.mean(
                (actor.apply(v, states[rows]) - labels[rows]) ** 2))(variables)
            updates, opt_state = optimizer.update(grads, opt_state)
            return (optax.apply_updates(variables, updates), opt_state), loss
        (variables, opt_state), losses = jax.lax.scan(step, (variables, opt_state),
                                                      jax.random.split(key, steps))
        return variables, opt_state, losses[-100:].mean()

    opt_state = optimizer.init(variables)
    support = task.schedule.support()
    states, losses = [], []
    for r in tqdm(range(rounds), 'distilling the gait', disable=not progress):
        student = gait if r == 0 else (lambda obs, v=variables: np.asarray(forward(v, obs)))
        played = play_episodes(task, noisy(student, noise, seed + r),
                               np.resize(support, episodes), seed=seed + r)
        d = to_deployments(played, task, episodes_per_deployment=1)
        states.append(np.asarray(d.obs)[np.asarray(d.mask)])
        seen = np.concatenate(states)
        key, fit_key = jax.random.split(key)
        variables, opt_state, loss = fit(variables, opt_state, jnp.asarray(seen),
                                         jnp.asarray(gait(seen), jnp.float32), fit_key)
        losses.append(float(loss))
    return jax.device_get(variables), losses
