"""The trainer on bags gives the same result as the in-memory pipeline on the same data."""
import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from cospa_core.training.pipeline import fit_and_evaluate
from cospa_ros.bag_format import read_archive, write_deployments


@pytest.fixture(scope='module')
def archive(short_goal1d, tmp_path_factory):
    task, config, deployments = short_goal1d
    out = tmp_path_factory.mktemp('archive') / 'goal1d'
    write_deployments(deployments, task, out, progress=False)
    return task, config, deployments, out


def test_bag_arrays_equal_the_in_memory_arrays(archive):
    task, _, deployments, out = archive
    read = read_archive(out, cache=False, progress=False)
    assert read.task == task
    for name, a, b in zip(deployments._fields, deployments, read.deployments, strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b)), name


def test_cospa_train_cli_on_bags_writes_the_same_numbers(archive, tmp_path):
    """The bags hold the arrays bit for bit (above), and `cospa train` on them scores as the
    in-memory pipeline does on the arrays."""
    task, config, deployments, out = archive
    run = subprocess.run([sys.executable, '-m', 'cospa_ros.cli', 'train', '--bags', str(out),
                          '--budget', 'tiny', '--seeds', '1', '--methods', 'blind', '--quiet',
                          '--out', str(tmp_path / 'run')], capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    assert '| Blind |' in run.stdout
    metrics = json.loads((tmp_path / 'run' / 'metrics.json').read_text())
    memory, _ = fit_and_evaluate(task, deployments, config, ('blind',), jax.random.key(0),
                                 progress=False)
    assert metrics['methods']['blind']['per_seed'] == pytest.approx(
        memory['blind'].open_loop.tolist(), rel=1e-5)


def test_trainer_refuses_a_bad_archive_clearly(tmp_path):
    (tmp_path / 'empty').mkdir()
    run = subprocess.run([sys.executable, '-m', 'cospa_ros.trainer', '--bags',
                          str(tmp_path / 'empty'), '--ros-args', '-p', 'x:=1'],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert 'Traceback' not in run.stderr and str(tmp_path / 'empty') in run.stderr
