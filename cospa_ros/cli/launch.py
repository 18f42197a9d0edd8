"""`cospa launch record|deploy|field`: a bring-up without ROS launch, the pip equivalent of
`ros2 launch cospa_ros <bringup>.launch.py` (cospa_ros/launcher.py starts the nodes).

`cospa launch record --checkpoint runs/behaviour --output-dir bags/recorded`
`cospa launch deploy --checkpoint runs/mine/checkpoints/cospa --output-dir bags/deployed`
`cospa launch field --task ant_weight --output-dir bags/field [--checkpoint DIR]`

The parameters come from config/<bringup>.yaml (or --config), checked before any node starts,
with `-p` overrides for --checkpoint, --output-dir, --deployments (the simulator's), --task
(field: the episode node's and the policy node's, with the task's control rate) and each
--param, which come last and so win.
"""
from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path

from cospa_ros import launcher  # its functions looked up there when called: a test stubs run
from cospa_ros.cli.usage import positive_int

EXAMPLES = {
    'record': 'cospa launch record --checkpoint runs/behaviour --output-dir bags/recorded '
              '--param sim_node:seed:=3',
    'deploy': 'cospa launch deploy --checkpoint runs/mine/checkpoints/cospa --output-dir '
              'bags/deployed',
    'field': 'cospa launch field --task ant_weight --output-dir bags/field\n'
             '  cospa launch field --task ant_weight --output-dir bags/field --checkpoint '
             'runs/mine/checkpoints/cospa\n'
             '  cospa launch field --task goal2d --output-dir bags/field --param '
             'episode_node:mode:=service'}


def _parse_params(items: list[str], names: list[str]) -> dict[str, list[str]]:
    params: dict[str, list[str]] = {}
    for item in items:
        node, _, assignment = item.partition(':')
        if node not in names or ':=' not in assignment:
            raise ValueError(f'--param {item!r}: expected NODE:NAME:=VALUE with NODE one of '
                             f'{", ".join(names)}')
        params.setdefault(node, []).append(assignment)
    return params


def _field_params(args: argparse.Namespace, params: dict[str, list[str]]) -> dict[str, list[str]]:
    """The field bring-up's overrides (the task, the archive, the checkpoint at the task's
    control rate) before the --param ones, which win."""
    try:
        overrides = launcher.field_parameters(args.task, args.output_dir, args.checkpoint)
    except ValueError as error:
        raise ValueError(f'--task: {error}') from None
    return {name: [*(f'{key}:={value}' for key, value in overrides.get(name, {}).items()),
                   *params.get(name, [])] for name in {*overrides, *params}}


def check_config(path: Path) -> None:
    """ValueError, naming the file, unless it is a YAML of each node's `ros__parameters`, as
    rclpy reads it (it would fail in every node at once, with a traceback each)."""
    import yaml

    from cospa_core.tasks.registry import yaml_error_line
    if not path.is_file():
        raise ValueError(f'--config {path}: ' + ('a folder, not a parameters file'
                                                 if path.is_dir() else 'no such file'))
    try:
        nodes = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ValueError(f'--config {path}: not YAML ({yaml_error_line(error)})') from None

    def parameters(entry: object) -> bool:  # {ros__parameters: ...}, or under namespaces
        return isinstance(entry, dict) and bool(entry) and (
            isinstance(entry.get('ros__parameters'), dict)
            or all(parameters(v) for v in entry.values()))

    if not parameters(nodes):
        raise ValueError(f'--config {path}: a parameters file maps each node name to '
                         '{ros__parameters: {name: value}} (see config/record.yaml)')


def cmd_launch(args: argparse.Namespace) -> int:
    """Start a bring-up and wait for it to finish."""
    field = args.bringup == 'field'
    policy = bool(args.checkpoint) or not field
    try:
        names = [name for name, _, _ in launcher.nodes(args.bringup, policy)]
        if field and not policy and any(p.startswith('policy_node:') for p in args.param):
            raise ValueError('--param policy_node:...: the field bring-up starts the policy '
                             'node only with --checkpoint')
        params = _parse_params(args.param, names)
        config = args.config or launcher.config_file(args.bringup)
        check_config(config)
        if field:
            params = _field_params(args, params)
    except (ValueError, FileNotFoundError) as error:
        print(f'cospa launch: error: {error}', file=sys.stderr)
        return 2
    if field:
        print(f'cospa launch field: parameters from {config}', flush=True)
        return launcher.run(launcher.node_commands('field', params, config, policy))
    if args.checkpoint:
        params.setdefault('policy_node', []).append(f'checkpoint:={args.checkpoint}')
    if args.output_dir:
        params.setdefault('logger_node', []).append(f'output_dir:={args.output_dir}')
    if args.deployments is not None:
        params.setdefault('sim_node', []).append(f'deployments:={args.deployments}')
    print(f'cospa launch {args.bringup}: parameters from {config}', flush=True)
    return launcher.run(launcher.node_commands(args.bringup, params, config))


DESCRIPTIONS = {
    'record': 'The lockstep simulator, the policy node in behaviour mode and the logger, with '
              'config/record.yaml: the behaviour policy records a dataset, with no z in the '
              'events, as on a robot. It ends when the simulator has run its last deployment.',
    'deploy': 'The lockstep simulator, the policy node in cospa mode and the logger, with '
              'config/deploy.yaml: a trained COSPA policy drives from its own context while '
              'the logger records its deployments, the archive of the next round of training. '
              'It ends when the simulator has run its last deployment.',
    'field': 'A real robot whose driver publishes /joint_states (and /odom, /reward) and takes '
             '/commands, with config/field.yaml: the episode node publishes the episode '
             'events the robot does not (one deployment, its id the next free one of the '
             'archive; episodes cut at every H commands, or by ~/start_episode and '
             '~/end_episode with --param episode_node:mode:=service, or by a std_msgs/Bool '
             'reset signal with mode:=reset_topic), and the logger records it. With '
             '--checkpoint the policy node drives at the task\'s control rate. It ends when '
             'the deployment has ended: after M episodes, on `ros2 service call '
             '/episode_node/end_deployment std_srvs/srv/Trigger`, or on Ctrl-C, which ends '
             'the open episode and the deployment before the logger closes the bag.'}


def register(commands: argparse._SubParsersAction) -> None:
    """Add `launch` to the `cospa` command's subparsers, with a subcommand per bring-up."""
    parser = commands.add_parser(
        'launch', help='start a bring-up: the simulator (or, on a robot, the episode node), '
                       'the policy node and the logger',
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=textwrap.fill(
            'Start a bring-up without ROS launch (the pip equivalent of `ros2 launch cospa_ros '
            '<bringup>.launch.py`): ' + '; '.join(f'{k}: {v}' for k, v in launcher.BRINGUPS.items())
            + '. Each node reads config/<bringup>.yaml; it ends when the simulator has run its '
            'last deployment, or the episode node\'s deployment has ended. `cospa launch '
            'BRINGUP --help` says more.', 79),
        epilog='examples:\n  ' + '\n  '.join(EXAMPLES.values()))
    bringups = parser.add_subparsers(dest='bringup', required=True, metavar='BRINGUP')
    for name, what in launcher.BRINGUPS.items():
        sub = bringups.add_parser(name, help=what,
                                  description=textwrap.fill(DESCRIPTIONS[name], 79),
                                  formatter_class=argparse.RawDescriptionHelpFormatter,
                                  epilog=f'example{"s" if name == "field" else ""}:\n  '
                                         + EXAMPLES[name])
        if name == 'field':
            sub.add_argument('--task', required=True, help='the task the robot runs: a '
                             'built-in name or a task YAML path (the episode node\'s, and the '
                             'policy node\'s, which refuses a checkpoint of another)')
            sub.add_argument('--checkpoint', help='a policy checkpoint: adds the policy node, '
                             'at the task\'s control rate (without it, the robot\'s own '
                             'commander drives)')
            sub.add_argument('--output-dir', help='the archive the logger writes, whose bags '
                             'give the next deployment id (overrides the YAML)')
        else:
            sub.add_argument('--checkpoint', help='policy checkpoint (overrides the YAML)')
            sub.add_argument('--output-dir', help='archive the logger writes (overrides the '
                             'YAML)')
            sub.add_argument('--deployments', type=positive_int,
                             help='deployments the simulator runs')
        nodes = ', '.join(n for n, _, _ in launcher.nodes(name))
        sub.add_argument('--param', action='append', default=[], metavar='NODE:NAME:=VALUE',
                         help=f'any other parameter of one node ({nodes}), e.g. '
                              + ('episode_node:mode:=service' if name == 'field'
                                 else 'sim_node:seed:=3') + ' (repeatable)')
        sub.add_argument('--config', type=Path, help=f'another YAML file instead of '
                         f'config/{name}.yaml')
        sub.set_defaults(func=cmd_launch, deployments=None, task=None)
    parser.set_defaults(func=cmd_launch)


def main(argv: list[str] | None = None) -> int:
    """`python -m cospa_ros.cli.launch record|deploy|field ...`, the same as `cospa launch`."""
    parser = argparse.ArgumentParser(prog='cospa')
    register(parser.add_subparsers(dest='command', required=True))
    args = parser.parse_args(['launch', *(sys.argv[1:] if argv is None else argv)])
    return args.func(args)


if __name__ == '__main__':
    sys.exit(main())
