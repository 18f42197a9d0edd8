"""Tasks and schedules against the paper's appendix; statistics; checkpoints; imports."""
import hashlib
import json
import math
import pkgutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cospa_core
from cospa_core.analysis.stats import ci95, iqm, summarize
from cospa_core.policy.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from cospa_core.tasks.registry import TASKS, get_task, task_from_dict, task_to_dict
from cospa_core.tasks.schedules import Schedule, sample_hidden_parameters


def test_goal1d_dynamics_and_reward():
    task = TASKS['goal1d']
    s, r = task.step(jnp.array([0.5]), jnp.array([0.3]), jnp.float32(1.0))
    assert np.allclose(s, [0.6])            # action clipped to 0.1
    assert np.isclose(r, -0.5)              # -|s - g| on the pre-step state, g = z
    s, _ = task.step(jnp.array([1.95]), jnp.array([0.1]), jnp.float32(-1.0))
    assert np.allclose(s, [2.0])            # state clipped to [-2, 2]


def test_goal2d_reward_is_distance_to_goal_on_circle():
    task = TASKS['goal2d']
    z = jnp.float32(math.pi / 2)            # g = (sin z, cos z) = (1, 0)
    s, r = task.step(jnp.array([0.0, 0.0]), jnp.array([0.05, -0.2]), z)
    assert np.isclose(r, -1.0)
    assert np.allclose(s, [0.05, -0.1])


def test_wind2d_drift_sparse_reward_and_origin_start():
    task = TASKS['wind2d']
    z = jnp.float32(0.0)                    # wind 0.09 * (sin 0, cos 0) = (0, 0.09)
    s, r = task.step(jnp.array([0.0, 0.0]), jnp.array([0.1, 0.0]), z)
    assert np.allclose(s, [0.1, 0.09])
    assert r == 0.0
    _, r = task.step(jnp.array([0.9, 0.1]), jnp.zeros(2), z)
    assert r == 1.0                         # within 0.2 of g = (1, 0)
    assert np.allclose(task.reset(jax.random.key(0), z), [0.0, 0.0])


def test_resets_are_uniform_in_the_box():
    task = TASKS['goal2d']
    s0 = jax.vmap(lambda k: task.reset(k, 0.0))(jax.random.split(jax.random.key(1), 4000))
    assert float(s0.min()) >= -2 and float(s0.max()) <= 2
    assert abs(float(s0.mean())) < 0.1 and abs(float(s0.std()) - 4 / math.sqrt(12)) < 0.05


def test_schedules_give_the_papers_sequences():
    key = jax.random.key(0)
    z1 = sample_hidden_parameters(key, TASKS['goal1d'].schedule, 2, 10)
    assert np.array_equal(z1[0], [-1, 1] * 5)
    z2 = sample_hidden_parameters(key, TASKS['goal2d'].schedule, 1, 8)[0]
    step = 3 * math.pi / 8
    assert np.allclose(z2, np.array([2, 3, 4, 3, 2, 1, 0, 1]) * step, atol=1e-6)
    zw = sample_hidden_parameters(key, TASKS['wind2d'].schedule, 1, 6)[0]
    assert np.allclose(zw, np.array([0, 1, 2, 3, 4, 0]) * 2 * math.pi / 5, atol=1e-6)
    assert TASKS['goal2d'].episodes_per_deployment == 20
    assert TASKS['wind2d'].episodes_per_deployment == 20
    assert TASKS['goal1d'].episodes_per_deployment == 10


def test_random_phase_shifts_each_deployment():
    z = np.asarray(sample_hidden_parameters(jax.random.key(3), TASKS['wind2d'].schedule, 200, 5,
                                            random_phase=True))
    assert len({tuple(row) for row in z}) == 5           # all five phases occur
    assert all(sorted(row) == sorted(z[0]) for row in z)  # each is a rotation of the period


def test_flipflop_is_a_markov_chain_with_flip_probability():
    sigma = 0.4
    z = np.asarray(sample_hidden_parameters(jax.random.key(2), Schedule('flipflop', -1, 1,
                                            sigma=sigma), 4000, 10))
    flips = (z[:, 1:] != z[:, :-1]).mean()
    assert abs(flips - (1 - sigma / 2)) < 0.01
    assert np.all(z[:, 0] == -1)


def test_task_from_yaml_dict_round_trip(tmp_path):
    spec = {'base': 'wind2d', 'name': 'wind_slow', 'episodes_per_deployment': 12,
            'schedule': {'shape': 'cycle', 'values': [0.0, 1.5, 3.0]}}
    task = task_from_dict(spec)
    assert task.episodes_per_deployment == 12 and task.dynamics == 'wind2d'
    assert np.allclose(task.schedule.table(), [0.0, 1.5, 3.0])
    path = tmp_path / 'task.yaml'
    path.write_text(json.dumps(spec))           # JSON is valid YAML
    assert get_task(str(path)) == task
    assert task_from_dict(task_to_dict(task)) == task
    with pytest.raises(ValueError, match='triangle'):
        task_from_dict({'base': 'goal2d', 'schedule': {'shape': 'triangle', 'period': 6}})
    with pytest.raises(ValueError, match='unknown task'):
        get_task('no_such_task')


def test_ci95_and_iqm():
    assert ci95(np.array([1.0])) == 0.0
    assert np.isclose(ci95(np.array([1.0, 2.0, 3.0])), 4.303 * 1.0 / math.sqrt(3), atol=1e-3)
    assert iqm(np.array([0.0, 1.0, 2.0, 3.0, 100.0, -100.0, 1.5, 2.5])) == pytest.approx(1.75)
    assert summarize(np.array([2.0, 4.0]))['seeds'] == 2


def test_checkpoint_round_trip_and_refusals(tmp_path):
    trees = {'actor': {'Dense_0': {'kernel': np.arange(6, dtype=np.float32).reshape(2, 3),
                                   'bias': np.zeros(3, np.float32)}}, 'norm': {'mean': np.ones(2)}}
    path = save_checkpoint(tmp_path / 'ckpt', trees, {'task': 'goal2d', 'kind': 'policy'})
    loaded, meta = load_checkpoint(path, expect={'task': 'goal2d'})
    assert np.array_equal(loaded['actor']['Dense_0']['kernel'], trees['actor']['Dense_0']['kernel'])
    assert meta['kind'] == 'policy'
    with pytest.raises(CheckpointError, match="task is 'goal2d', expected 'wind2d'"):
        load_checkpoint(path, expect={'task': 'wind2d'})
    # Tamper with one byte of the arrays: the checksum refuses it.
    data = bytearray((path / 'arrays.npz').read_bytes())
    data[-40] ^= 0xFF
    (path / 'arrays.npz').write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match='modified or is corrupt'):
        load_checkpoint(path)
    # A manifest edited to match a different shape is refused too.
    save_checkpoint(path, trees, {'task': 'goal2d'})
    meta = json.loads((path / 'checkpoint.json').read_text())
    meta['arrays']['norm/mean']['shape'] = [3]
    (path / 'checkpoint.json').write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match='norm/mean'):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match='not a cospa checkpoint'):
        load_checkpoint(tmp_path)
    # A cut-off arrays file whose checksum was rewritten to match is refused as unreadable.
    save_checkpoint(path, trees, {'task': 'goal2d'})
    cut = (path / 'arrays.npz').read_bytes()[:100]
    (path / 'arrays.npz').write_bytes(cut)
    meta = json.loads((path / 'checkpoint.json').read_text())
    meta['arrays_sha256'] = hashlib.sha256(cut).hexdigest()
    (path / 'checkpoint.json').write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match=r'arrays.npz: unreadable arrays \(BadZipFile'):
        load_checkpoint(path)


# The modules that load MuJoCo when imported: the robots' models, MuJoCo's simulation, the legged
# behaviour learners and the legged evaluation. Everything else, the task registry and the whole
# point-mass pipeline included, loads without it.
MUJOCO_MODULES = ('cospa_core.tasks.robot_models', 'cospa_core.sim.batch',
                  'cospa_core.sim.rollout', 'cospa_core.sim.video', 'cospa_core.behaviour.legged',
                  'cospa_core.behaviour.gait', 'cospa_core.training.evaluate_legged')


def test_cospa_core_imports_no_rclpy_and_mujoco_only_for_its_robots():
    """docs/architecture.md's imports column: never rclpy; MuJoCo only in MUJOCO_MODULES."""
    modules = sorted(m.name for m in pkgutil.walk_packages(cospa_core.__path__, 'cospa_core.'))
    code = ('import importlib, sys\n'
            'names = sys.argv[1:]\n'
            'for name in names: importlib.import_module(name)\n'
            'print(sorted({m.split(".")[0] for m in sys.modules} & {"rclpy", "mujoco"}))')

    def imported(names: list[str]) -> list[str]:
        result = subprocess.run([sys.executable, '-c', code, *names], capture_output=True,
                                text=True, timeout=120)
        assert result.returncode == 0, result.stderr
        return result.stdout.split()

    assert set(MUJOCO_MODULES) <= set(modules)
    point_mass = [m for m in modules if m not in MUJOCO_MODULES]
    assert imported(point_mass) == ['[]'], 'update the imports column of docs/architecture.md'
    for module in MUJOCO_MODULES:
        assert imported([module]) == ["['mujoco']"], module


def test_rliable_aggregates_resample_seeds_within_each_task():
    from cospa_core.analysis.stats import blind_oracle_scores, bootstrap_iqm, performance_profile
    by_method, left_out = blind_oracle_scores({
        'a': {'cospa': [0.0, 10.0, 20.0], 'blind': [0.0, 0.0], 'oracle': [20.0, 20.0]},
        'b': {'cospa': [-1.0, -1.0, 3.0], 'blind': [-1.0], 'oracle': [3.0]},
        'z_buys_nothing': {'cospa': [5.0], 'blind': [4.0], 'oracle': [3.0]},
        'no_oracle': {'cospa': [5.0], 'blind': [4.0]}})
    assert left_out == ['z_buys_nothing', 'no_oracle']
    scores = by_method['cospa']
    assert sorted(scores) == ['a', 'b']
    np.testing.assert_allclose(scores['a'], [0.0, 0.5, 1.0])
    np.testing.assert_allclose(scores['b'], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(by_method['oracle']['a'], [1.0, 1.0])
    agg = bootstrap_iqm(scores, reps=500)
    assert agg['runs'] == 6 and agg['iqm'] == pytest.approx(np.mean([0.0, 0.0, 0.5, 1.0]))
    assert 0.0 <= agg['ci_low'] <= agg['iqm'] <= agg['ci_high'] <= 1.0
    assert bootstrap_iqm({'a': [0.3, 0.3], 'b': [0.3]})['ci_low'] == pytest.approx(0.3)
    np.testing.assert_allclose(performance_profile(scores, [-0.1, 0.0, 0.5, 1.0]),
                               [1.0, 3 / 6, 2 / 6, 0.0])


def test_the_trainer_splits_methods_between_its_two_workers_by_cost():
    from cospa_core.training.parallel import worker_groups
    assert worker_groups(('cospa', 'blind', 'oracle')) == [('cospa',), ('blind', 'oracle')]
    assert worker_groups(('blind', 'cospa', 'vrnn', 'borel', 'contrabar', 'oracle')) == [
        ('cospa', 'contrabar', 'oracle'), ('vrnn', 'borel', 'blind')]   # costs 6 and 5
    assert worker_groups(('blind',)) == [('blind',)]
    assert sorted(sum(worker_groups(('oracle', 'blind', 'borel')), ())) == [
        'blind', 'borel', 'oracle']
