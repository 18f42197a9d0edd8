"""`cospa`: record, check, train and evaluate COSPA from the command line.

Run `cospa <command> --help` for each command's options.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

DEFAULT_ARCHIVE = Path(__file__).resolve().parent.parent / 'bags' / 'goal2d'
# The demo's budget: 2 seeds and 6k TD3+BC updates (the paper: 10k) keep it near 5 minutes.
DEMO_SEEDS, DEMO_TD3BC_STEPS = 2, 6_000

EPILOG = """\
typical use:
  cospa demo                              train on the shipped archive, print the results table
  cospa bags inspect bags/goal2d          what is in an archive
  cospa bags validate my_archive/         check an archive before training (exit 2 on problems)
  cospa train --bags my_archive/ --out runs/mine
  cospa run --task wind2d --seeds 5       generate data in-process and train (benchmarks)
  cospa bags generate --task goal1d --out my_bags/goal1d --deployments 200
"""


class UsageError(Exception):
    """A user error: printed as one clear message, exit code 2, no traceback."""


def _add_training_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('--methods', default='cospa,blind,oracle',
                        help='comma-separated: cospa, blind (no z), oracle (true z), '
                             'noisy_oracle (true z, P(z~=z) = --noisy-p). Default: %(default)s')
    parser.add_argument('--seeds', type=int, help='training seeds per method (default: 5; '
                        'demo: 2). All seeds train in one vmapped program')
    parser.add_argument('--budget', choices=('fast', 'paper', 'tiny'), default='fast',
                        help="training budgets: 'fast' runs in minutes on a CPU, 'paper' uses the "
                             "paper's step counts (hours per seed on a CPU), 'tiny' is a smoke "
                             'test. Default: %(default)s')
    parser.add_argument('--td3bc-steps', type=int, help='override the TD3+BC update count')
    parser.add_argument('--cpc-steps', type=int, help='override the CPC update count')
    parser.add_argument('--noisy-p', type=float, default=0.84,
                        help='P(z~ = z) of the noisy Oracle. Default: %(default)s')
    parser.add_argument('--out', type=Path, help='results folder (default: runs/<task>-<time>)')
    parser.add_argument('--seed', type=int, default=0, help='master random seed')
    parser.add_argument('--quiet', action='store_true', help='no progress bars')


def _config(args: argparse.Namespace, task_name: str, **overrides: object):
    from cospa_core.configs import default_config
    config = default_config(task_name, args.budget, noisy_oracle_p=args.noisy_p, **overrides)
    if args.seeds is not None:
        if args.seeds < 1:
            raise UsageError('--seeds must be at least 1')
        config = dataclasses.replace(config, seeds=args.seeds)
    if args.td3bc_steps:
        steps = max(1, args.td3bc_steps // config.td3bc.updates_per_call)
        config = dataclasses.replace(config, td3bc=dataclasses.replace(
            config.td3bc, train_steps=steps * config.td3bc.updates_per_call))
    if args.cpc_steps:
        steps = max(1, args.cpc_steps // config.cpc.updates_per_call)
        config = dataclasses.replace(config, cpc=dataclasses.replace(
            config.cpc, train_steps=steps * config.cpc.updates_per_call))
    return config


def _methods(text: str) -> tuple[str, ...]:
    from cospa_core.pipeline import METHODS
    methods = tuple(m.strip() for m in text.split(',') if m.strip())
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise UsageError(f'--methods: unknown {bad}; choose from {", ".join(METHODS)}')
    return methods


def _fit_and_report(task, deployments, config, methods, args, out: Path, source: str) -> dict:
    import jax

    from cospa_core.pipeline import fit_and_evaluate
    from cospa_core.report import format_table, write_run
    start = time.perf_counter()
    results = fit_and_evaluate(task, deployments, config, methods, jax.random.key(args.seed),
                               progress=not args.quiet)
    metrics = write_run(out, task, results, config, {'source': source,
                        'train_seconds': time.perf_counter() - start,
                        'deployments': list(deployments.shape)})
    print()
    print(format_table(metrics))
    print(f'\nresults, plots and checkpoints: {out}/')
    return metrics


def cmd_train(args: argparse.Namespace) -> int:
    """Train from a bag archive."""
    from cospa_ros.bag_format import read_archive
    archive = read_archive(args.bags, task=args.task, skip_bad=args.skip_bad,
                           salvage=args.salvage, progress=not args.quiet)
    for problem in archive.skipped:
        print(f'skipped: {problem}', file=sys.stderr)
    task = archive.task
    config = _config(args, task.name)
    out = args.out or Path('runs') / f'{task.name}-{time.strftime("%Y%m%d-%H%M%S")}'
    _fit_and_report(task, archive.deployments, config, _methods(args.methods), args, out,
                    f'bags:{args.bags}')
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """Train on the shipped archive and print the table."""
    if not args.bags.exists():
        raise UsageError(f'{args.bags}: the shipped archive is missing; regenerate it with '
                         '`make bags`')
    args.seeds = args.seeds or DEMO_SEEDS
    args.td3bc_steps = args.td3bc_steps or DEMO_TD3BC_STEPS
    args.out = args.out or Path('runs') / 'demo'
    return cmd_train(args)


def cmd_run(args: argparse.Namespace) -> int:
    """Generate deployments in-process (behaviour policy + recording), then train."""
    import jax

    from cospa_core.pipeline import generate_deployments
    from cospa_core.tasks import get_task
    task = get_task(args.task)
    overrides = {'random_phase': args.random_phase}
    if args.deployments:
        overrides['n_deployments'] = args.deployments
    config = _config(args, task.name, **overrides)
    deployments, _, _ = generate_deployments(task, config, jax.random.key(args.seed + 1000),
                                             progress=not args.quiet)
    out = args.out or Path('runs') / f'{task.name}-{time.strftime("%Y%m%d-%H%M%S")}'
    _fit_and_report(task, deployments, config, _methods(args.methods), args, out, 'generated')
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    """Train a behaviour policy in simulation and record deployments as bags."""
    import shutil

    import jax

    from cospa_core.configs import default_config
    from cospa_core.pipeline import generate_deployments
    from cospa_core.tasks import get_task
    from cospa_ros.bag_format import write_deployments
    task = get_task(args.task)
    if args.out.exists():
        if not args.force:
            raise UsageError(f'{args.out} exists; pass --force to replace it')
        shutil.rmtree(args.out)
    config = default_config(task.name, n_deployments=args.deployments,
                            random_phase=args.random_phase)
    deployments, _, _ = generate_deployments(task, config, jax.random.key(args.seed),
                                             progress=not args.quiet)
    paths = write_deployments(deployments, task, args.out, progress=not args.quiet)
    print(f'wrote {len(paths)} deployment bags to {args.out}/')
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
    demo.add_argument('--bags', type=Path, default=DEFAULT_ARCHIVE,
                      help='archive to train on. Default: the shipped bags/goal2d')
    demo.add_argument('--task', help=argparse.SUPPRESS)
    demo.set_defaults(func=cmd_demo, skip_bad=False, salvage=False)
    _add_training_options(demo)

    train = commands.add_parser('train', help='train from a bag archive',
                                description='Train from an archive of deployment bags (one bag '
                                            'directory per deployment; see docs/bag-format.md). '
                                            'Writes metrics.json, plots and checkpoints.')
    train.add_argument('--bags', type=Path, required=True, help='archive directory')
    train.add_argument('--task', help='expected task (name or YAML); default: from the bags')
    train.add_argument('--skip-bad', action='store_true',
                       help='skip deployments that fail validation and list them')
    train.add_argument('--salvage', action='store_true',
                       help='read cut-off bags up to their last complete chunk')
    _add_training_options(train)
    train.set_defaults(func=cmd_train)

    run = commands.add_parser('run', help='generate data in-process and train (benchmarks)',
                              description='Train the behaviour policy, record deployments in '
                                          'memory (no bags) and train every method on them.')
    run.add_argument('--task', default='goal2d',
                     help='goal1d, goal2d, wind2d or a task YAML. Default: %(default)s')
    run.add_argument('--deployments', type=int,
                     help='deployments to record. Default: the budget\'s (fast: 10000 for '
                          'goal1d and wind2d, 1000 for goal2d, as the paper trained on)')
    run.add_argument('--random-phase', action='store_true',
                     help='start each deployment at a random phase of the schedule')
    _add_training_options(run)
    run.set_defaults(func=cmd_run)

    bags = commands.add_parser('bags', help='generate, validate and inspect bag archives')
    bag_commands = bags.add_subparsers(dest='bags_command', required=True, metavar='ACTION')
    generate = bag_commands.add_parser(
        'generate', help='simulate deployments and write them as bags',
        description='Train the behaviour policy (blind to z) in simulation, record deployments '
                    'with exploration noise and write one bag per deployment.')
    generate.add_argument('--task', default='goal2d', help='task name or YAML')
    generate.add_argument('--out', type=Path, required=True, help='archive directory to write')
    generate.add_argument('--deployments', type=int, default=200, help='default: %(default)s')
    generate.add_argument('--random-phase', action='store_true')
    generate.add_argument('--force', action='store_true', help='replace an existing --out')
    generate.add_argument('--seed', type=int, default=0)
    generate.add_argument('--quiet', action='store_true')
    generate.set_defaults(func=cmd_generate)
    from cospa_ros import bags_cli
    bags_cli.register(bag_commands)
    bags_cli.register_cache(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    from cospa_core.checkpoint import CheckpointError
    from cospa_ros.bag_checks import BagError
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (UsageError, BagError, CheckpointError) as error:
        print(f'cospa: error: {error}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print('cospa: interrupted', file=sys.stderr)
        return 130
    except Exception as error:  # noqa: BLE001 - a bug: one line here, the traceback in a file
        import tempfile
        import traceback
        fd, log = tempfile.mkstemp(prefix='cospa-traceback-', suffix='.log')
        with open(fd, 'w') as stream:
            traceback.print_exc(file=stream)
        print(f'cospa {args.command}: internal error {type(error).__name__}: {error}; the '
              f'full traceback is in {log} (please report it)', file=sys.stderr)
        return 1


if __name__ == '__main__':
    sys.exit(main())
