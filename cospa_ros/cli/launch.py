"""`cospa launch record|deploy`: a bring-up without ROS launch, the pip equivalent of `ros2
launch cospa_ros <bringup>.launch.py` (cospa_ros/launcher.py starts the nodes).

`cospa launch record --checkpoint runs/behaviour --output-dir bags/recorded`
`cospa launch deploy --checkpoint runs/mine/checkpoints/cospa --output-dir bags/deployed`

The parameters come from config/<bringup>.yaml (or --config), checked before any node starts,
with `-p` overrides for --checkpoint, --output-dir, --deployments and each --param.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from cospa_ros import launcher  # its functions looked up there when called: a test stubs run
from cospa_ros.cli.usage import positive_int


def _parse_params(items: list[str]) -> dict[str, list[str]]:
    names = [name for name, _, _ in launcher.NODES]
    params: dict[str, list[str]] = {}
    for item in items:
        node, _, assignment = item.partition(':')
        if node not in names or ':=' not in assignment:
            raise ValueError(f'--param {item!r}: expected NODE:NAME:=VALUE with NODE one of '
                             f'{", ".join(names)}')
        params.setdefault(node, []).append(assignment)
    return params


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
    try:
        params = _parse_params(args.param)
        config = args.config or launcher.config_file(args.bringup)
        check_config(config)
    except (ValueError, FileNotFoundError) as error:
        print(f'cospa launch: error: {error}', file=sys.stderr)
        return 2
    if args.checkpoint:
        params.setdefault('policy_node', []).append(f'checkpoint:={args.checkpoint}')
    if args.output_dir:
        params.setdefault('logger_node', []).append(f'output_dir:={args.output_dir}')
    if args.deployments is not None:
        params.setdefault('sim_node', []).append(f'deployments:={args.deployments}')
    print(f'cospa launch {args.bringup}: parameters from {config}', flush=True)
    return launcher.run(launcher.node_commands(args.bringup, params, config))


def register(commands: argparse._SubParsersAction) -> None:
    """Add `launch` to the `cospa` command's subparsers."""
    parser = commands.add_parser(
        'launch', help='start the simulator, the policy node and the logger',
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description='Start a bring-up without ROS launch (the pip equivalent of '
                    '`ros2 launch cospa_ros <bringup>.launch.py`): '
                    + '; '.join(f'{k}: {v}' for k, v in launcher.BRINGUPS.items())
                    + '. Each node reads config/<bringup>.yaml; it ends when the simulator '
                      'has run its last deployment.',
        epilog='example:\n  cospa launch record --checkpoint runs/behaviour '
               '--output-dir bags/recorded --param sim_node:seed:=3')
    parser.add_argument('bringup', choices=sorted(launcher.BRINGUPS))
    parser.add_argument('--checkpoint', help='policy checkpoint (overrides the YAML)')
    parser.add_argument('--output-dir', help='archive the logger writes (overrides the YAML)')
    parser.add_argument('--deployments', type=positive_int,
                        help='deployments the simulator runs')
    parser.add_argument('--param', action='append', default=[], metavar='NODE:NAME:=VALUE',
                        help='any other parameter of one node, e.g. sim_node:seed:=3 '
                             '(repeatable)')
    parser.add_argument('--config', type=Path, help='another YAML file instead of '
                        'config/<bringup>.yaml')
    parser.set_defaults(func=cmd_launch)


def main(argv: list[str] | None = None) -> int:
    """`python -m cospa_ros.cli.launch record|deploy ...`, the same as `cospa launch`."""
    parser = argparse.ArgumentParser(prog='cospa')
    register(parser.add_subparsers(dest='command', required=True))
    args = parser.parse_args(['launch', *(sys.argv[1:] if argv is None else argv)])
    return args.func(args)


if __name__ == '__main__':
    sys.exit(main())
