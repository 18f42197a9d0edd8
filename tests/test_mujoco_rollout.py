"""Legged episodes played in process: written as bags, they read back as the rollout's arrays."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cospa_core.mujoco_rollout import play_episodes, play_waves, to_deployments
from cospa_core.tasks import TASKS
from cospa_ros.bag_format import read_archive, validate_archive, write_robot_deployments


def random_policy(task, seed: int = 0):
    rng = np.random.default_rng(seed)
    return lambda obs, inputs: rng.uniform(-1, 1, (len(obs), task.act_dim))


@pytest.mark.parametrize('name', ['ant_weight', 'barkour_weight'])
def test_episodes_written_as_bags_read_back_exactly(tmp_path, name):
    task = dataclasses.replace(TASKS[name], horizon=40, episodes_per_deployment=5)
    hidden = np.resize(task.schedule.support(), 10)
    episodes = play_episodes(task, random_policy(task), hidden, n_envs=4)
    assert episodes.commands.shape == (10, 40, task.act_dim)
    assert episodes.states.odometry.shape == (10, 41, 13)
    np.testing.assert_array_equal(episodes.hidden, hidden)
    expected = to_deployments(episodes, task)
    assert expected.terminal.any() and not expected.mask.all()   # random commands: falls
    paths = write_robot_deployments(episodes, task, tmp_path / 'archive', progress=False)
    assert len(paths) == 2
    assert validate_archive(tmp_path / 'archive', task) == []
    back = read_archive(tmp_path / 'archive', cache=False, progress=False).deployments
    for field, a, b in zip(expected._fields, expected, back, strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=field)


def test_episode_inputs_reach_the_policy_and_a_short_last_wave_is_kept():
    task = dataclasses.replace(TASKS['ant_weight'], horizon=5, episodes_per_deployment=1)
    seen = []

    def policy(obs, inputs):
        seen.append(inputs[:, 0].copy())
        return np.zeros((len(obs), task.act_dim))

    inputs = np.arange(7, dtype=np.float32)[:, None]
    waves = list(play_waves(task, policy, np.ones(7), inputs, n_envs=3))
    assert [len(w.hidden) for w in waves] == [3, 3, 1]
    assert sorted({float(x) for s in seen for x in s}) == list(range(7))
    starts = np.concatenate([w.states.position[:, 0] for w in waves])
    assert len(np.unique(starts, axis=0)) == 7   # each episode its own reset noise
