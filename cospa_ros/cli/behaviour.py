"""`cospa behaviour`: train a behaviour policy in simulation, blind to z, for the policy node to
record datasets with; or, with --from, reuse one of another drift of the same robot.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from cospa_ros.cli.train import config_from_args
from cospa_ros.cli.usage import UsageError, new_checkpoint_dir, task_named


def cmd_behaviour(args: argparse.Namespace) -> int:
    """Train a behaviour policy in simulation and save it for the policy node."""
    from cospa_core.behaviour.train import (
        check_behaviour_learner,
        save_trained_behaviour,
        train_task_behaviour,
    )
    task = task_named(args.task)
    config = config_from_args(args, task)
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


def register(commands: argparse._SubParsersAction) -> None:
    """Add `behaviour` to the top-level commands."""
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
