"""`cospa evaluate`: score a trained method's checkpoint in simulation, on the held-out part of
its training archives or on the deployments of another archive, open loop and, with
--closed-loop, fed its own episodes as on a robot.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from cospa_core.tasks.interface import Task
from cospa_ros.cli.train import read_archives
from cospa_ros.cli.usage import UsageError, check_writable, task_named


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
    if args.bags:  # another archive: all of it provides contexts
        parts = _archives_of_task(args.bags, args, task)
        held = join(parts)
    else:  # the training archives' held-out deployments, as in training
        archives = meta.get('archives') or []
        if not archives:
            raise UsageError(f'{args.checkpoint} records no training archive; pass --bags')
        parts = _archives_of_task([Path(a) for a in archives], args, task)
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


def _archives_of_task(paths: list[Path], args: argparse.Namespace, task: Task) -> list:
    """The archives' deployments, read as recorded and then held to the checkpoint's task, so
    that a mismatch is one error naming both rather than one per bag."""
    from cospa_ros.bag_format.bag import task_difference
    args.task = None
    recorded, parts, _ = read_archives(paths, args)  # what it left out, it printed
    if recorded != task:  # the same name can be another horizon or schedule: say which
        detail = f' ({task_difference(task, recorded)})' if recorded.name == task.name else ''
        raise UsageError(
            f'{args.checkpoint} was trained for task {task.name!r}, and '
            f'{", ".join(map(str, paths))} holds deployments of task {recorded.name!r}{detail}: '
            f'evaluate it on an archive recorded for that task, or evaluate a checkpoint '
            'trained on this archive')
    return parts


def register(commands: argparse._SubParsersAction) -> None:
    """Add `evaluate` to the top-level commands."""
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
