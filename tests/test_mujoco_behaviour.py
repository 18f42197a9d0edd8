"""The legged robots' behaviour learners (TD3, SAC): they learn from MuJoCo in the loop, and
they resume."""
from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from cospa_core.behaviour.legged import policy_act_fn, train_behaviour
from cospa_core.learners.sac import MujocoSACConfig
from cospa_core.learners.td3_mujoco import MujocoTD3Config
from cospa_core.policy.checkpoint import CheckpointError
from cospa_core.tasks.legged import MUJOCO_TASKS
from cospa_core.tasks.registry import TASKS

TASK = dataclasses.replace(TASKS['ant_weight'], horizon=50, episodes_per_deployment=4)
CADENCE = dict(n_envs=8, total_env_steps=2_400, warmup_env_steps=800, steps_per_iteration=4,
               update_every=8, hidden=(32, 32), batch_size=64)


@pytest.mark.parametrize('config', [MujocoTD3Config(**CADENCE), MujocoSACConfig(**CADENCE)],
                         ids=['td3', 'sac'])
def test_episodes_follow_the_schedule_and_a_saved_run_resumes(tmp_path, config):
    actor, metrics = train_behaviour(TASK, config, seed=3, state_dir=tmp_path / 'state',
                                     save_every=800, progress=False)
    assert np.all(np.diff(metrics['env_steps']) >= 0) and len(metrics['return']) >= 8 * 2
    assert set(metrics['z'].tolist()) <= set(TASK.schedule.support().tolist())
    assert np.all((metrics['steps'] >= 1) & (metrics['steps'] <= TASK.horizon))
    again, resumed = train_behaviour(TASK, config, seed=3, state_dir=tmp_path / 'state',
                                     progress=False)
    for a, b in zip(jax.tree.leaves(actor), jax.tree.leaves(again), strict=True):
        np.testing.assert_array_equal(a, b)                    # nothing left to train
    np.testing.assert_array_equal(resumed['return'], metrics['return'])
    longer, extended = train_behaviour(TASK, dataclasses.replace(config, total_env_steps=3_200),
                                       seed=3, state_dir=tmp_path / 'state', progress=False)
    assert extended['env_steps'][-1] > metrics['env_steps'][-1]          # it went on
    np.testing.assert_array_equal(extended['return'][:len(metrics['return'])], metrics['return'])
    with pytest.raises(CheckpointError, match='another run'):
        train_behaviour(TASK, config, seed=4, state_dir=tmp_path / 'state', progress=False)
    other = MujocoTD3Config(**CADENCE) if isinstance(config, MujocoSACConfig) else \
        MujocoSACConfig(**CADENCE)
    with pytest.raises(CheckpointError, match='another run'):   # the other algorithm's state
        train_behaviour(TASK, other, seed=3, state_dir=tmp_path / 'state', progress=False)
    obs = np.random.default_rng(0).normal(size=(5, TASK.obs_dim)).astype(np.float32)
    action = np.asarray(policy_act_fn(TASK, config)(actor, obs))
    assert action.shape == (5, TASK.act_dim) and np.all(np.abs(action) <= 1)
    # the policy node's NumPy forward pass gives the same deterministic action
    from cospa_core.policy.deployed import actor_forward, actor_layers
    np.testing.assert_allclose(actor_forward(actor_layers(actor), obs.astype(np.float64)),
                               action, atol=1e-5)


def test_sac_log_prob_is_the_density_of_the_squashed_gaussian():
    """log pi(a|s) of a = tanh(u), u ~ N(mean, std^2): it integrates to 1 over (-1, 1) and
    matches the density of u less log |da/du|, also where tanh saturates."""
    import jax.numpy as jnp

    from cospa_core.learners.sac import GaussianActor, sample_action
    actor = GaussianActor((8,), 1)
    params = actor.init(jax.random.key(0), jnp.zeros((1, 3)))
    obs = jnp.ones((20_000, 3))
    action, log_pi = sample_action(actor, params, obs, jax.random.key(1))
    mean, log_std = (np.asarray(x)[0, 0] for x in actor.apply(params, obs[:1]))
    u = np.arctanh(np.clip(np.asarray(action[:, 0], np.float64), -1 + 1e-12, 1 - 1e-12))
    expected = (-0.5 * ((u - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi)
                - np.log1p(-np.tanh(u) ** 2))
    finite = np.abs(u) < 3  # beyond, float32 a no longer pins u down
    np.testing.assert_allclose(np.asarray(log_pi)[finite], expected[finite], rtol=1e-4,
                               atol=1e-4)
    grid = np.linspace(-1 + 1e-6, 1 - 1e-6, 200_001)
    u_grid = np.arctanh(grid)
    density = np.exp(-0.5 * ((u_grid - mean) / np.exp(log_std)) ** 2 - log_std
                     - 0.5 * np.log(2 * np.pi)) / (1 - grid ** 2)
    assert abs(np.trapezoid(density, grid) - 1) < 1e-3
    far = sample_action(actor, params, 1e4 * obs[:4], jax.random.key(2))[1]
    assert np.all(np.isfinite(np.asarray(far)))              # saturated tanh: still finite


def test_cospa_behaviour_trains_a_legged_robot_for_the_policy_node_and_bags_generate(tmp_path):
    """`cospa behaviour --task ant_weight` saves a behaviour checkpoint that the policy node
    loads and that `cospa bags generate` records an archive with, in process."""
    from cospa_core.policy.deployed import load_policy
    out = tmp_path / 'behaviour'
    result = subprocess.run([sys.executable, '-m', 'cospa_ros.cli', 'behaviour', '--task',
                             'ant_weight', '--budget', 'tiny', '--out', str(out), '--quiet'],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert (out / 'training_state' / 'checkpoint.json').exists()          # resumable
    policy = load_policy(out)
    assert policy.method == 'behaviour' and policy.task.name == 'ant_weight'
    action = policy.act(np.zeros(policy.task.obs_dim, np.float32), policy.fallback_input())
    assert action.shape == (8,) and np.isfinite(action).all()
    assert np.all(np.abs(policy.task.command(action)) <= 1)   # its command: clipped to bounds

    from cospa_ros.bag_format import read_archive, validate_archive
    archive = tmp_path / 'archive'
    command = [sys.executable, '-m', 'cospa_ros.cli', 'bags', 'generate', '--task', 'ant_weight',
               '--out', str(archive), '--deployments', '1', '--without-z', '--quiet']
    own_ant = tmp_path / 'my_ant.yaml'   # a user's own schedule: no policy ships for it
    own_ant.write_text('base: ant_weight\nname: my_ant\n'
                       'schedule: {shape: cycle, values: [1.0, 2.0]}\n')
    unshipped = [str(own_ant) if c == 'ant_weight' else c for c in command]
    refused = subprocess.run(unshipped, capture_output=True, text=True, timeout=600)
    assert refused.returncode == 2 and '--behaviour DIR' in refused.stderr
    assert '--from' in refused.stderr                  # it says how to reuse a shipped one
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


def test_the_shipped_ant_policy_walks_and_records_ant_weight_by_default(tmp_path):
    """policies/ant_weight (the SAC hour of docs/results.md) is what `cospa bags generate --task
    ant_weight` records with when no --behaviour is given: it must load for the task and walk."""
    from cospa_core.policy.deployed import load_policy
    from cospa_core.sim.rollout import per_z_figures, play_episodes
    from cospa_ros.bag_format import validate_archive
    from cospa_ros.shipped import behaviour_policy
    for name in MUJOCO_TASKS:   # every legged task has one
        assert load_policy(behaviour_policy(name), TASKS[name]).method == 'behaviour', name
    task = TASKS['ant_weight']
    path = behaviour_policy('ant_weight')
    assert path == Path(__file__).resolve().parent.parent / 'policies' / 'ant_weight'
    policy = load_policy(path, task)
    assert policy.method == 'behaviour' and policy.noise_std == 0.1
    policy.noise_std = 0.0  # its mean action, as docs/results.md measured it
    figures = per_z_figures(task, play_episodes(task, policy.act_batch, np.array([1.0, 1.5]),
                                                n_envs=2, seed=0))
    for z, entry in figures['per_z'].items():
        assert entry['forward_velocity'] > 1.5, (z, entry)  # it measured 2.5-2.8 m/s here
    archive = tmp_path / 'archive'
    result = subprocess.run([sys.executable, '-m', 'cospa_ros.cli', 'bags', 'generate', '--task',
                             'ant_weight', '--out', str(archive), '--deployments', '1'],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert f'recording with the shipped behaviour policy {path}' in result.stdout
    assert validate_archive(archive) == []


def test_ant_leg_records_with_the_ant_weight_policy_saved_for_its_task(tmp_path):
    """policies/ant_leg is policies/ant_weight's actor, saved for Ant-Leg by `cospa behaviour
    --from` (blind to z, one policy records either drift): the command must rebuild it exactly,
    and refuse a policy of another robot or a checkpoint that is no behaviour policy."""
    from cospa_core.policy.checkpoint import load_checkpoint
    from cospa_core.policy.deployed import load_policy
    from cospa_ros.shipped import behaviour_policy
    out = tmp_path / 'ant_leg'
    command = [sys.executable, '-m', 'cospa_ros.cli', 'behaviour', '--task', 'ant_leg',
               '--from', 'policies/ant_weight', '--out', str(out), '--quiet']
    # Run elsewhere than the repository: the documented path names the shipped copy.
    result = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert 'trained on ant_weight' in result.stdout and 'z=1.25:' in result.stdout
    rebuilt, shipped = (load_checkpoint(path) for path in (out, behaviour_policy('ant_leg')))
    assert rebuilt[1]['task_spec'] == shipped[1]['task_spec'] == load_policy(
        out, TASKS['ant_leg']).meta['task_spec']
    assert shipped[1]['learner']['task'] == 'ant_weight' == rebuilt[1]['learner']['task']
    assert shipped[1]['learner']['algorithm'] == 'sac'
    source = load_checkpoint(behaviour_policy('ant_weight'))[0]
    for trees in (rebuilt[0], shipped[0]):
        jax.tree.map(np.testing.assert_array_equal, trees, source)
    for task, source, message in (('goal2d', behaviour_policy('ant_weight'), 'another robot'),
                                  ('ant_leg', tmp_path / 'missing', 'not a cospa checkpoint')):
        refused_out = tmp_path / f'refused_{task}'
        refused = subprocess.run(command[:5] + [task, '--from', str(source), '--out',
                                                str(refused_out)],
                                 capture_output=True, text=True, timeout=600)
        assert refused.returncode == 2 and message in refused.stderr, refused.stderr
        assert 'Traceback' not in refused.stderr and not refused_out.exists()


def test_the_cli_offers_the_behaviour_learners_that_configs_defines():
    """`cospa behaviour --algorithm` lists its choices and its default literally (the parser
    imports no JAX): they must be configs'."""
    from cospa_core.training.configs import BEHAVIOUR_ALGORITHMS, DEFAULT_BEHAVIOUR_ALGORITHM
    from cospa_ros.cli.parser import build_parser
    parser = build_parser()
    behaviour = next(a for a in parser._subparsers._group_actions[0].choices['behaviour']._actions
                     if a.dest == 'algorithm')
    assert tuple(behaviour.choices) == BEHAVIOUR_ALGORITHMS
    assert behaviour.help.endswith(f'Default: {DEFAULT_BEHAVIOUR_ALGORITHM}')


@pytest.mark.parametrize('task', ['goal1d', 'barkour_weight'])
def test_the_cli_refuses_a_learner_for_a_task_that_trains_its_own(task, tmp_path):
    """--algorithm is an Ant's choice: given for another task it must be refused, not ignored."""
    result = subprocess.run([sys.executable, '-m', 'cospa_ros.cli', 'behaviour', '--task', task,
                             '--algorithm', 'td3', '--out', str(tmp_path / 'out')],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "--algorithm chooses an Ant's learner" in result.stderr
    assert 'Traceback' not in result.stderr and not (tmp_path / 'out').exists()


def test_a_learner_given_z_sees_each_transitions_own_episodes_z(tmp_path):
    """value_of_z's aware learner: every observation ends with its episode's z standardised
    (the Oracle's feature), s and s' of one transition with the same z even where the env
    reset into the next episode right after it; a blind run's state is not resumed as one."""
    from cospa_core.policy.checkpoint import load_checkpoint
    from cospa_core.policy.codes import hidden_feature
    config = MujocoSACConfig(**CADENCE)
    actor, metrics = train_behaviour(TASK, config, seed=3, state_dir=tmp_path / 'aware',
                                     progress=False, observe_z=True)
    assert actor['params']['Dense_0']['kernel'].shape[0] == TASK.obs_dim + 1
    trees, _ = load_checkpoint(tmp_path / 'aware')
    buffer = trees['buffer']
    features = hidden_feature(TASK, TASK.schedule.support())[:, 0]
    assert np.isin(buffer['obs'][:, -1], features).all()
    np.testing.assert_array_equal(buffer['next_obs'][:, -1], buffer['obs'][:, -1])
    assert len(np.unique(buffer['obs'][:, -1])) > 1 and len(metrics['return']) >= 16
    train_behaviour(TASK, config, seed=3, state_dir=tmp_path / 'blind', progress=False)
    with pytest.raises(CheckpointError, match='another run'):
        train_behaviour(TASK, config, seed=3, state_dir=tmp_path / 'blind', progress=False,
                        observe_z=True)
