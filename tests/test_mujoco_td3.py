"""The legged robots' behaviour TD3: it learns from MuJoCo in the loop, and it resumes."""
from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from cospa_core.checkpoint import CheckpointError
from cospa_core.mujoco_td3 import MujocoTD3Config, policy_act_fn, train_behaviour
from cospa_core.tasks import TASKS

TASK = dataclasses.replace(TASKS['ant_weight'], horizon=50, episodes_per_deployment=4)
CONFIG = MujocoTD3Config(n_envs=8, total_env_steps=2_400, warmup_env_steps=800,
                         steps_per_iteration=4, update_every=8, hidden=(32, 32), batch_size=64)


def test_episodes_follow_the_schedule_and_a_saved_run_resumes(tmp_path):
    actor, metrics = train_behaviour(TASK, CONFIG, seed=3, state_dir=tmp_path / 'state',
                                     save_every=800, progress=False)
    assert np.all(np.diff(metrics['env_steps']) >= 0) and len(metrics['return']) >= 8 * 2
    assert set(metrics['z'].tolist()) <= set(TASK.schedule.support().tolist())
    assert np.all((metrics['steps'] >= 1) & (metrics['steps'] <= TASK.horizon))
    again, resumed = train_behaviour(TASK, CONFIG, seed=3, state_dir=tmp_path / 'state',
                                     progress=False)
    for a, b in zip(jax.tree.leaves(actor), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)                    # nothing left to train
    np.testing.assert_array_equal(resumed['return'], metrics['return'])
    longer, extended = train_behaviour(TASK, dataclasses.replace(CONFIG, total_env_steps=3_200),
                                       seed=3, state_dir=tmp_path / 'state', progress=False)
    assert extended['env_steps'][-1] > metrics['env_steps'][-1]          # it went on
    np.testing.assert_array_equal(extended['return'][:len(metrics['return'])], metrics['return'])
    with pytest.raises(CheckpointError, match='another run'):
        train_behaviour(TASK, CONFIG, seed=4, state_dir=tmp_path / 'state', progress=False)
    obs = np.zeros((5, TASK.obs_dim), np.float32)
    action = np.asarray(policy_act_fn(TASK, CONFIG)(actor, obs))
    assert action.shape == (5, TASK.act_dim) and np.all(np.abs(action) <= 1)


def test_cospa_behaviour_trains_a_legged_robot_for_the_policy_node_and_bags_generate(tmp_path):
    """`cospa behaviour --task ant_weight` saves a behaviour checkpoint that the policy node
    loads and that `cospa bags generate` records an archive with, in process."""
    import subprocess
    import sys

    from cospa_core.policy import load_policy
    out = tmp_path / 'behaviour'
    result = subprocess.run([sys.executable, '-m', 'cospa_ros.cli', 'behaviour', '--task',
                             'ant_weight', '--budget', 'tiny', '--out', str(out), '--quiet'],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert (out / 'training_state' / 'checkpoint.json').exists()          # resumable
    policy = load_policy(out)
    assert policy.method == 'behaviour' and policy.task.name == 'ant_weight'
    action = policy.act(np.zeros(policy.task.obs_dim, np.float32), policy.fallback_input())
    assert action.shape == (8,) and np.all(np.abs(action) <= 1)

    from cospa_ros.bag_format import read_archive, validate_archive
    archive = tmp_path / 'archive'
    command = [sys.executable, '-m', 'cospa_ros.cli', 'bags', 'generate', '--task', 'ant_weight',
               '--out', str(archive), '--deployments', '1', '--without-z', '--quiet']
    refused = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert refused.returncode == 2 and '--behaviour DIR' in refused.stderr
    assert 'Traceback' not in refused.stderr and not archive.exists()
    kept = tmp_path / 'kept'
    kept.mkdir()
    (kept / 'deployment_00000').mkdir()
    wrong = subprocess.run(command[:-6] + ['--out', str(kept), '--force', '--behaviour',
                                           str(tmp_path / 'missing'), '--quiet'],
                           capture_output=True, text=True, timeout=600)
    assert wrong.returncode == 2 and 'not a cospa checkpoint' in wrong.stderr
    assert (kept / 'deployment_00000').is_dir()   # refused before --force removes anything
    result = subprocess.run(command + ['--behaviour', str(out)], capture_output=True, text=True,
                            timeout=600)
    assert result.returncode == 0, result.stderr
    assert validate_archive(archive) == []
    data = read_archive(archive, cache=False, progress=False)
    assert data.deployments.shape == (1, 20, 1000) and np.isnan(data.deployments.hidden).all()
