"""Bag archive throughput: fast (bulk numpy) read vs a per-message deserialize loop, and writes.

    .venv/bin/python benchmarks/bench_bags.py [--deployments N] [--task goal2d|ant_weight|...]
        [--logger-soak /tmp/soak.json]

Both reads walk the same bytes and run the same checks; they differ only in decoding CDR.
A point-mass archive is written from random arrays; a legged one from episodes that MuJoCo
plays in process under random commands (JointState with velocities, /odom, /commands and
/reward, as the simulator node and the logger record them). Writes the task's figures into
results/bags.json under "tasks" (other tasks' figures are kept) and prints a table.
`--logger-soak` adds the logger's figures from a `benchmarks/logger_soak.py --rates 700` result
(an external publisher at 2.1 kHz in all).
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import Reader

from cospa_core.deployments import Deployments
from cospa_core.tasks.registry import TASKS
from cospa_core.training.generate import has_jax_dynamics
from cospa_ros.bag_format import read_archive, write_deployments, write_robot_deployments


def synthetic(task, n: int, seed: int = 0) -> Deployments:
    rng = np.random.default_rng(seed)
    m, h = task.episodes_per_deployment, task.horizon
    states = rng.uniform(-2, 2, (n, m, h + 1, task.obs_dim)).astype(np.float32)
    mask = np.ones((n, m, h), bool)
    return Deployments(states[:, :, :-1],
                       rng.uniform(-0.1, 0.1, (n, m, h, task.act_dim)).astype(np.float32),
                       rng.normal(size=(n, m, h)).astype(np.float32), states[:, :, 1:], mask,
                       ~mask, rng.uniform(0, 6, (n, m)).astype(np.float32))


def write_archive(task, n: int, out: Path, seed: int = 0) -> Deployments:
    """Write n deployments of the task to `out`; returns what reading them must give."""
    if has_jax_dynamics(task):
        d = synthetic(task, n, seed)
        write_deployments(d, task, out, progress=False)
        return d
    from cospa_core.sim.rollout import play_episodes, to_deployments
    rng = np.random.default_rng(seed)
    hidden = np.resize(task.schedule.support(), n * task.episodes_per_deployment)
    episodes = play_episodes(task, lambda obs, _: rng.uniform(-1, 1, (len(obs), task.act_dim)),
                             hidden, progress=True)
    write_robot_deployments(episodes, task, out, progress=False)
    return to_deployments(episodes, task)


def best_of(repeats: int, fn) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--deployments', type=int, default=100)
    parser.add_argument('--task', default='goal2d', choices=sorted(TASKS))
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--out', type=Path, default=Path('results/bags.json'))
    parser.add_argument('--logger-soak', type=Path, help='a logger_soak.py result to include')
    args = parser.parse_args()
    task = TASKS[args.task]
    with tempfile.TemporaryDirectory() as tmp:
        archive = Path(tmp) / 'archive'
        start = time.perf_counter()
        d = write_archive(task, args.deployments, archive)
        if has_jax_dynamics(task):  # writing arrays alone; a legged archive's time includes MuJoCo
            archives = iter(range(10**6))
            write_s = best_of(args.repeats, lambda: write_deployments(
                d, task, Path(tmp) / f'w{next(archives)}', progress=False))
        else:
            write_s = time.perf_counter() - start
        n_msgs = 0
        for bag in sorted(archive.iterdir()):
            with Reader(bag) as reader:
                n_msgs += reader.message_count
        fast_s = best_of(args.repeats, lambda: read_archive(archive, cache=False, progress=False))
        loop_s = best_of(args.repeats, lambda: read_archive(archive, cache=False, progress=False,
                                                            bulk=False))
        fast = read_archive(archive, cache=False, progress=False).deployments
        assert all(np.array_equal(a, b, equal_nan=True) for a, b in zip(fast, d, strict=True)), \
            'round trip'
        size = sum(f.stat().st_size for f in archive.rglob('*') if f.is_file())
    figures = {
        'deployments': args.deployments,
        'episodes_per_deployment': task.episodes_per_deployment, 'horizon': task.horizon,
        'n_messages': n_msgs, 'archive_bytes': size, 'repeats_best_of': args.repeats,
        'read_fast_s': fast_s, 'read_loop_s': loop_s, 'write_s': write_s,
        'write_includes_simulation': not has_jax_dynamics(task),
        'read_fast_msgs_per_s': n_msgs / fast_s, 'read_loop_msgs_per_s': n_msgs / loop_s,
        'read_speedup': loop_s / fast_s, 'write_msgs_per_s': n_msgs / write_s,
        'command': f'benchmarks/bench_bags.py --task {task.name} --deployments '
                   f'{args.deployments} --repeats {args.repeats}',
    }
    result = json.loads(args.out.read_text()) if args.out.exists() else {}
    result.setdefault('tasks', {})[task.name] = figures
    if args.logger_soak:
        soak = json.loads(args.logger_soak.read_text())
        result['logger'] = {'command': soak['command'], 'cpus': soak['cpus'], **{
            k: soak['cases'][0][k] for k in (
                'total_achieved_hz', 'seconds', 'lost', 'logger_cpu_fraction_of_one_core',
                'publisher_cpu_fraction_of_one_core')}}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + '\n')
    print(f'{task.name}: {n_msgs} messages in {args.deployments} bags ({size / 1e6:.1f} MB), '
          f'best of {args.repeats}')
    print(f'{"operation":<40}{"seconds":>10}{"msgs/s":>12}')
    for label, seconds in (('read: bulk numpy decode (read_archive)', fast_s),
                           ('read: per-message deserialize_cdr loop', loop_s),
                           ('write' + (' (with MuJoCo)' if not has_jax_dynamics(task) else ''),
                            write_s)):
        print(f'{label:<40}{seconds:>10.3f}{n_msgs / seconds:>12.0f}')
    print(f'read speedup {loop_s / fast_s:.1f}x -> {args.out}')


if __name__ == '__main__':
    main()
