"""`cospa bags generate|validate|inspect|task`: make, check and summarise bag archives, and
print a task's JSON as a bag names it; `cospa cache clear`: empty the cache of decoded archives.

`register` adds the `bags` group to the top-level commands (cospa_ros/cli/parser.py), and
`register_cache` the `cache` group; each command sets `func(args) -> exit code`. What the user
can fix is raised, as a UsageError or the reader's BagError, and cospa_ros.cli.usage.run prints
it once, as `cospa: error: ...`, with exit 2 and no traceback. `inspect` prints its summary,
and exits 2 when the summary lists problems.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cospa_core.tasks.interface import Task
from cospa_core.tasks.registry import task_to_dict
from cospa_ros import user_cache
from cospa_ros.bag_format import (
    BagError,
    check_archive,
    format_inspection,
    inspect_archive,
    write_deployments,
    write_robot_deployments,
)
from cospa_ros.bag_format import cache as bag_cache
from cospa_ros.cli.usage import (
    UsageError,
    check_writable,
    new_checkpoint_dir,
    noise_levels,
    positive_int,
    run,
    task_named,
)
from cospa_ros.shipped import behaviour_policy, resolve

LEGGED_ENVS = 40  # simulations stepped together when recording a legged task in process

EPILOG = 'The bag format, its checks and salvage are described in docs/bag-format.md.'


def register(commands: argparse._SubParsersAction) -> None:
    """Add the `bags` group (`generate`, `validate`, `inspect`, `task`) to the top-level
    commands."""
    bags = commands.add_parser('bags', help="generate, validate and inspect bag archives; print "
                               "a task's JSON")
    actions = bags.add_subparsers(dest='bags_command', required=True, metavar='ACTION')
    generate = actions.add_parser(
        'generate', help='simulate deployments and write them as bags',
        description='Record deployments in simulation with a behaviour policy (blind to z) and '
                    'its exploration noise, and write one bag per deployment. The point-mass '
                    'tasks train their behaviour policy first; the legged tasks (MuJoCo, '
                    'stepped in native code) record with the behaviour policy shipped for '
                    'their task (policies/), or with one trained by `cospa behaviour` (`cospa '
                    'behaviour --task my_ant.yaml --out my_policies/my_ant`, then `cospa bags '
                    'generate --task my_ant.yaml --behaviour my_policies/my_ant --out '
                    'my_ant_bags`).')
    generate.add_argument('--task', default='goal2d', help='task name or YAML')
    generate.add_argument('--out', type=Path, required=True, help='archive directory to write')
    generate.add_argument('--deployments', type=positive_int, default=200,
                          help='default: %(default)s')
    generate.add_argument('--random-phase', action='store_true')
    generate.add_argument('--force', action='store_true', help='replace an existing --out')
    generate.add_argument('--without-z', action='store_true',
                          help='record no z, as a robot would')
    generate.add_argument('--behaviour', type=Path, metavar='DIR',
                          help='record with this behaviour policy. Omitted, the point-mass '
                               'tasks train one and the legged tasks record with the one shipped '
                               'for them: policies/ant_weight (SAC, 2489 averaged over z), '
                               'policies/ant_leg and policies/ant_wear (the same actor), '
                               'policies/barkour_weight (the trotting gait as a network) and '
                               'policies/barkour_wear (the same gait)')
    generate.add_argument('--behaviour-out', type=Path,
                          help='also save the trained behaviour policy here (point-mass tasks)')
    generate.add_argument('--noise-levels', type=noise_levels, metavar='STD[,STD...]',
                          help="point-mass tasks: each episode's exploration noise std "
                               '(normalised action units) drawn from these, e.g. 0.1,0.5,1.0, '
                               'so that CPC sees more than one way of acting under each z and '
                               "its code follows the drift, not the policy (docs/results.md, "
                               '"The first deployment"). Default: 0.1,0.5,1.0, or with '
                               "--behaviour the checkpoint's own, as the policy node plays it; "
                               "0.1 plays every episode at the behaviour's own noise, as "
                               'archives before this default were recorded')
    generate.add_argument('--seed', type=int, default=0)
    generate.add_argument('--quiet', action='store_true')
    generate.set_defaults(func=run_generate)

    validate = actions.add_parser(
        'validate', help='check every bag of an archive against the cospa bag format',
        description='Decode every deployment bag of DIR with the same checks as training '
        '(topics, types, metadata, joint names, episode boundaries, NaN/inf, stamps, '
        'command lengths, one task per archive) and list each problem with its bag, topic, '
        'time and fix. Exit status 0: clean; 2: problems.', epilog=EPILOG)
    validate.add_argument('dir', type=Path, metavar='DIR',
                          help='an archive (a directory of deployment bags) or one bag')
    validate.add_argument('--task', metavar='T',
                          help='the task the archive must match: a built-in name (goal1d, '
                          'goal2d, wind2d, ant_weight, ant_leg, ant_wear, barkour_weight, '
                          'barkour_wear) or a task YAML; '
                          'default: the task recorded in the bags')
    validate.add_argument('--salvage', action='store_true',
                          help='read cut-off bags (no metadata.yaml, or an mcap cut mid-write) '
                          'up to their last complete chunk, keeping complete episodes; each '
                          'salvaged bag is listed with the time it is read to and the episode '
                          'and messages it loses')
    validate.set_defaults(func=run_validate)

    inspect = actions.add_parser(
        'inspect', help='summarise an archive: deployments, episodes, topics, rates, task, z',
        description='Print deployments, episodes, topics with counts and rates, durations, '
        'the task and, for simulated archives, the recorded z of each episode.', epilog=EPILOG)
    inspect.add_argument('dir', type=Path, metavar='DIR', help='an archive or one bag')
    inspect.add_argument('--salvage', action='store_true', help='as for validate')
    inspect.add_argument('--json', action='store_true', help='print the summary as JSON')
    inspect.set_defaults(func=run_inspect)

    task = actions.add_parser(
        'task', help="print a task's JSON, as a bag's cospa.task metadata holds it",
        description='Print the task as the JSON that a bag names it by (its cospa.task custom '
        'metadata), for recording with `ros2 bag record --custom-data cospa.task=...` '
        '(docs/bag-format.md). The task is a built-in one, a YAML variant of one (its own '
        'schedule, horizon, episodes; config/custom_task.yaml) or a robot of your own in YAML '
        '(its joints, observation, reward; config/quadruped.yaml).',
        epilog=EPILOG)
    task.add_argument('task', metavar='TASK', help='a built-in name (goal1d, goal2d, wind2d, '
                      'ant_weight, ant_leg, ant_wear, barkour_weight, barkour_wear) or a '
                      'task YAML')
    task.add_argument('--joint-names', action='store_true',
                      help='print the joint names instead, as the JSON list of the bag\'s '
                      'cospa.joint_names metadata (the order of JointState and /commands)')
    task.set_defaults(func=run_task)


def register_cache(commands: argparse._SubParsersAction) -> None:
    """Add the `cache` group (`cospa cache clear`) to the top-level commands."""
    cache = commands.add_parser(
        'cache', help='the caches of decoded archives and compiled programs',
        description='read_archive keeps each decoded archive under $XDG_CACHE_HOME/cospa_ros '
        f'(now {user_cache.cache_dir()}), at most $COSPA_CACHE_MAX_BYTES (default '
        f'{bag_cache.DEFAULT_MAX_BYTES // 2**30} GiB), least recently used first out. '
        'Compiled training programs are kept in its xla/ folder (or in '
        f'${user_cache.COMPILATION_CACHE_ENV}), so a rerun skips compiling.',
        epilog=EPILOG)
    actions = cache.add_subparsers(dest='cache_command', required=True, metavar='ACTION')
    actions.add_parser('clear', help='remove every cached decode and compiled program'
                       ).set_defaults(
        func=run_cache_clear)


def _is_archive(path: Path) -> bool:
    """Every entry a deployment's bag folder, as `bags generate` and the logger write them
    (hidden files, as the archive reader does, aside)."""
    return all(entry.is_dir() and entry.name.startswith('deployment_')
               for entry in path.iterdir() if not entry.name.startswith('.'))


def run_generate(args: argparse.Namespace) -> int:
    """Record deployments in simulation as bags, with a given or a newly trained behaviour."""
    import shutil

    task = task_named(args.task)
    check_writable(args.out, '--out', folder=True)
    if args.out.exists() and args.force and not _is_archive(args.out):
        raise UsageError(f'--out {args.out} is not a bag archive (it holds other files than '
                         'deployment bags): --force replaces an archive only; give a new '
                         'folder')
    legged = getattr(task, 'robot', None) in ('ant', 'barkour')
    if legged and args.behaviour is None:
        args.behaviour = behaviour_policy(task.name)
        if args.behaviour is None:
            from cospa_core.tasks.registry import TASKS
            same_robot = [str(path) for name, other in TASKS.items()
                          if getattr(other, 'robot', None) == task.robot
                          and (path := behaviour_policy(name)) is not None]
            reuse = (f' (or reuse the shipped policy of its robot, blind to z: `cospa '
                     f'behaviour --task {args.task} --from {same_robot[0]} --out DIR`)'
                     if same_robot else '')
            raise UsageError(f'{task.name} records with a trained behaviour policy: train '
                             f'one with `cospa behaviour --task {args.task} --out DIR`'
                             f'{reuse}, then pass --behaviour DIR')
        print(f'recording with the shipped behaviour policy {args.behaviour}', flush=True)
    if legged and args.noise_levels:
        raise UsageError('--noise-levels draws each episode\'s noise for the point-mass tasks; '
                         f'{task.name} records with its behaviour policy\'s own noise')
    if args.behaviour is not None and args.behaviour_out is not None:
        raise UsageError('--behaviour-out saves a behaviour policy trained here; with '
                         '--behaviour none is trained')
    if args.behaviour_out is not None:
        new_checkpoint_dir(args.behaviour_out, '--behaviour-out')
    behaviour = None if args.behaviour is None else _behaviour_policy(args.behaviour, task,
                                                                       args.seed)
    if not legged:
        from cospa_core.training.generate import require_jax_dynamics
        try:
            require_jax_dynamics(task, '`cospa bags generate`')
        except ValueError as error:
            raise UsageError(str(error)) from None
    if args.out.exists():  # only once every input is checked: a refusal loses no archive
        if not args.force:
            raise UsageError(f'{args.out} exists; pass --force to replace it')
        shutil.rmtree(args.out)
    paths = (_generate_legged(task, behaviour, args) if legged
             else _generate_point_mass(task, behaviour, args))
    print(f'wrote {len(paths)} deployment bags to {args.out}/')
    return 0


def _behaviour_policy(path: Path, task: Task, seed: int):
    """The behaviour policy at `path`, checked against the task; its noise seeded by `seed`."""
    from cospa_core.policy.deployed import load_policy
    policy = load_policy(resolve(path), task, noise_seed=seed)
    if policy.method != 'behaviour':
        raise UsageError(f'{path} holds a {policy.method} policy; record with a behaviour '
                         'policy (`cospa behaviour`)')
    return policy


def recording_noise_levels(task: Task, policy, given: tuple[float, ...] | None
                           ) -> tuple[float, ...]:
    """The noise stds a point-mass archive is recorded at: --noise-levels where given, else a
    behaviour checkpoint's own, as the policy node's behaviour mode plays it (its levels, or its
    one `expl_noise` if it was saved before levels existed), else the task's default."""
    if given is not None:
        return given
    if policy is not None:
        return tuple(policy.noise_levels) or (policy.noise_std,)
    from cospa_core.training.configs import default_config
    return default_config(task).behaviour_noise_levels


def _generate_point_mass(task, policy, args: argparse.Namespace) -> list[Path]:
    import jax
    import numpy as np

    from cospa_core.policy.deployed import save_behaviour_checkpoint
    from cospa_core.training.configs import default_config
    from cospa_core.training.generate import generate_deployments, record_deployments
    config = default_config(task, n_deployments=args.deployments,
                            random_phase=args.random_phase,
                            behaviour_noise_levels=recording_noise_levels(task, policy,
                                                                          args.noise_levels))
    key = jax.random.key(args.seed)
    if policy is None:
        deployments, behaviour, _ = generate_deployments(task, config, key,
                                                         progress=not args.quiet)
    else:
        behaviour = policy.arrays['actor']
        _, z_key, record_key = jax.random.split(key, 3)
        deployments = record_deployments(task, config, behaviour, z_key, record_key)
    if args.without_z:
        deployments = deployments._replace(hidden=np.full_like(deployments.hidden, np.nan))
    paths = write_deployments(deployments, task, args.out, progress=not args.quiet)
    if args.behaviour_out:
        save_behaviour_checkpoint(args.behaviour_out, task, config, behaviour)
        print(f'behaviour policy: {args.behaviour_out}/')
    return paths


def _generate_legged(task, policy, args: argparse.Namespace) -> list[Path]:
    """Deployments played by MuJoCo in process, a few at a time, each written once played."""
    import jax
    import numpy as np

    from cospa_core.sim.rollout import play_waves
    from cospa_core.tasks.schedules import sample_hidden_parameters
    m = task.episodes_per_deployment
    hidden = np.asarray(sample_hidden_parameters(jax.random.key(args.seed), task.schedule,
                                                 args.deployments, m, args.random_phase))
    per_wave = max(1, LEGGED_ENVS // m)
    paths: list[Path] = []
    for wave in play_waves(task, policy.act_batch, hidden.ravel(), n_envs=per_wave * m,
                           seed=args.seed, progress=not args.quiet):
        if args.without_z:
            wave = wave._replace(hidden=np.full_like(wave.hidden, np.nan))
        paths += write_robot_deployments(wave, task, args.out, first_id=len(paths),
                                         progress=False)
    return paths


def run_validate(args: argparse.Namespace) -> int:
    problems, salvaged = check_archive(args.dir, task_named(args.task) if args.task else None,
                                       salvage=args.salvage)
    if problems:
        raise BagError(problems)
    for bag, note in salvaged.items():
        print(f'salvaged: {bag}: {note}', file=sys.stderr)
    print(f'{args.dir}: OK' + (f' ({len(salvaged)} bag(s) salvaged: only what they kept is '
                              'read)' if salvaged else ''))
    return 0


def run_inspect(args: argparse.Namespace) -> int:
    info = inspect_archive(args.dir, salvage=args.salvage)
    print(json.dumps(info, indent=2) if args.json else format_inspection(info))
    return 2 if info['problems'] else 0


def run_task(args: argparse.Namespace) -> int:
    task = task_named(args.task)
    print(json.dumps(list(task.joint_names)) if args.joint_names
          else json.dumps(task_to_dict(task), sort_keys=True))
    return 0


def run_cache_clear(args: argparse.Namespace) -> int:
    removed, freed = bag_cache.clear()
    print(f'{user_cache.cache_dir()}: removed {removed} cached archive(s) and the compiled '
          f'programs in {user_cache.compilation_cache_dir()}, {freed / 1e6:.1f} MB')
    return 0


def main(argv: list[str] | None = None) -> int:
    """`python -m cospa_ros.cli.bags ACTION ...`: the same as `cospa bags ACTION ...`."""
    parser = argparse.ArgumentParser(prog='cospa')
    register(parser.add_subparsers(dest='command', required=True))
    return run(parser.parse_args(['bags', *(sys.argv[1:] if argv is None else argv)]))


if __name__ == '__main__':
    sys.exit(main())
