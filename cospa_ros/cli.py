"""`cospa`: record, check, train and evaluate COSPA from the command line.

Run `cospa <command> --help` for each command's options.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from cospa_ros.shipped import ARCHIVE, candidates, shipped

if TYPE_CHECKING:  # the parser imports no JAX: the learning code loads per command
    from cospa_core.tasks.interface import Task

# The demo's budget: 2 seeds and 6k TD3+BC updates (the paper: 10k) keep it near 5 minutes.
DEMO_SEEDS, DEMO_TD3BC_STEPS = 2, 6_000

EPILOG = """\
typical use:
  cospa demo                              train on the shipped archive, print the results table
  cospa bags inspect bags/goal2d          what is in an archive
  cospa bags validate my_archive/         check an archive before training (exit 2 on problems)
  cospa train --bags my_archive/ --out runs/mine
  cospa train --bags behaviour_archive/ --bags policy_archive/   retrain on the policy's own
  cospa evaluate runs/mine/checkpoints/cospa --closed-loop
  cospa behaviour --task goal1d --out policies/goal1d_behaviour   a policy to record with
  cospa run --task wind2d --seeds 5       generate data in-process and train (benchmarks)
  cospa bags generate --task goal1d --out my_bags/goal1d --deployments 200
"""


class UsageError(Exception):
    """A user error: printed as one clear message, exit code 2, no traceback."""


def positive_int(text: str) -> int:
    """An argparse type: an integer of at least 1 (a count of seeds, steps or deployments)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not an integer') from None
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be at least 1, got {value}')
    return value


def probability(text: str) -> float:
    """An argparse type: a number in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a number') from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f'must lie in [0, 1], got {value}')
    return value


def _add_training_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--methods',
                        help='comma-separated: cospa, blind (no z), oracle (true z), '
                             'noisy_oracle (true z, P(z~=z) = --noisy-p), and the paper\'s '
                             'baselines vrnn, borel (BOReL--) and contrabar (ContraBAR--), '
                             'which need no z. Default: cospa, blind and, where the data '
                             'records z, oracle')
    parser.add_argument('--seeds', type=positive_int, help='training seeds per method (default: 5; '
                        'demo: 2). All seeds train in one vmapped program')
    parser.add_argument('--budget', choices=('fast', 'paper', 'tiny'), default='fast',
                        help="training budgets: 'fast' runs in minutes on a CPU, 'paper' uses the "
                             "paper's step counts (hours per seed on a CPU), 'tiny' is a smoke "
                             'test. Default: %(default)s')
    parser.add_argument('--td3bc-steps', type=positive_int,
                        help='override the TD3+BC update count (rounded up to whole calls)')
    parser.add_argument('--cpc-steps', type=positive_int,
                        help='override the CPC update count (rounded up to whole calls)')
    parser.add_argument('--noisy-p', type=probability, default=0.84,
                        help='P(z~ = z) of the noisy Oracle. Default: %(default)s')
    parser.add_argument('--out', type=Path, help='results folder (default: runs/<task>-<time>)')
    parser.add_argument('--seed', type=int, default=0, help='master random seed')
    parser.add_argument('--quiet', action='store_true', help='no progress bars')
    parser.add_argument('--workers', type=positive_int, default=min(2, os.cpu_count() or 1),
                        help='processes to train in: 2 trains COSPA beside the baselines (the '
                             'same results, about half the time on 2 cores). Default: %(default)s')


def _config(args: argparse.Namespace, task, **overrides: object):
    from cospa_core.training.configs import default_config
    config = default_config(task, getattr(args, 'budget', 'fast'),
                            noisy_oracle_p=getattr(args, 'noisy_p', 0.84), **overrides)
    if getattr(args, 'seeds', None) is not None:
        config = dataclasses.replace(config, seeds=args.seeds)
    if getattr(args, 'td3bc_steps', None) is not None:
        steps = -(-args.td3bc_steps // config.td3bc.updates_per_call)
        config = dataclasses.replace(config, td3bc=dataclasses.replace(
            config.td3bc, train_steps=steps * config.td3bc.updates_per_call))
    if getattr(args, 'cpc_steps', None) is not None:
        steps = -(-args.cpc_steps // config.cpc.updates_per_call)
        config = dataclasses.replace(config, cpc=dataclasses.replace(
            config.cpc, train_steps=steps * config.cpc.updates_per_call))
    return config


def _methods(text: str | None, deployments) -> tuple[str, ...]:
    """The methods --methods names (default: COSPA, Blind, and the Oracle where the data
    records z), checked against the data by pipeline.check_methods."""
    from cospa_core.training.pipeline import check_methods, records_z
    if text is None:
        return ('cospa', 'blind', 'oracle') if records_z(deployments) else ('cospa', 'blind')
    methods = tuple(m.strip() for m in text.split(',') if m.strip())
    try:
        check_methods(methods, deployments)
    except ValueError as error:
        raise UsageError(f'--methods: {error}') from None
    return methods


def _fit_group(task, deployments, config, methods: tuple[str, ...], seed: int,
               progress: bool) -> dict:
    """One worker's share of the methods (a separate process: picklable in and out)."""
    import jax

    from cospa_core.training.pipeline import fit_and_evaluate
    return fit_and_evaluate(task, deployments, config, methods, jax.random.key(seed),
                            progress=progress)[0]


def _exit_with_parent(parent: int) -> None:
    """A worker's initializer: end the worker once the trainer that started it is gone (a
    kill -9 or a timeout would otherwise leave it training for nobody)."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)
    threading.Thread(target=watch, daemon=True).start()


# A method's training cost relative to TD3+BC alone: COSPA adds CPC and the predictor, each
# baseline its representation learner.
TRAINING_COST = {'cospa': 3, 'vrnn': 2, 'borel': 2, 'contrabar': 2}


def worker_groups(methods: tuple[str, ...]) -> list[tuple[str, ...]]:
    """The methods in two groups of about equal TRAINING_COST, COSPA's group first."""
    groups: tuple[list[str], list[str]] = ([], [])
    costs = [0, 0]
    for method in sorted(methods, key=lambda m: (m != 'cospa', -TRAINING_COST.get(m, 1))):
        lighter = int(costs[1] < costs[0])
        groups[lighter].append(method)
        costs[lighter] += TRAINING_COST.get(method, 1)
    return [tuple(g) for g in groups if g]


def _fit_in_parallel(task, deployments, config, methods: tuple[str, ...], seed: int,
                     progress: bool, workers: int) -> dict:
    """The methods in two processes, one per core on a 2-core machine (`worker_groups`).

    Every method's random keys derive from its name, so the results are those of one process.
    Progress bars come from the first process only, COSPA's where it trains.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    groups = worker_groups(methods)
    if workers < 2 or len(groups) < 2:
        return _fit_group(task, deployments, config, methods, seed, progress)
    print(f'training {", ".join(groups[1])} in a second process beside {", ".join(groups[0])}',
          file=sys.stderr)
    with ProcessPoolExecutor(len(groups), mp_context=multiprocessing.get_context('spawn'),
                             initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
        futures = [pool.submit(_fit_group, task, deployments, config, group, seed,
                               progress and i == 0) for i, group in enumerate(groups)]
        done = {name: r for future in futures for name, r in future.result().items()}
    return {m: done[m] for m in methods}


def _fit_and_report(task, deployments, config, methods, args, out: Path,
                    archives: list[str], replace: bool = False) -> dict:
    """Train, then write the run to `out` (with `replace`, the run there is deleted first,
    once training has succeeded: an interrupted demo keeps the last one)."""
    from cospa_core.analysis.html_report import write_report
    from cospa_core.analysis.report import format_table, write_run
    start = time.perf_counter()
    results = _fit_in_parallel(task, deployments, config, methods, args.seed, not args.quiet,
                               getattr(args, 'workers', 1))
    if replace:
        import shutil
        shutil.rmtree(out)
    parts = deployments if isinstance(deployments, list) else [deployments]
    shape = [sum(p.shape[0] for p in parts), *parts[0].shape[1:]]  # no copy of the data
    metrics = write_run(out, task, results, config, {
        'archives': archives, 'train_seconds': time.perf_counter() - start,
        'deployments': list(shape)})
    write_report(out, out / 'report.html')
    print()
    print(format_table(metrics))
    print(f'\nresults, plots and checkpoints: {out}/ (open {out}/report.html)')
    return metrics


def _read_archives(paths: list[Path], args: argparse.Namespace,
                   train_fraction: float | None = None):
    """(task, [Deployments] one per archive) of archives that must hold the same task; with
    `train_fraction`, each must have enough deployments to split (a BagError naming it)."""
    from cospa_ros.bag_format import read_archive
    resolved = [p.resolve() for p in paths]
    for i, a in enumerate(resolved):
        for b in resolved[:i]:
            if a == b or a in b.parents or b in a.parents:
                raise UsageError(f'--bags {paths[i]} overlaps --bags {paths[resolved.index(b)]}: '
                                 'each bag must be in one archive, or its deployments would '
                                 'train in one and be held out in the other')
    task, parts = None, []
    for path in paths:
        archive = read_archive(path, task=args.task, skip_bad=args.skip_bad,
                               salvage=args.salvage, progress=not args.quiet,
                               train_fraction=train_fraction)
        for problem in archive.skipped:
            print(f'skipped: {problem}', file=sys.stderr)
        if task is not None and archive.task != task:
            raise UsageError(f'{path}: its task {archive.task.name!r} differs from that of '
                             f'{paths[0]} ({task.name!r}); train archives of one task together')
        task = archive.task
        parts.append(archive.deployments)
    return task, parts


def cmd_train(args: argparse.Namespace) -> int:
    """Train from one or more bag archives."""
    from cospa_core.config import PipelineConfig
    # The demo's own runs/demo: a previous demo's run there is replaced, once all is checked.
    replace = getattr(args, 'replace_out', False) and (args.out / 'metrics.json').is_file()
    if args.out is not None and not replace:
        new_run_dir(args.out)
    if isinstance(args.task, str):
        args.task = task_named(args.task)
    task, parts = _read_archives(args.bags, args, PipelineConfig.train_fraction)
    config = _config(args, task)
    methods = _methods(args.methods, parts)
    out = args.out or new_run_dir(
        Path('runs') / f'{task.name}-{time.strftime("%Y%m%d-%H%M%S")}')
    try:
        _fit_and_report(task, parts if len(parts) > 1 else parts[0], config, methods, args, out,
                        [str(p.resolve()) for p in args.bags], replace=replace)
    except ValueError as error:  # data that cannot be trained as asked (episodes too short
        # for a baseline's inference window, too few to evaluate after N_c), or a bug: the
        # traceback goes to a file, as for an internal error
        raise UsageError(f'{error} (traceback: {_traceback_file()})') from None
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Train on the shipped archive and print the table."""
    if args.bags is not None and not args.bags.exists():
        raise UsageError(f'--bags {args.bags}: no such archive')
    args.bags = [args.bags or shipped(ARCHIVE) or candidates(ARCHIVE)[0]]
    if not args.bags[0].exists():
        raise UsageError(f'{args.bags[0]}: the shipped archive is missing; regenerate it with '
                         '`make bags`')
    args.seeds = args.seeds or DEMO_SEEDS
    args.td3bc_steps = args.td3bc_steps or DEMO_TD3BC_STEPS
    if args.out is None:  # the demo's own folder: each demo replaces the last one's run
        args.out, args.replace_out = Path('runs') / 'demo', True
    return cmd_train(args)


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Score a checkpoint's seeds in simulation on held-out deployments."""
    import json

    import jax
    import numpy as np

    from cospa_core.analysis.stats import summarize
    from cospa_core.deployments import join, split
    from cospa_core.policy.checkpoint import load_checkpoint
    from cospa_core.policy.deployed import POLICY_KIND, config_from_dict
    from cospa_core.tasks.registry import task_from_dict
    from cospa_core.tasks.schedules import sample_hidden_parameters
    from cospa_core.training.evaluate import evaluate
    from cospa_core.training.generate import require_evaluator
    from cospa_core.training.offline_rl import MethodResult
    trees, meta = load_checkpoint(args.checkpoint)
    if meta.get('kind') != POLICY_KIND:
        raise UsageError(f'{args.checkpoint}: a {meta.get("kind")!r} checkpoint; evaluate takes '
                         'a trained method, <run>/checkpoints/<method>')
    try:
        task = task_from_dict(meta['task_spec'], source=str(args.checkpoint))
        config, method, seeds = config_from_dict(meta['config']), meta['method'], meta['seeds']
    except (KeyError, TypeError, ValueError) as error:
        raise UsageError(f'{args.checkpoint}: checkpoint.json does not describe a trained '
                         f'method this cospa can read ({type(error).__name__}: {error}); '
                         'was it written by another version?') from None
    if args.out:
        check_writable(args.out, '--out', folder=False)
    if args.task and task_named(args.task) != task:
        raise UsageError(f'{args.checkpoint} was trained for task {task.name!r}, not '
                         f'{args.task!r}')
    try:
        require_evaluator(task, '`cospa evaluate`')
    except ValueError as error:
        raise UsageError(f'{args.checkpoint}: {error}') from None
    args.task = task  # every archive read below must hold the checkpoint's task
    if args.bags:  # another archive: all of it provides contexts
        _, parts = _read_archives(args.bags, args)
        held = join(parts)
    else:  # the training archives' held-out deployments, as in training
        archives = meta.get('archives') or []
        if not archives:
            raise UsageError(f'{args.checkpoint} records no training archive; pass --bags')
        _, parts = _read_archives([Path(a) for a in archives], args)
        try:
            held = split(parts, config.train_fraction)[1]
        except ValueError as error:
            raise UsageError(f'{", ".join(archives)}: {error}') from None
    z = args.z or ('recorded' if np.isfinite(held.hidden).all() else 'schedule')
    if z == 'recorded' and not np.isfinite(held.hidden).all():
        raise UsageError('--z recorded: the archive does not record z; use --z schedule, the '
                         "task's schedule from phase 0, as the simulator plays it")
    if z == 'schedule':
        n, m = held.hidden.shape
        held = held._replace(hidden=np.asarray(sample_hidden_parameters(
            jax.random.key(0), task.schedule, n, m, random_phase=False)))
    result = MethodResult(method, trees, {}, [], np.zeros(0, int), np.zeros((0, 0)))
    try:
        scored = evaluate(task, config, result, held, jax.random.key(args.seed),
                          closed_loop=args.closed_loop)
    except ValueError as error:  # e.g. deployments too short to leave an episode after N_c
        raise UsageError(f'{args.checkpoint}: {error}') from None
    report = {'checkpoint': str(args.checkpoint), 'method': method, 'task': task.name,
              'z': z, 'held_out_deployments': int(held.shape[0]), 'seeds': seeds,
              'open_loop': summarize(scored.open_loop), 'per_seed': scored.open_loop.tolist()}
    print(f'{method} on {task.name}, {held.shape[0]} held-out deployments, z {z}: '
          f'open loop {report["open_loop"]["mean"]:.2f} ± {report["open_loop"]["ci95"]:.2f}')
    if scored.closed_loop is not None:
        report['closed_loop'] = summarize(scored.closed_loop)
        report['closed_loop_per_seed'] = scored.closed_loop.tolist()
        print(f'closed loop {report["closed_loop"]["mean"]:.2f} ± '
              f'{report["closed_loop"]["ci95"]:.2f}')
    elif args.closed_loop:
        from cospa_core.methods import CLOSED_LOOP
        print(f'no closed loop: a {method} policy ' + (
            'keeps no context of episodes, so its closed loop is its open loop'
            if method not in CLOSED_LOOP else f'has no closed loop in {task.name}\'s '
            'simulator (only the point masses replay one for it)'))
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))
        print(f'wrote {args.out}')
    return 0


def check_writable(path: Path, option: str, folder: bool) -> None:
    """UsageError now, before any work, where `path` cannot be written as a folder (or, with
    `folder` false, as a file)."""
    from cospa_ros.paths import write_problem
    if (problem := write_problem(path, folder)) is not None:
        raise UsageError(f'{option} {path}: {problem}')


def new_run_dir(path: Path, option: str = '--out') -> Path:
    """A run's folder, checked before training: a run already there is not overwritten (its
    checkpoints would mix with the new ones)."""
    check_writable(path, option, folder=True)
    if path.is_dir() and any(path.iterdir()):
        raise UsageError(f'{option} {path} holds files already (a run?); give a new folder, or '
                         'delete it first')
    return path


def new_checkpoint_dir(path: Path, option: str = '--out') -> Path:
    """A checkpoint's folder, checked before training: a checkpoint there is not replaced."""
    check_writable(path, option, folder=True)
    if (path / 'checkpoint.json').exists():
        raise UsageError(f'{option} {path} holds a checkpoint already; give a new folder, or '
                         'delete it first')
    return path


def task_named(spec: str) -> Task:
    """The task `spec` names (a built-in name or a YAML path), or a UsageError saying why not."""
    from cospa_core.tasks.registry import get_task
    try:
        return get_task(spec)
    except ValueError as error:
        raise UsageError(str(error)) from None


def simulated_task(spec: str, what: str) -> Task:
    """The task named `spec`, which `what` must be able to simulate in process."""
    from cospa_core.training.generate import require_jax_dynamics
    task = task_named(spec)
    try:
        require_jax_dynamics(task, what)
    except ValueError as error:
        raise UsageError(str(error)) from None
    return task


def cmd_behaviour(args: argparse.Namespace) -> int:
    """Train a behaviour policy in simulation and save it for the policy node."""
    from cospa_core.behaviour.train import (
        check_behaviour_learner,
        save_trained_behaviour,
        train_task_behaviour,
    )
    task = task_named(args.task)
    config = _config(args, task)
    new_checkpoint_dir(args.out)
    if args.source is not None:
        return _reuse_behaviour(args, task, config)
    try:
        check_behaviour_learner(task, args.algorithm)
    except ValueError as error:
        raise UsageError(str(error)) from None
    trained = train_task_behaviour(task, config, args.budget, args.algorithm, args.seed,
                                   args.out / 'training_state', progress=not args.quiet)
    save_trained_behaviour(args.out, task, config, trained)
    print(f'behaviour policy for {task.name} ({trained.summary}): {args.out}/')
    return 0


def _reuse_behaviour(args: argparse.Namespace, task, config) -> int:
    """`cospa behaviour --from DIR`: a behaviour policy of another drift of the same robot,
    saved for `task` and, on a legged robot, played once per z with its recording noise."""
    import numpy as np

    from cospa_core.policy.checkpoint import CheckpointError
    from cospa_core.policy.deployed import load_policy, retarget_behaviour_checkpoint
    from cospa_core.tasks.legged import MujocoTask
    if args.algorithm is not None:
        raise UsageError('--from reuses a trained policy and --algorithm chooses a learner: '
                         'give one or the other')
    from cospa_ros.shipped import resolve
    try:
        retarget_behaviour_checkpoint(resolve(args.source), task, args.out, config)
    except CheckpointError as error:
        raise UsageError(str(error)) from None
    policy = load_policy(args.out, task, noise_seed=args.seed)
    print(f'behaviour policy for {task.name}, trained on {policy.meta["learner"]["task"]}: '
          f'{args.out}/')
    if isinstance(task, MujocoTask):
        from cospa_core.sim.rollout import per_z_figures, play_episodes
        z = np.asarray(task.schedule.support())
        figures = per_z_figures(task, play_episodes(
            task, policy.act_batch, z, n_envs=len(z), seed=args.seed, progress=not args.quiet))
        print(f'one episode per z, with its recording noise: mean return '
              f'{figures["mean_return"]:.0f}; '
              + ', '.join(f'z={value}: {entry["return"]:.0f}'
                          + (' (fell)' if entry['fell'] else '')
                          for value, entry in figures['per_z'].items()))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """Generate deployments in-process (behaviour policy + recording), then train."""
    import jax

    from cospa_core.training.generate import generate_deployments
    task = simulated_task(args.task, '`cospa run`')
    if args.out is not None:
        new_run_dir(args.out)
    overrides = {'random_phase': args.random_phase}
    if args.deployments is not None:
        if args.deployments < 2:
            raise UsageError('--deployments must be at least 2: a part trains, the rest is held '
                             'out to score')
        overrides['n_deployments'] = args.deployments
    config = _config(args, task, **overrides)
    deployments, _, _ = generate_deployments(task, config, jax.random.key(args.seed + 1000),
                                             progress=not args.quiet)
    out = args.out or new_run_dir(
        Path('runs') / f'{task.name}-{time.strftime("%Y%m%d-%H%M%S")}')
    _fit_and_report(task, deployments, config, _methods(args.methods, deployments), args, out,
                    [])
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    """Write every run under RUNS_DIR into one self-contained HTML page."""
    from cospa_core.analysis.html_report import write_report
    check_writable(args.out, '-o', folder=False)
    try:
        out = write_report(args.runs, args.out)
    except ValueError as error:
        raise UsageError(str(error)) from None
    print(f'wrote {out}')
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='cospa', formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG,
        description='COSPA: offline RL for robots whose dynamics drift between deployments. '
                    'Learns a code of each episode\'s hidden parameter from recorded deployments '
                    '(contrastive predictive coding), a predictor of the next episode\'s code, '
                    'and a TD3+BC policy conditioned on it.')
    commands = parser.add_subparsers(dest='command', required=True, metavar='COMMAND')

    demo = commands.add_parser('demo', help='train on the shipped archive and print the table',
                               description='Train COSPA, Blind and Oracle on the shipped '
                                           'archive (bags/goal2d) and print the results table. '
                                           f'Defaults: {DEMO_SEEDS} seeds, {DEMO_TD3BC_STEPS} '
                                           'TD3+BC updates; about 5 minutes on a 2-core CPU.')
    demo.add_argument('--bags', type=Path,
                      help='archive to train on. Default: the shipped bags/goal2d (beside the '
                           'sources, or in share/cospa_ros of a colcon or pip install)')
    demo.add_argument('--task', help=argparse.SUPPRESS)
    demo.set_defaults(func=cmd_demo, skip_bad=False, salvage=False)
    _add_training_options(demo)

    train = commands.add_parser(
        'train', help='train from bag archives',
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description='Train from archives of deployment bags (one bag directory per deployment; '
                    'see docs/bag-format.md). Writes metrics.json, table.md, plots and one '
                    'checkpoint per method (its healthy seeds).\n\n'
                    'A robot\'s archive records no z: COSPA and Blind train on it, and the run '
                    'reports what needs no z (held-out CPC accuracy and predictor error, the '
                    'TD3+BC losses, how well the codes cluster) and flags collapsed seeds. '
                    'Where z is recorded (simulation), every method is also scored on held-out '
                    'deployments in simulation.',
        epilog='examples:\n'
               '  cospa train --bags field_archive/ --out runs/field\n'
               '  cospa train --bags behaviour/ --bags policy_runs/   retrain on the policy\'s '
               'own deployments\n'
               '  cospa train --bags sim_archive/ --methods cospa,blind,oracle --seeds 5')
    train.add_argument('--bags', type=Path, required=True, action='append',
                       help='archive directory; repeat to train on several archives of one task '
                            '(each is split into training and held-out deployments alike, and '
                            'CPC draws its negatives within each, so that telling the '
                            'recording policies apart cannot help it)')
    train.add_argument('--task', help='expected task (name or YAML); default: from the bags')
    train.add_argument('--skip-bad', action='store_true',
                       help='skip deployments that fail validation and list them')
    train.add_argument('--salvage', action='store_true',
                       help='read cut-off bags up to their last complete chunk')
    _add_training_options(train)
    train.set_defaults(func=cmd_train)

    report = commands.add_parser(
        'report', help='one HTML page of every run under a folder',
        description='Gather every run at or under RUNS_DIR (a folder with a metrics.json, as '
                    '`cospa train`, `demo` and `run` write) into one self-contained HTML page: '
                    'per run, the returns beside the paper\'s figures, the training diagnostics '
                    'that need no z, failed seeds, and its plots (learning curves, losses, the '
                    'codes). The page makes no network request.',
        epilog='example: cospa report runs/ -o report.html')
    report.add_argument('runs', type=Path, metavar='RUNS_DIR')
    report.add_argument('-o', '--out', type=Path, default=Path('report.html'),
                        help='the page to write. Default: %(default)s')
    report.set_defaults(func=cmd_report)

    run = commands.add_parser('run', help='generate data in-process and train (benchmarks)',
                              description='Train the behaviour policy, record deployments in '
                                          'memory (no bags) and train the methods on them '
                                          '(--methods; default COSPA, Blind and Oracle).')
    run.add_argument('--task', default='goal2d',
                     help='goal1d, goal2d, wind2d or a task YAML. Default: %(default)s')
    run.add_argument('--deployments', type=positive_int,
                     help='deployments to record, at least 2 (some are held out). Default: the '
                          'budget\'s (fast: 10000 for '
                          'goal1d and wind2d, 1000 for goal2d, as the paper trained on)')
    run.add_argument('--random-phase', action='store_true',
                     help='start each deployment at a random phase of the schedule')
    _add_training_options(run)
    run.set_defaults(func=cmd_run)

    evaluate = commands.add_parser(
        'evaluate', help='score a checkpoint in simulation',
        description='Play a trained method\'s seeds in simulation on held-out deployments: the '
                    'context of each episode is the episodes before it in its deployment '
                    '(open loop), or the policy\'s own episodes (--closed-loop: COSPA and the '
                    'baselines with a context).')
    evaluate.add_argument('checkpoint', type=Path, help='a <run>/checkpoints/<method> directory')
    evaluate.add_argument('--task', help='the task it must have been trained for (a check)')
    evaluate.add_argument('--bags', type=Path, action='append',
                          help='archive whose deployments all serve as held-out contexts. '
                               'Default: the held-out part of the training archives')
    evaluate.add_argument('--z', choices=('recorded', 'schedule'),
                          help="where each episode's z comes from: the archive's record, or the "
                               "task's schedule from phase 0 (as the simulator plays it). "
                               'Default: recorded when the archive has it')
    evaluate.add_argument('--closed-loop', action='store_true',
                          help="also feed COSPA its own episodes, as on a robot")
    evaluate.add_argument('--out', type=Path, help='write the figures as JSON here')
    evaluate.add_argument('--skip-bad', action='store_true',
                          help='skip deployments that fail validation (as `train --skip-bad`)')
    evaluate.add_argument('--salvage', action='store_true',
                          help='read cut-off bags up to their last complete chunk (as `train '
                               '--salvage`)')
    evaluate.add_argument('--seed', type=int, default=0)
    evaluate.add_argument('--quiet', action='store_true')
    evaluate.set_defaults(func=cmd_evaluate)

    behaviour = commands.add_parser(
        'behaviour', help='train a behaviour policy to record datasets with',
        description='Train TD3 (or, for an Ant, SAC) online in simulation, blind to z (the '
                    'policy node\'s behaviour mode plays it with its exploration noise to '
                    'record deployments). A legged '
                    'robot trains with MuJoCo in the loop and saves its state in '
                    'OUT/training_state, so an interrupted run resumes where it stopped. '
                    'Barkour-Weight\'s behaviour is a trotting gait tuned on the task\'s reward '
                    '(cospa_core/behaviour/gait.py), fitted into the policy network in a few '
                    'minutes.')
    behaviour.add_argument('--task', default='goal2d', help='task name or YAML')
    behaviour.add_argument('--out', type=Path, required=True, help='checkpoint directory')
    behaviour.add_argument('--budget', choices=('fast', 'paper', 'tiny'), default='fast',
                           help="'tiny' trains for 20k steps (4k on a legged robot: a smoke "
                                "test); an Ant's 'fast' is SAC's 750k steps from 8 envs (TD3's: "
                                "the reference's 10M with 96). Default: %(default)s")
    behaviour.add_argument('--algorithm', choices=('td3', 'sac'),
                           help='an Ant\'s learner (no other task takes it): SAC (its entropy '
                                'term keeps it exploring; cospa_core/learners/sac.py), or TD3. '
                                'Default: sac')
    behaviour.add_argument('--from', dest='source', type=Path, metavar='DIR',
                           help='reuse this behaviour policy of another drift of the same robot '
                                'instead of training one (blind to z, it records any of them; '
                                'e.g. --task ant_leg --from policies/ant_weight): saved for '
                                '--task, then played once per z')
    behaviour.add_argument('--seed', type=int, default=0)
    behaviour.add_argument('--quiet', action='store_true')
    behaviour.set_defaults(func=cmd_behaviour)

    from cospa_ros import bags_cli
    bags_cli.register(commands)
    from cospa_ros import launcher
    launcher.register(commands)
    bags_cli.register_cache(commands)
    return parser


def _traceback_file() -> str:
    """The exception being handled, its traceback written to a new temporary file: its path."""
    import tempfile
    import traceback
    fd, log = tempfile.mkstemp(prefix='cospa-traceback-', suffix='.log')
    with open(fd, 'w') as stream:
        traceback.print_exc(file=stream)
    return log


def main(argv: list[str] | None = None) -> int:
    from cospa_core.policy.checkpoint import CheckpointError
    from cospa_ros.bag_format.checks import BagError
    from cospa_ros.user_cache import use_compilation_cache
    args = build_parser().parse_args(argv)
    use_compilation_cache()
    try:
        return args.func(args)
    except (UsageError, BagError, CheckpointError) as error:
        print(f'cospa: error: {error}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print('cospa: interrupted', file=sys.stderr)
        return 130
    except Exception as error:  # noqa: BLE001 - a bug: one line here, the traceback in a file
        print(f'cospa {args.command}: internal error {type(error).__name__}: {error}; the '
              f'full traceback is in {_traceback_file()} (please report it)', file=sys.stderr)
        return 1


if __name__ == '__main__':
    # Through the package's module, so that `python -m cospa_ros.cli` has one UsageError
    # class, the one bags_cli raises.
    from cospa_ros import cli as package_cli
    sys.exit(package_cli.main())
