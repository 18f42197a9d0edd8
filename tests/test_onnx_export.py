"""`cospa export`: the ONNX graph commands what the Python policy commands, within 1e-5.

Parity in ONNX Runtime over 1,000 states each: a tiny COSPA on 2D-Goal (a 4-wide code), the
Blind policy trained beside it (a 0-wide episode input, a state normaliser), the shipped Ant
behaviour policy (no normaliser, exploration noise left out) and Barkour's (a per-joint offset,
joint bounds). Then the metadata, the command maps of every kind of task and the refusal of one
that is not affine, and the command line's errors.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
import pytest
from helpers import REPO

from cospa_core.policy.deployed import load_policy
from cospa_core.policy.onnx_export import (
    PRECISIONS,
    ExportError,
    command_map,
    export_policy,
    read_metadata,
    reference_commands,
    run_model,
    sample_states,
)
from cospa_core.tasks.registry import get_task, task_to_dict

STATES = 1000
ANT, BARKOUR = REPO / 'policies' / 'ant_weight', REPO / 'policies' / 'barkour_weight'


@pytest.fixture(scope='module')
def trained(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """COSPA and Blind at the tiny budget on 24 random-command goal2d deployments, no z."""
    import jax

    from cospa_core.policy.deployed import save_policy_checkpoint
    from cospa_core.sim.point_mass import rollout
    from cospa_core.tasks.schedules import sample_hidden_parameters
    from cospa_core.training.configs import default_config
    from cospa_core.training.pipeline import fit

    task = get_task('goal2d')
    config = default_config(task, 'tiny', n_deployments=24, seeds=1)
    hidden = sample_hidden_parameters(jax.random.key(1), task.schedule, 24,
                                      task.episodes_per_deployment, False)

    def act(obs: jax.Array, episode_input: jax.Array, key: jax.Array) -> jax.Array:
        return jax.random.uniform(key, (task.act_dim,), minval=-task.max_action,
                                  maxval=task.max_action)
    d = rollout(task, act, jax.random.key(2), np.asarray(hidden, np.float32)).to_numpy()
    d = d._replace(hidden=np.full_like(d.hidden, np.nan))   # as a robot records it
    results, _ = fit(task, d, config, ('cospa', 'blind'), jax.random.key(0), progress=False)
    root = tmp_path_factory.mktemp('policies')
    return {method: save_policy_checkpoint(root / method, task, config, results[method], [0])
            for method in ('cospa', 'blind')}


def largest_difference(checkpoint: Path, precision: str = 'float64') -> float:
    policy = load_policy(checkpoint)
    model = export_policy(policy, 0.02, precision=precision)
    obs, inputs = sample_states(policy, STATES, seed=1)
    got = run_model(model, obs, inputs)
    want = reference_commands(policy, obs, inputs)
    assert got.shape == want.shape == (STATES, policy.task.act_dim) and got.dtype == np.float32
    return float(np.max(np.abs(got - want)))


def test_parity_on_a_point_mass_with_a_code(trained: dict[str, Path]) -> None:
    assert load_policy(trained['cospa']).input_dim == 4
    difference = largest_difference(trained['cospa'])
    print(f'goal2d cospa: largest difference {difference:.3g}')
    assert difference <= 1e-5


def test_parity_on_blind_a_zero_wide_input(trained: dict[str, Path]) -> None:
    policy = load_policy(trained['blind'])
    assert policy.input_dim == 0 and 'state_norm' in policy.arrays
    difference = largest_difference(trained['blind'])
    print(f'goal2d blind: largest difference {difference:.3g}')
    assert difference <= 1e-5


def test_parity_on_the_ant_and_barkour_behaviour_policies() -> None:
    """Deterministic: the behaviour policy's exploration noise is left out of both sides."""
    for checkpoint in (ANT, BARKOUR):
        policy = load_policy(checkpoint)
        assert policy.input_dim == 0 and policy.noise_std > 0
        difference = largest_difference(checkpoint)
        print(f'{checkpoint.name}: largest difference {difference:.3g}')
        assert difference <= 1e-5
    # float32 graphs differ by the MLP's float32 rounding: what --precision float32 says.
    assert largest_difference(ANT, 'float32') <= 1e-4


def test_a_nan_in_the_observation_commands_what_the_python_policy_does() -> None:
    """act() turns a NaN action into 0; the graph too: Barkour's home pose, not NaN."""
    policy = load_policy(BARKOUR)
    model = export_policy(policy, policy.task.control_dt)
    obs = np.zeros((2, policy.task.obs_dim), np.float32)
    obs[0, 3] = np.nan
    got = run_model(model, obs, np.zeros((2, 0), np.float32))
    np.testing.assert_allclose(got[0], policy.task.command(np.zeros(12)), atol=1e-6)
    np.testing.assert_allclose(got, reference_commands(policy, obs, np.zeros((2, 0))), atol=1e-6)


def test_the_metadata_and_the_graphs_inputs(trained: dict[str, Path], tmp_path: Path,
                                            capsys: pytest.CaptureFixture) -> None:
    from cospa_ros import cli
    for checkpoint, name in ((trained['cospa'], 'cospa.onnx'), (ANT, 'ant.onnx')):
        assert cli.main(['export', str(checkpoint), '-o', str(tmp_path / name)]) == 0
        out = capsys.readouterr().out
        assert 'largest difference from the Python policy' in out, out
    policy = load_policy(trained['cospa'])
    meta = read_metadata(tmp_path / 'cospa.onnx')
    stored = json.loads((trained['cospa'] / 'checkpoint.json').read_text())
    assert meta['format'] == 'cospa_onnx_policy' and meta['method'] == 'cospa'
    assert meta['joint_names'] == ['x', 'y'] and meta['control_dt'] == 0.02
    assert meta['task'] == task_to_dict(policy.task) == stored['task_spec']
    assert meta['cospa_version'] == stored['cospa_version']
    assert meta['inputs'] == [
        {'name': 'observation', 'size': 2, 'what': meta['inputs'][0]['what']},
        {'name': 'episode_input', 'size': 4, 'what': meta['episode_input']}]
    assert meta['outputs'][0]['name'] == 'command' and meta['outputs'][0]['size'] == 2
    assert 'predicted code' in meta['episode_input'] and '"code only"' in meta['episode_input']
    np.testing.assert_allclose(meta['episode_input_default'],
                               policy.predict(np.zeros((0, 4))), rtol=1e-6)
    assert meta['deterministic'] is True and meta['exploration_noise_left_out'] == 0.0
    assert meta['safe_command'] == [0.0, 0.0] and meta['precision'] == 'float64'
    assert meta['command_map']['scale'] == [0.1, 0.1]

    ant = read_metadata(tmp_path / 'ant.onnx')
    assert ant['method'] == 'behaviour' and ant['kind'] == 'behaviour_policy'
    assert ant['control_dt'] == pytest.approx(0.05) and len(ant['joint_names']) == 8
    assert ant['exploration_noise_left_out'] == 0.1 and ant['deterministic'] is True
    assert ant['inputs'][1]['size'] == 0 and 'blind to z' in ant['episode_input']
    assert ant['episode_input_default'] == []
    session = onnxruntime.InferenceSession(str(tmp_path / 'ant.onnx'),
                                           providers=['CPUExecutionProvider'])
    assert [(i.name, i.shape, i.type) for i in session.get_inputs()] == [
        ('observation', ['batch', 26], 'tensor(float)'),
        ('episode_input', ['batch', 0], 'tensor(float)')]
    assert [(o.name, o.shape) for o in session.get_outputs()] == [('command', ['batch', 8])]
    model = onnx.load(str(tmp_path / 'ant.onnx'))
    assert model.opset_import[0].version == 17 and model.ir_version == 8
    assert {node.op_type for node in model.graph.node} <= {
        'Concat', 'Cast', 'Sub', 'Div', 'MatMul', 'Add', 'Relu', 'Tanh', 'IsNaN', 'Where', 'Mul',
        'Max', 'Min'}


def test_a_fixed_batch_for_a_controller(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from cospa_ros import cli
    from cospa_ros.cli.export import PRECISIONS as CLI_PRECISIONS
    assert CLI_PRECISIONS == PRECISIONS
    out = tmp_path / 'ant.onnx'
    assert cli.main(['export', str(ANT), '-o', str(out), '--batch', '1', '--precision',
                     'float32']) == 0
    assert '[1, 26]' in capsys.readouterr().out
    session = onnxruntime.InferenceSession(str(out), providers=['CPUExecutionProvider'])
    assert session.get_inputs()[0].shape == [1, 26] and read_metadata(out)['precision'] == \
        'float32'
    command = session.run(None, {'observation': np.zeros((1, 26), np.float32),
                                 'episode_input': np.zeros((1, 0), np.float32)})[0]
    assert command.shape == (1, 8)


def test_every_tasks_command_map_is_its_command() -> None:
    """The point masses, the Ant, Barkour and a YAML robot: affine and clipped per joint."""
    from cospa_core.tasks.legged import BARKOUR_HOME
    rng = np.random.default_rng(3)
    for name in ('goal1d', 'goal2d', 'wind2d', 'ant_weight', 'barkour_weight',
                 str(REPO / 'config' / 'quadruped.yaml')):
        task = get_task(name)
        cmap = command_map(task)
        u = rng.uniform(-1, 1, (50, task.act_dim))
        np.testing.assert_allclose(cmap(u), [task.command(task.max_action * x) for x in u],
                                   atol=1e-12, err_msg=name)
    np.testing.assert_array_equal(command_map(get_task('barkour_weight')).offset, BARKOUR_HOME)
    robot = get_task(str(REPO / 'config' / 'quadruped.yaml'))
    np.testing.assert_allclose(command_map(robot).lower, robot.lower)


def test_a_task_whose_commands_are_not_affine_is_refused() -> None:
    import dataclasses

    from cospa_core.tasks.point_mass import PointMassTask

    @dataclasses.dataclass(frozen=True)
    class Squashed(PointMassTask):
        def command(self, action: np.ndarray) -> np.ndarray:
            return self.max_action * np.tanh(np.asarray(action, np.float64) / self.max_action)

    squashed = Squashed(**{f.name: getattr(get_task('goal1d'), f.name)
                           for f in dataclasses.fields(PointMassTask)})
    with pytest.raises(ExportError, match='differ from the per-joint affine map'):
        command_map(squashed)

    class Unknown:
        name, act_dim, max_action = 'mystery', 2, 1.0
    with pytest.raises(ExportError, match="task 'mystery' .*not one this exporter knows"):
        command_map(Unknown())


def test_a_missing_or_wrong_checkpoint_is_one_error_line(
        trained: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from cospa_ros import cli
    tampered = shutil.copytree(ANT, tmp_path / 'tampered')
    with open(tampered / 'arrays.npz', 'ab') as stream:
        stream.write(b'\0')
    baseline = shutil.copytree(trained['blind'], tmp_path / 'vrnn')
    meta = json.loads((baseline / 'checkpoint.json').read_text())
    (baseline / 'checkpoint.json').write_text(json.dumps({**meta, 'method': 'vrnn'}))
    (tmp_path / 'folder.onnx').mkdir()
    refusals = {
        tmp_path / 'nowhere': 'not a cospa checkpoint',
        REPO / 'bags' / 'goal2d': 'not a cospa checkpoint',
        ANT / 'arrays.npz': 'not a cospa checkpoint',
        tampered: 'do not match the checksum',
        baseline: "a 'vrnn' policy, a baseline",
    }
    for checkpoint, message in refusals.items():
        out = tmp_path / 'policy.onnx'
        assert cli.main(['export', str(checkpoint), '-o', str(out)]) == 2, checkpoint
        err = capsys.readouterr().err
        assert err.count('\n') == 1 and err.startswith('cospa: error: '), err
        assert str(checkpoint) in err and message in err and not out.exists(), err
    assert cli.main(['export', str(ANT), '-o', str(tmp_path / 'folder.onnx')]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and 'folder.onnx: a folder is in the way' in err, err
    assert cli.main(['export', str(ANT), '-o', str(tmp_path / 'x.onnx'), '--seed', '1']) == 2
    assert 'no seed index 1' in capsys.readouterr().err
