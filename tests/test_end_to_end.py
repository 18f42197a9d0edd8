"""Acceptance 1, end to end over ROS on goal1d: record, train without z, deploy.

1. `cospa behaviour` trains the behaviour policy;
2. `cospa launch record`: the simulator (no z in its events), the policy node in behaviour mode
   (its exploration noise levels) and the logger record an archive, as on a robot;
3. `cospa train --bags A --bags B` trains COSPA on it, kept as two archives, as two days of
   field recording are (a small budget);
4. `cospa launch deploy`: the policy node in cospa mode drives the simulator in closed loop,
   its context primed from the recorded archive, while the logger records it;
5. that recording is a valid archive, and its return beats the behaviour policy's on the same
   schedule (same simulator seed: the same z and initial states, deployment by deployment).
   This is the first deployment, with no retraining round: on an archive of several noise
   levels it keeps COSPA's gain (issue 28; benchmarks/closed_loop.py measures the retraining
   loop that an archive of one level needs).

About 2.5 minutes alone on two quiet cores (about a minute for the training round): in
`make test` it runs first, on one core beside the rest of the suite.
"""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, bag_metadata, needs_netns, product_env, run_in_netns

from cospa_ros.bag_format import read_archive
from cospa_ros.contract import META_HIDDEN_RECORDED

RECORDED, DEPLOYED = 60, 4    # deployments of 10 x 50 steps
# The fast budget's predictor (1000 updates; tiny's 200 left its held-out MSE at ~1, i.e. no
# prediction), with fewer CPC and TD3+BC updates: about a minute on 2 quiet cores.
TRAINING = ['--budget', 'fast', '--methods', 'cospa', '--seeds', '1', '--cpc-steps', '1000',
            '--td3bc-steps', '3000']


def cospa(*args: object, timeout: float = 900) -> str:
    """Run the `cospa` CLI; its output, after asserting exit status 0."""
    import subprocess
    result = subprocess.run([sys.executable, '-m', 'cospa_ros.cli', *map(str, args)], cwd=REPO,
                            capture_output=True, text=True, timeout=timeout, env=product_env())
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return result.stdout


def launch(bringup: str, checkpoint: Path, out: Path, deployments: int, domain: int,
           *params: str) -> str:
    """`cospa launch` in its own netns, the simulator at seed 0 (every run plays the same z and
    initial states); its output (every node's log), asserting exit 0."""
    argv = [sys.executable, '-m', 'cospa_ros.cli', 'launch', bringup, '--checkpoint',
            str(checkpoint), '--output-dir', str(out), '--deployments', str(deployments),
            '--param', 'sim_node:seed:=0']
    for p in params:
        argv += ['--param', p]
    result = run_in_netns(argv, domain, timeout=600, env=product_env(), cwd=REPO)
    output = result.stdout + result.stderr
    assert result.returncode == 0, output[-6000:]
    assert 'Traceback' not in output, output[-6000:]
    return output


def mean_return(archive: Path, deployments: int) -> float:
    d = read_archive(archive, progress=False).deployments
    assert d.mask.all()
    return float(np.asarray(d.reward)[:deployments].sum(-1).mean())


@needs_netns
def test_record_train_deploy_closed_loop_over_ros(tmp_path: Path, private_cache: None) -> None:
    behaviour, recorded, run, deployed = (
        tmp_path / n for n in ('behaviour', 'recorded', 'run', 'deployed'))
    cospa('behaviour', '--task', 'goal1d', '--budget', 'tiny', '--out', behaviour, '--quiet')

    launch('record', behaviour, recorded, RECORDED, 51)
    data = read_archive(recorded, progress=False)
    assert data.deployment_ids == list(range(RECORDED))
    assert np.isnan(data.deployments.hidden).all()             # z not recorded
    assert all(bag_metadata(b)[META_HIDDEN_RECORDED] == 'false' for b in data.bags)
    first_day, second_day = tmp_path / 'first_day', tmp_path / 'second_day'
    for day, bags in ((first_day, data.bags[:RECORDED // 2]),
                      (second_day, data.bags[RECORDED // 2:])):
        day.mkdir()
        for bag in bags:
            shutil.copytree(bag, day / bag.name)

    cospa('train', '--bags', first_day, '--bags', second_day, *TRAINING, '--out', run,
          '--quiet')
    metrics = json.loads((run / 'metrics.json').read_text())
    checkpoint = run / 'checkpoints' / 'cospa'
    assert (checkpoint / 'checkpoint.json').is_file(), metrics

    output = launch('deploy', checkpoint, deployed, DEPLOYED, 52,
                    f'policy_node:context_bag:={second_day}')
    assert 'context primed with 5 episode(s)' in output
    assert 'OK' in cospa('bags', 'validate', deployed)

    closed, behaviour_return = mean_return(deployed, DEPLOYED), mean_return(recorded, DEPLOYED)
    print(f'closed loop {closed:.1f}, behaviour {behaviour_return:.1f} (mean episode return, '
          f'{DEPLOYED} deployments)')
    assert closed > behaviour_return, (closed, behaviour_return)


@pytest.mark.parametrize('bringup', ['record', 'deploy'])
def test_launch_files_describe_the_same_bringup(bringup: str) -> None:
    pytest.importorskip('launch_ros')
    import importlib.util

    spec = importlib.util.spec_from_file_location('bringup', REPO / 'launch' /
                                                  f'{bringup}.launch.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    description = module.generate_launch_description()
    executables = [getattr(e, 'node_executable', None) for e in description.entities]
    assert [e for e in executables if e] == ['sim_node', 'policy_node', 'logger_node']


@pytest.mark.parametrize('bringup', ['record', 'deploy'])
def test_launch_starts_each_node_with_the_bringup_yaml(bringup: str,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    import yaml

    from cospa_ros import launcher
    from cospa_ros.cli.launch import main
    from cospa_ros.launcher import config_file, node_commands, nodes
    monkeypatch.setattr(launcher, 'run', lambda *_: pytest.fail('the nodes were started'))

    config = config_file(bringup)
    assert config == REPO / 'config' / f'{bringup}.yaml'
    sections = yaml.safe_load(config.read_text())
    assert sorted(sections) == sorted(name for name, _, _ in nodes(bringup))
    assert sections['policy_node']['ros__parameters']['mode'] == \
        {'record': 'behaviour', 'deploy': 'cospa'}[bringup]
    assert sections['sim_node']['ros__parameters']['hidden_in_events'] is False
    commands = dict(node_commands(bringup, {'policy_node': ['seed:=1']}))
    assert commands['policy_node'][-5:] == ['--ros-args', '--params-file', str(config), '-p',
                                            'seed:=1']
    assert all(argv[:2] == [sys.executable, '-m'] and str(config) in argv
               for argv in commands.values())
    assert main([bringup, '--param', 'nobody:x:=1']) == 2    # one error line, exit 2
