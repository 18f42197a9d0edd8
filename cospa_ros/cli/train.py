"""`cospa demo`, `cospa train` and `cospa run`: train the methods on recorded or generated
deployments and write the run (metrics.json, table.md, plots, one checkpoint per method and
report.html).

The methods train in two processes on two cores (cospa_core/training/parallel.py, which the
paper's benchmarks share). `config_from_args` and `read_archives` serve `cospa evaluate` and
`cospa behaviour` too.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

from cospa_ros.cli.usage import (
    UsageError,
    new_run_dir,
    positive_int,
    probability,
    simulated_task,
    task_named,
    traceback_file,
)
from cospa_ros.shipped import ARCHIVE, candidates, shipped

# The demo's budget: 2 seeds and 6k TD3+BC updates (the paper: 10k) keep it near 5 minutes.
DEMO_SEEDS, DEMO_TD3BC_STEPS = 2, 6_000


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
    parser.add_argument('--policy-learner', choices=('td3bc', 'iql', 'rebrac'),  # config's
                        help="the offline policy learner of every method: 'td3bc' (TD3+BC, the "
                             "paper's), 'iql' (implicit Q-learning, which never asks its "
                             "critic about actions outside the data) or 'rebrac' (TD3+BC with "
                             "the BC penalty on the critic's target too). Default: td3bc")
    parser.add_argument('--td3bc-steps', '--policy-steps', dest='policy_steps', type=positive_int,
                        help="override the policy learner's update count (rounded up to whole "
                             'calls)')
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


def config_from_args(args: argparse.Namespace, task, **overrides: object):
    from cospa_core.training.configs import default_config
    config = default_config(task, getattr(args, 'budget', 'fast'),
                            noisy_oracle_p=getattr(args, 'noisy_p', 0.84), **overrides)
    if getattr(args, 'seeds', None) is not None:
        config = dataclasses.replace(config, seeds=args.seeds)
    if getattr(args, 'policy_learner', None) is not None:
        config = dataclasses.replace(config, policy_learner=args.policy_learner)
    if getattr(args, 'policy_steps', None) is not None:
        steps = -(-args.policy_steps // config.policy.updates_per_call)
        config = dataclasses.replace(config, **{config.policy_learner: dataclasses.replace(
            config.policy, train_steps=steps * config.policy.updates_per_call)})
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


def _fit_and_report(task, deployments, config, methods, args, out: Path,
                    archives: list[str], left_out: dict | None = None,
                    replace: bool = False) -> dict:
    """Train, then write the run to `out` (with `replace`, the run there is deleted first,
    once training has succeeded: an interrupted demo keeps the last one). `left_out`: what
    read_archives left out of the archives, which the run records."""
    from cospa_core.analysis.html_report import write_report
    from cospa_core.analysis.report import format_table, write_run
    from cospa_core.training.parallel import fit_in_parallel
    start = time.perf_counter()
    results = fit_in_parallel(task, deployments, config, methods, args.seed, not args.quiet,
                              getattr(args, 'workers', 1))
    if replace:
        import shutil
        shutil.rmtree(out)
    parts = deployments if isinstance(deployments, list) else [deployments]
    shape = [sum(p.shape[0] for p in parts), *parts[0].shape[1:]]  # no copy of the data
    metrics = write_run(out, task, results, config, {
        'archives': archives, 'train_seconds': time.perf_counter() - start,
        'deployments': list(shape), **(left_out or {})})
    write_report(out, out / 'report.html')
    print()
    print(format_table(metrics))
    print(f'\nresults, plots and checkpoints: {out}/ (open {out}/report.html)')
    return metrics


def read_archives(paths: list[Path], args: argparse.Namespace,
                   train_fraction: float | None = None):
    """(task, [Deployments] one per archive, what was left out) of archives that must hold the
    same task; with `train_fraction`, each must have enough deployments to split (a BagError
    naming it). What was left out: the bags skipped (--skip-bad) and salvaged (--salvage),
    each with why, for the run to record."""
    from cospa_ros.bag_format import read_archive
    resolved = [p.resolve() for p in paths]
    for i, a in enumerate(resolved):
        for b in resolved[:i]:
            if a == b or a in b.parents or b in a.parents:
                raise UsageError(f'--bags {paths[i]} overlaps --bags {paths[resolved.index(b)]}: '
                                 'each bag must be in one archive, or its deployments would '
                                 'train in one and be held out in the other')
    task, parts, left_out = None, [], {'bags_skipped': [], 'bags_salvaged': {}}
    for path in paths:
        archive = read_archive(path, task=args.task, skip_bad=args.skip_bad,
                               salvage=args.salvage, progress=not args.quiet,
                               train_fraction=train_fraction)
        for problem in archive.skipped:
            print(f'skipped: {problem}', file=sys.stderr)
            left_out['bags_skipped'].append(str(problem))
        for bag, note in archive.salvaged.items():
            print(f'salvaged: {bag}: {note}', file=sys.stderr)
            left_out['bags_salvaged'][str(bag)] = note
        if task is not None and archive.task != task:
            raise UsageError(f'{path}: its task {archive.task.name!r} differs from that of '
                             f'{paths[0]} ({task.name!r}); train archives of one task together')
        task = archive.task
        parts.append(archive.deployments)
    return task, parts, left_out


def cmd_train(args: argparse.Namespace) -> int:
    """Train from one or more bag archives."""
    from cospa_core.config import PipelineConfig
    # The demo's own runs/demo: a previous demo's run there is replaced, once all is checked.
    replace = getattr(args, 'replace_out', False) and (args.out / 'metrics.json').is_file()
    if args.out is not None and not replace:
        new_run_dir(args.out)
    if isinstance(args.task, str):
        args.task = task_named(args.task)
    task, parts, left_out = read_archives(args.bags, args, PipelineConfig.train_fraction)
    config = config_from_args(args, task)
    methods = _methods(args.methods, parts)
    out = args.out or new_run_dir(
        Path('runs') / f'{task.name}-{time.strftime("%Y%m%d-%H%M%S")}')
    try:
        _fit_and_report(task, parts if len(parts) > 1 else parts[0], config, methods, args, out,
                        [str(p.resolve()) for p in args.bags], left_out, replace=replace)
    except ValueError as error:  # data that cannot be trained as asked (episodes too short
        # for a baseline's inference window, too few to evaluate after N_c), or a bug: the
        # traceback goes to a file, as for an internal error
        raise UsageError(f'{error} (traceback: {traceback_file()})') from None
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
    args.policy_steps = args.policy_steps or DEMO_TD3BC_STEPS
    if args.out is None:  # the demo's own folder: each demo replaces the last one's run
        args.out, args.replace_out = Path('runs') / 'demo', True
    return cmd_train(args)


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
    config = config_from_args(args, task, **overrides)
    deployments, _, _ = generate_deployments(task, config, jax.random.key(args.seed + 1000),
                                             progress=not args.quiet)
    out = args.out or new_run_dir(
        Path('runs') / f'{task.name}-{time.strftime("%Y%m%d-%H%M%S")}')
    _fit_and_report(task, deployments, config, _methods(args.methods, deployments), args, out,
                    [])
    return 0


def register_demo(commands: argparse._SubParsersAction) -> None:
    """Add `demo` to the top-level commands."""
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


def register_train(commands: argparse._SubParsersAction) -> None:
    """Add `train` to the top-level commands."""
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


def register_run(commands: argparse._SubParsersAction) -> None:
    """Add `run` to the top-level commands."""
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
