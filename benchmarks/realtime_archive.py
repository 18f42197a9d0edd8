"""Does an archive recorded in real time train as well as a lockstep one? (issue 31, 2D-Goal)

    .venv/bin/python benchmarks/realtime_archive.py [--deployments 150] [--seeds 3]
        [--speed 10] [--state-rate 2] [--jitter 0.1] [--work runs/realtime_archive]

A robot keeps its own time: its states come at their own rate, the policy commands on a timer,
and the bag reader pairs the two streams (docs/bag-format.md). In one run, with one behaviour
policy:
1. `cospa bags generate` records a lockstep archive of --deployments (the in-process path,
   which reads bit for bit as a lockstep recording over ROS);
2. `cospa launch record` records an archive of the same size over ROS with the simulator in
   real time (`--speed` times faster than the wall clock, states at --state-rate times the
   control rate, its step timer jittered by --jitter) and the policy node at the control rate;
3. `cospa train` trains COSPA and Blind (--seeds) on each; both runs score their policies in
   simulation on their archive's held-out deployments, open and closed loop;
4. both runs' COSPA checkpoints are scored again on one fresh lockstep archive that neither
   trained on (`cospa evaluate --bags`, another seed): the same held-out deployments for both,
   open and closed loop;
5. the policy trained on the realtime archive drives the realtime simulator over ROS
   (`cospa launch deploy`, its own context, as on a robot) for --deployed deployments.
Prints the table and writes results/realtime_archive.json. The whole run is in its own network
namespace. About 15 minutes on 2 cores at the defaults (100 deployments: 800 s here).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from netns import rerun_in_own_netns

REPO = Path(__file__).resolve().parents[1]
TASK = 'goal2d'
CONTROL_RATE = 50.0   # Hz: a point mass's step (contract.POINT_MASS_STEP_NS) in sim time


def cospa(*args: object, timeout: float = 7200) -> None:
    """Run the `cospa` CLI, failing with its output when it fails."""
    command = [sys.executable, '-m', 'cospa_ros.cli', *map(str, args)]
    print('$ cospa', *map(str, args), flush=True)
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=timeout)
    if result.returncode != 0:
        raise SystemExit(f'cospa {" ".join(map(str, args))} failed '
                         f'({result.returncode}):\n{result.stdout[-3000:]}{result.stderr[-3000:]}')


def realtime_params(args: argparse.Namespace, seed: int) -> list[str]:
    """`cospa launch` parameters of a realtime simulator and a policy node at its rate."""
    params = {'sim_node:task': TASK, 'sim_node:mode': 'realtime', 'sim_node:seed': seed,
              'sim_node:real_time_factor': args.speed, 'sim_node:state_rate': args.state_rate,
              'sim_node:step_jitter': args.jitter, 'sim_node:hidden_in_events': 'true',
              'policy_node:control_rate': CONTROL_RATE * args.speed,
              'policy_node:state_timeout': 0.5}
    return [part for name, value in params.items() for part in ('--param', f'{name}:={value}')]


def scores(run: Path) -> dict:
    """COSPA's and Blind's returns in a run's metrics.json."""
    methods = json.loads((run / 'metrics.json').read_text())['methods']
    return {name: {key: entry[key] for key in ('open_loop', 'closed_loop') if key in entry}
            for name, entry in methods.items()}


def step_spans(archive: Path) -> dict:
    """How many sim steps an archive's transitions span, from the point mass's own motion
    (it moves by its action each step): the share of steps kept as transitions, of
    transitions that moved by about two actions (a command held over two steps) and of those
    that did not move (its effect not yet in the next state)."""
    from cospa_ros.bag_format import read_archive
    d = read_archive(archive, progress=False).deployments
    mask = np.asarray(d.mask)
    moved = np.abs(np.asarray(d.next_obs) - np.asarray(d.obs)).max(-1)[mask]
    ratio = moved / np.maximum(np.abs(np.asarray(d.action)).max(-1)[mask], 1e-9)
    return {'kept': float(mask.mean()), 'two_steps': float((ratio > 1.5).mean()),
            'no_step': float((ratio < 0.5).mean())}


def deployed_return(archive: Path) -> dict:
    """The mean return per episode of a recorded archive, with a 95% CI over deployments."""
    from cospa_core.analysis.stats import summarize
    from cospa_ros.bag_format import read_archive
    d = read_archive(archive, progress=False).deployments
    per_deployment = np.where(d.mask, d.reward, 0.0).sum(-1).mean(-1)
    return summarize(per_deployment)


def within(value: float, summary: dict) -> bool:
    return abs(value - summary['mean']) <= summary['ci95']


def checks(result: dict) -> dict[str, bool]:
    """Issue 31's acceptance 2 on the common evaluation, read both ways where it can be: the
    realtime archive's COSPA within the lockstep one's CI (and the other way round); the
    realtime deployment within the CI of the same policy's lockstep closed loop (simulated),
    and of the lockstep-trained policy's."""
    lock, real = (result['common_evaluation'][name] for name in ('lockstep', 'realtime'))
    own = result['realtime_deployment']['mean']
    return {
        'realtime-trained COSPA within the lockstep-trained CI':
            within(real['open_loop']['mean'], lock['open_loop']),
        'lockstep-trained COSPA within the realtime-trained CI':
            within(lock['open_loop']['mean'], real['open_loop']),
        'realtime deployment within the same policy\'s lockstep closed-loop CI':
            within(own, real['closed_loop']),
        'realtime deployment within the lockstep-trained policy\'s closed-loop CI':
            within(own, lock['closed_loop'])}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--deployments', type=int, default=150)
    parser.add_argument('--deployed', type=int, default=10,
                        help='deployments the realtime-trained policy drives over ROS')
    parser.add_argument('--seeds', type=int, default=3)
    parser.add_argument('--evaluation', type=int, default=30,
                        help='deployments of the archive both policies are scored on')
    parser.add_argument('--speed', type=float, default=10.0,
                        help='sim seconds per wall second of the realtime simulator')
    parser.add_argument('--state-rate', type=int, default=2)
    parser.add_argument('--jitter', type=float, default=0.1)
    parser.add_argument('--work', type=Path, default=REPO / 'runs' / 'realtime_archive')
    parser.add_argument('--domain', type=int, default=63, help='ROS_DOMAIN_ID of the run')
    args = parser.parse_args()
    rerun_in_own_netns(args.domain)
    start = time.perf_counter()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    lockstep, realtime, behaviour = work / 'lockstep', work / 'realtime', work / 'behaviour'
    if not (lockstep / 'deployment_00000').exists():
        cospa('bags', 'generate', '--task', TASK, '--deployments', args.deployments, '--out',
              lockstep, '--behaviour-out', behaviour, '--force', '--quiet')
    if not (realtime / f'deployment_{args.deployments - 1:05d}').exists():
        cospa('launch', 'record', '--checkpoint', behaviour, '--output-dir', realtime,
              '--deployments', args.deployments, *realtime_params(args, seed=1))
    cospa('bags', 'validate', realtime)
    runs = {}
    for name, archive in (('lockstep', lockstep), ('realtime', realtime)):
        run = work / f'run_{name}'
        if not (run / 'metrics.json').exists():
            cospa('train', '--bags', archive, '--methods', 'cospa,blind', '--seeds', args.seeds,
                  '--out', run, '--quiet')
        runs[name] = scores(run)
    evaluation = work / 'evaluation'
    if not (evaluation / f'deployment_{args.evaluation - 1:05d}').exists():
        cospa('bags', 'generate', '--task', TASK, '--deployments', args.evaluation, '--out',
              evaluation, '--behaviour', behaviour, '--seed', 7, '--force', '--quiet')
    common = {}
    for name in ('lockstep', 'realtime'):
        scored = work / f'evaluation_{name}.json'
        if not scored.exists():
            cospa('evaluate', work / f'run_{name}' / 'checkpoints' / 'cospa', '--bags',
                  evaluation, '--closed-loop', '--out', scored, '--quiet')
        entry = json.loads(scored.read_text())
        common[name] = {key: entry[key] for key in ('open_loop', 'per_seed', 'closed_loop',
                                                    'closed_loop_per_seed')}
    deployed = work / 'deployed'
    if not (deployed / f'deployment_{args.deployed - 1:05d}').exists():
        cospa('launch', 'deploy', '--checkpoint', work / 'run_realtime' / 'checkpoints' / 'cospa',
              '--output-dir', deployed, '--deployments', args.deployed,
              *realtime_params(args, seed=2))
    result = {
        'task': TASK, 'deployments': args.deployments, 'seeds': args.seeds,
        'speed': args.speed, 'state_rate': args.state_rate, 'jitter': args.jitter,
        'lockstep': runs['lockstep'], 'realtime': runs['realtime'],
        'common_evaluation': {'deployments': args.evaluation, **common},
        'realtime_deployment': deployed_return(deployed),
        'step_spans': {'lockstep': step_spans(lockstep), 'realtime': step_spans(realtime)},
        'command': ' '.join(sys.argv), 'seconds': time.perf_counter() - start,
        'date': time.strftime('%Y-%m-%d %H:%M')}
    result['checks'] = checks(result)
    for name, entry in common.items():
        print(f'{name}-trained COSPA on the common evaluation: open '
              f'{entry["open_loop"]["mean"]:.2f} ± {entry["open_loop"]["ci95"]:.2f}, closed '
              f'{entry["closed_loop"]["mean"]:.2f} ± {entry["closed_loop"]["ci95"]:.2f}')
    for name in ('lockstep', 'realtime'):
        for method, entry in result[name].items():
            print(f'{name:9s} {method:6s} open {entry["open_loop"]["mean"]:8.2f} ± '
                  f'{entry["open_loop"]["ci95"]:.2f}' + (
                      f'   closed {entry["closed_loop"]["mean"]:8.2f} ± '
                      f'{entry["closed_loop"]["ci95"]:.2f}' if 'closed_loop' in entry else ''))
    own = result['realtime_deployment']
    print(f'realtime deployment over ROS: {own["mean"]:.2f} ± {own["ci95"]:.2f} '
          f'({args.deployed} deployments)')
    for name, spans in result['step_spans'].items():
        print(f'{name} archive: {spans["kept"]:.1%} of steps are transitions; of those '
              f'{spans["two_steps"]:.1%} span two sim steps, {spans["no_step"]:.1%} none')
    for name, holds in result['checks'].items():
        print(f'{name}: {holds}')
    out = REPO / 'results' / 'realtime_archive.json'
    out.write_text(json.dumps(result, indent=1))
    print(f'wrote {out}')


if __name__ == '__main__':
    main()
