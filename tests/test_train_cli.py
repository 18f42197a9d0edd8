"""`cospa train` on a robot's archive (no z), `cospa evaluate` of its checkpoint, and the
refusals a user meets: the Oracle without z, too few deployments to hold any out."""
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO

from cospa_ros.bag_format import write_deployments


def cospa(*args: object, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'cospa_ros.cli', *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope='module')
def robot_archive(short_goal1d, tmp_path_factory):
    """A goal1d archive as a robot records it: z is not in the bags."""
    task, _, deployments = short_goal1d
    out = tmp_path_factory.mktemp('robot') / 'goal1d'
    write_deployments(deployments._replace(hidden=np.full_like(deployments.hidden, np.nan)),
                      task, out, progress=False)
    return task, deployments, out


@pytest.fixture(scope='module')
def robot_run(robot_archive, tmp_path_factory):
    _, _, archive = robot_archive
    out = tmp_path_factory.mktemp('run') / 'run'
    run = cospa('train', '--bags', archive, '--budget', 'tiny', '--seeds', '1', '--quiet',
                '--workers', '2', '--out', out)
    return run, out


def test_an_archive_without_z_trains_cospa_and_blind(robot_run):
    run, out = robot_run
    assert run.returncode == 0, run.stderr[-3000:]
    assert 'Training diagnostics (no z needed' in run.stdout
    metrics = json.loads((out / 'metrics.json').read_text())
    assert sorted(metrics['methods']) == ['blind', 'cospa']
    cospa_entry = metrics['methods']['cospa']
    assert 'open_loop' not in cospa_entry  # no z: nothing to replay in simulation
    for key in ('cpc_accuracy_held_out', 'predictor_mse_held_out', 'code_separation',
                'td3bc_losses'):
        assert key in cospa_entry['diagnostics'], key
    assert 0.0 <= cospa_entry['diagnostics']['cpc_accuracy_held_out']['mean'] <= 1.0
    kept = {m: (out / 'checkpoints' / m).is_dir() for m in ('cospa', 'blind')}
    for method, entry in metrics['methods'].items():
        assert kept[method] == (len(entry['failed_seeds']) < len(entry['health'])), method
    assert (out / 'td3bc_losses.png').read_bytes()[:4] == b'\x89PNG'
    assert 'data:image/png;base64' in (out / 'report.html').read_text()   # the run's page


def test_the_checkpoint_evaluates_with_the_schedules_z(robot_run, tmp_path):
    _, out = robot_run
    checkpoint = out / 'checkpoints' / 'cospa'
    if not checkpoint.is_dir():
        pytest.skip('the tiny budget left no healthy COSPA seed')
    report = tmp_path / 'evaluation.json'
    run = cospa('evaluate', checkpoint, '--closed-loop', '--out', report)
    assert run.returncode == 0, run.stderr[-3000:]
    figures = json.loads(report.read_text())
    assert figures['z'] == 'schedule' and figures['held_out_deployments'] == 6
    assert np.isfinite(figures['open_loop']['mean'])
    assert np.isfinite(figures['closed_loop']['mean'])
    refused = cospa('evaluate', checkpoint, '--z', 'recorded')
    assert refused.returncode == 2 and 'does not record z' in refused.stderr


def test_a_checkpoint_evaluated_on_another_tasks_archive_is_one_error_naming_both(robot_run):
    """A goal1d (short) checkpoint on the shipped goal2d archive: one error that names the
    checkpoint, the archive and both tasks, not one per bag that names neither."""
    _, out = robot_run
    checkpoint = out / 'checkpoints' / 'blind'
    if not checkpoint.is_dir():
        pytest.skip('the tiny budget left no healthy Blind seed')
    shipped = REPO / 'bags' / 'goal2d'
    refused = cospa('evaluate', checkpoint, '--bags', shipped)
    assert refused.returncode == 2, refused.stderr
    assert f"{checkpoint} was trained for task 'goal1d'" in refused.stderr
    assert f"{shipped} holds deployments of task 'goal2d'" in refused.stderr
    assert 'deployment_0000' not in refused.stderr and 'Traceback' not in refused.stderr


def test_a_checkpoint_or_run_another_version_wrote_is_refused_or_left_out(robot_run,
                                                                           tmp_path):
    """checkpoint.json without a field this cospa reads: one error line naming it, exit 2.
    A run whose metrics.json lacks a section's data is left out of `cospa report`, the
    page and the other runs kept."""
    import shutil
    _, out = robot_run
    blind = out / 'checkpoints' / 'blind'
    if not blind.is_dir():
        pytest.skip('the tiny budget left no healthy Blind seed')
    old = shutil.copytree(blind, tmp_path / 'old_checkpoint')
    meta = json.loads((old / 'checkpoint.json').read_text())
    del meta['task_spec']
    (old / 'checkpoint.json').write_text(json.dumps(meta))
    refused = cospa('evaluate', old)
    assert refused.returncode == 2, refused.stderr
    assert 'old_checkpoint: checkpoint.json does not describe a trained method' in refused.stderr
    assert 'Traceback' not in refused.stderr

    runs = tmp_path / 'runs'
    shutil.copytree(out, runs / 'good')
    shutil.copytree(out, runs / 'old')
    metrics = json.loads((runs / 'old' / 'metrics.json').read_text())
    for entry in metrics['methods'].values():
        del entry['health']
    (runs / 'old' / 'metrics.json').write_text(json.dumps(metrics))
    report = cospa('report', runs, '-o', tmp_path / 'report.html')
    assert report.returncode == 0, report.stderr
    assert 'left out' in report.stderr and 'old/metrics.json' in report.stderr
    page = (tmp_path / 'report.html').read_text()
    assert '1 run(s) under' in page and 'Left out' in page


def test_oracle_on_an_archive_without_z_is_one_clear_line(robot_archive, tmp_path):
    _, _, archive = robot_archive
    run = cospa('train', '--bags', archive, '--methods', 'oracle', '--budget', 'tiny',
                '--out', tmp_path / 'run', '--quiet', timeout=300)   # no progress bar lines
    assert run.returncode == 2
    assert run.stderr.strip().count('\n') == 0, run.stderr
    assert 'oracle' in run.stderr and 'does not record' in run.stderr
    assert 'Traceback' not in run.stderr


def test_too_few_deployments_to_hold_any_out_is_a_usage_error(robot_archive, tmp_path):
    task, deployments, _ = robot_archive
    small = tmp_path / 'two'
    write_deployments(deployments.select(slice(0, 1)), task, small, progress=False)
    run = cospa('train', '--bags', small, '--budget', 'tiny', '--out', tmp_path / 'run',
                timeout=300)
    assert run.returncode == 2, run.stderr
    assert f'{small}: 1 readable deployment(s); a train fraction of 0.8 needs at least 3' in \
        run.stderr and 'Traceback' not in run.stderr
    assert not (tmp_path / 'run').exists()           # refused before any training


def _children(pid: int) -> list[int]:
    """The pids whose parent is `pid` (Linux /proc)."""
    found = []
    for stat in Path('/proc').glob('[0-9]*/stat'):
        try:
            fields = stat.read_text().rsplit(')', 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def test_killing_the_trainer_ends_its_worker_processes(robot_archive, tmp_path):
    """A trainer killed with SIGKILL (or by a timeout) leaves no worker training for nobody."""
    _, _, archive = robot_archive
    trainer = subprocess.Popen([sys.executable, '-m', 'cospa_ros.cli', 'train', '--bags',
                                str(archive), '--budget', 'tiny', '--workers', '2', '--quiet',
                                '--out', str(tmp_path / 'run')], cwd=REPO,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    workers: list[int] = []
    while len(workers) < 2 and time.monotonic() < deadline and trainer.poll() is None:
        time.sleep(0.5)
        workers = [p for p in _children(trainer.pid)
                   if b'spawn_main' in Path(f'/proc/{p}/cmdline').read_bytes()]
    assert len(workers) == 2, 'the trainer never started its two workers'
    trainer.kill()
    trainer.wait()
    deadline = time.monotonic() + 30
    while any(Path(f'/proc/{p}').exists() for p in workers) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not [p for p in workers if Path(f'/proc/{p}').exists()]


def test_outputs_are_checked_before_any_work_and_nothing_is_overwritten(tmp_path, capsys):
    """A file in the way, a run or a checkpoint already there, a folder that is not an archive:
    each is refused (exit 2) before training or recording starts, and nothing is lost."""
    from cospa_ros import cli
    a_file, run, notes = tmp_path / 'file', tmp_path / 'run', tmp_path / 'notes'
    a_file.write_text('mine')
    run.mkdir()
    (run / 'metrics.json').write_text('{}')
    notes.mkdir()
    (notes / 'notes.txt').write_text('mine')
    checkpoint = tmp_path / 'policy'
    checkpoint.mkdir()
    (checkpoint / 'checkpoint.json').write_text('{}')
    refusals = {
        ('train', '--bags', 'bags/goal2d', '--out', a_file): 'a file is in the way',
        ('train', '--bags', 'bags/goal2d', '--out', a_file / 'run'): 'is a file, so a folder',
        ('train', '--bags', 'bags/goal2d', '--out', run): 'holds files already',
        ('train', '--bags', 'bags/goal2d', '--task', 'nosuch'): "unknown task 'nosuch'",
        ('train', '--bags', 'bags/goal2d', '--bags', 'bags/goal2d/'): 'overlaps --bags',
        ('train', '--bags', 'bags', '--bags', 'bags/goal2d'): 'overlaps --bags',
        ('behaviour', '--task', 'goal1d', '--out', checkpoint): 'holds a checkpoint already',
        ('bags', 'generate', '--task', 'goal1d', '--out', notes, '--force'):
            'is not a bag archive',
        ('bags', 'generate', '--task', 'goal1d', '--out', tmp_path / 'new',
         '--behaviour-out', checkpoint): f'--behaviour-out {checkpoint} holds a checkpoint',
        ('report', tmp_path, '-o', notes): 'a folder is in the way',
        ('report', run, '-o', tmp_path / 'r.html'): 'metrics.json: not the metrics of a run',
        ('demo', '--bags', tmp_path / 'nowhere'): 'nowhere: no such archive'}
    for argv, message in refusals.items():
        assert cli.main([str(a) for a in argv]) == 2, argv
        err = capsys.readouterr().err
        assert message in err and 'Traceback' not in err, (argv, err)
    assert a_file.read_text() == 'mine' and (notes / 'notes.txt').read_text() == 'mine'
    assert (run / 'metrics.json').read_text() == '{}' and list(run.iterdir()) == [
        run / 'metrics.json']
    assert (checkpoint / 'checkpoint.json').read_text() == '{}'


def test_the_default_run_folder_is_checked_before_training(tmp_path, monkeypatch, capsys):
    from cospa_ros import cli
    monkeypatch.chdir(tmp_path)
    (tmp_path / 'runs').write_text('mine')        # in the way of runs/<task>-<time>
    assert cli.main(['train', '--bags', str(REPO / 'bags' / 'goal2d'), '--quiet']) == 2
    err = capsys.readouterr().err
    assert 'runs' in err and 'is a file' in err and 'Traceback' not in err, err
    assert (tmp_path / 'runs').read_text() == 'mine'


def test_counts_probabilities_and_launch_files_are_checked_before_anything_runs(tmp_path, capsys,
                                                                              monkeypatch):
    from cospa_ros import cli, launcher
    # Refused before any node starts; were it not, no node may start outside a netns.
    monkeypatch.setattr(launcher, 'run', lambda *_: pytest.fail('the nodes were started'))
    for argv, message in (
            (['train', '--bags', 'bags/goal2d', '--td3bc-steps', '0'], 'must be at least 1'),
            (['train', '--bags', 'bags/goal2d', '--seeds', '-2'], 'must be at least 1'),
            (['train', '--bags', 'bags/goal2d', '--workers', '0'], 'must be at least 1'),
            (['train', '--bags', 'bags/goal2d', '--noisy-p', '2'], 'must lie in [0, 1]'),
            (['launch', 'record', '--deployments', '0'], 'must be at least 1')):
        with pytest.raises(SystemExit) as refused:
            cli.main(argv)
        assert refused.value.code == 2 and message in capsys.readouterr().err, argv
    assert cli.main(['run', '--deployments', '1']) == 2
    assert 'at least 2' in capsys.readouterr().err
    (tmp_path / 'broken.yaml').write_text('sim_node: [1\n')
    (tmp_path / 'flat.yaml').write_text('sim_node: 3\n')
    for config, message in (('missing.yaml', 'no such file'), ('broken.yaml', 'not YAML (line 2'),
                            ('flat.yaml', 'maps each node name')):
        assert cli.main(['launch', 'record', '--config', str(tmp_path / config)]) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, err


def test_bags_generate_records_a_behaviour_checkpoint_at_its_own_noise_as_the_node_does(
        tmp_path):
    """With --behaviour and no --noise-levels, an archive is recorded at the noise the policy
    node plays that checkpoint at: its levels, or its one expl_noise if it was saved before
    levels existed; without a checkpoint, at the task's default levels."""
    import jax
    import jax.numpy as jnp

    from cospa_core.networks import Actor
    from cospa_core.policy.deployed import load_policy, save_behaviour_checkpoint
    from cospa_core.tasks.registry import TASKS
    from cospa_core.training.configs import default_config
    from cospa_ros.cli.bags import recording_noise_levels
    task = TASKS['goal1d']
    actor = Actor((8,), task.act_dim).init(jax.random.key(0), jnp.zeros((1, task.obs_dim)))
    older = save_behaviour_checkpoint(tmp_path / 'older', task, default_config(
        task, behaviour_noise_levels=()), actor, expl_noise=0.3)
    today = save_behaviour_checkpoint(tmp_path / 'today', task, default_config(task), actor)
    assert recording_noise_levels(task, load_policy(older, task), None) == (0.3,)
    assert recording_noise_levels(task, load_policy(today, task), None) == (0.1, 0.5, 1.0)
    assert recording_noise_levels(task, load_policy(older, task), (0.2,)) == (0.2,)
    assert recording_noise_levels(task, None, None) == (0.1, 0.5, 1.0)
