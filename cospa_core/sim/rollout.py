"""Episodes of a legged task played in process: one rollout for recording and for evaluation.

`BatchedEnv` steps `n_envs` simulations in native code, and the policy acts on all of them in one
call per control step. What is kept is what the robot publishes (`RobotEpisodes`): the bag
writer writes those messages, and `to_deployments` turns them into training arrays through the
same function the bag reader uses (`deployments.episode_transitions`). So an archive generated
in process, one recorded over ROS and one read back from bags train the same way.
"""
from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
from tqdm import tqdm

from cospa_core.deployments import Deployments, episode_returns, episode_transitions
from cospa_core.sim.batch import BatchedEnv
from cospa_core.tasks.interface import RobotEpisodes, RobotState
from cospa_core.tasks.legged import BARKOUR_VELOCITY, MujocoTask

# policy(observations [n, obs_dim], episode inputs [n, k]) -> actions [n, act_dim]
BatchPolicy = Callable[[np.ndarray, np.ndarray], np.ndarray]
# belief(first transitions [n, T, F] as deployments.transition_features, valid [n, T]) -> [n, k]
BatchBelief = Callable[[np.ndarray, np.ndarray], np.ndarray]


def play_waves(task: MujocoTask, policy: BatchPolicy, hidden: np.ndarray,
               episode_inputs: np.ndarray | None = None, n_envs: int = 40, seed: int = 0,
               progress: bool = False, belief: BatchBelief | None = None,
               inference_steps: int = 0) -> Iterator[RobotEpisodes]:
    """Play one episode per z in `hidden` [K], `n_envs` at a time, yielding each wave in order.

    Episode k sees `episode_inputs[k]` (default: none). Episodes are independent resets, so a
    closed loop, whose inputs depend on earlier episodes, plays one episode index at a time.
    With `belief`, step t instead sees the belief of the episode's first min(t, T) transitions,
    T = `inference_steps` (as deployments.belief_rollout; steps after a fall are not valid).
    """
    hidden = np.asarray(hidden, np.float64).ravel()
    k_total = len(hidden)
    if episode_inputs is None:
        episode_inputs = np.zeros((k_total, 0), np.float32)
    env = BatchedEnv(task, max(1, min(n_envs, k_total)), seed=seed)
    n, h = env.n_envs, task.horizon
    bar = tqdm(total=k_total * h, desc=f'{task.name} episodes', unit='step', unit_scale=True,
               disable=not progress)
    for start in range(0, k_total, n):
        ids = np.arange(start, min(start + n, k_total))
        slots = np.resize(ids, n)  # a short last wave repeats its episodes in the spare envs
        obs = env.reset(hidden[slots])
        states = [env.state()]
        commands, rewards = [], []
        prefix = np.zeros((n, inference_steps, 2 * task.obs_dim + task.act_dim + 1), np.float32)
        valid = np.zeros((n, inference_steps), bool)
        alive = np.ones(n, bool)
        for t in range(h):
            inputs = episode_inputs[slots] if belief is None else belief(prefix, valid)
            action = np.asarray(policy(obs, inputs), np.float64)
            commands.append(task.command(action))
            next_obs, reward, done = env.step(action)
            if t < inference_steps:
                prefix[:, t] = np.concatenate([obs, task.action(commands[-1]), reward[:, None],
                                               next_obs], 1)
                valid[:, t] = alive
            obs, alive = next_obs, ~done
            rewards.append(reward)
            states.append(env.state())
            bar.update(len(ids))
        count = len(ids)
        yield RobotEpisodes(
            RobotState(*(np.stack([s[i][:count] for s in states], 1) for i in range(3))),
            np.stack(commands, 1)[:count], np.stack(rewards, 1)[:count],
            hidden[ids].astype(np.float32))
    bar.close()


def play_episodes(task: MujocoTask, policy: BatchPolicy, hidden: np.ndarray,
                  episode_inputs: np.ndarray | None = None, n_envs: int = 40, seed: int = 0,
                  progress: bool = False, belief: BatchBelief | None = None,
                  inference_steps: int = 0) -> RobotEpisodes:
    """Every episode of `play_waves`, in one RobotEpisodes of shape [K, ...]."""
    waves = list(play_waves(task, policy, hidden, episode_inputs, n_envs, seed, progress,
                            belief, inference_steps))
    return RobotEpisodes(RobotState(*(np.concatenate([w.states[i] for w in waves])
                                      for i in range(3))),
                         *(np.concatenate([w[i] for w in waves]) for i in range(1, 4)))


def to_deployments(episodes: RobotEpisodes, task: MujocoTask,
                   episodes_per_deployment: int | None = None) -> Deployments:
    """Training arrays [N, M, H, ...] of K = N*M episodes in deployment order, through the
    bag reader's own conversion of messages (falls masked, rewards as published)."""
    m = episodes_per_deployment or task.episodes_per_deployment
    arrays = [episode_transitions(RobotState(*(x[k] for x in episodes.states)),
                                  episodes.commands[k], episodes.rewards[k], task)
              for k in range(len(episodes.hidden))]
    n = len(arrays) // m
    fields = {key: np.stack([a[key] for a in arrays]).reshape(n, m, *arrays[0][key].shape)
              for key in arrays[0]}
    return Deployments(**fields, hidden=episodes.hidden.reshape(n, m))


def per_z_figures(task: MujocoTask, episodes: RobotEpisodes) -> dict:
    """Return, forward velocity (the torso's x progress per second alive) and falls, per z.

    For Barkour also the velocity as a fraction of its command, the least of them, and the
    fraction of episodes without a fall.
    """
    d = to_deployments(episodes, task, episodes_per_deployment=1)
    mask = np.asarray(d.mask)[:, 0]
    steps = mask.sum(-1)
    returns = np.asarray(episode_returns(d))[:, 0]
    x = episodes.states.odometry[..., 0]
    velocity = ((x[np.arange(len(steps)), steps] - x[:, 0])
                / (np.maximum(steps, 1) * task.control_dt))
    fell = np.asarray(d.terminal)[:, 0].any(-1)
    per_z = {}
    for value in np.unique(episodes.hidden):
        rows = episodes.hidden == value
        entry = {'return': float(returns[rows].mean()),
                 'forward_velocity': float(velocity[rows].mean()),
                 'fell': float(fell[rows].mean())}
        if task.robot == 'barkour':
            entry['velocity_fraction'] = entry['forward_velocity'] / BARKOUR_VELOCITY
        per_z[f'{value:g}'] = entry
    out = {'mean_return': float(returns.mean()), 'per_z': per_z}
    if task.robot == 'barkour':
        out['min_velocity_fraction'] = min(e['velocity_fraction'] for e in per_z.values())
        out['no_fall_fraction'] = float(1.0 - fell.mean())
    return out
