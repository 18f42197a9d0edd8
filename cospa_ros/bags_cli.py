"""`cospa bags validate|inspect`: check and summarise a bag archive before training on it;
`cospa cache clear`: empty the cache of decoded archives.

`register` adds the bag subcommands to the `cospa bags` group of cospa_ros.cli, and
`register_cache` the `cospa cache` group; each sets `func(args) -> exit code`. Problems print
as text, never as a traceback: exit 2 on problems, 0 on a clean archive.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from cospa_core.tasks import get_task
from cospa_ros import bag_cache
from cospa_ros.bag_format import (
    BagError,
    format_inspection,
    inspect_archive,
    validate_archive,
)

EPILOG = 'The bag format, its checks and salvage are described in docs/bag-format.md.'


def register(bags_subparsers: argparse._SubParsersAction) -> None:
    """Add `validate` and `inspect` to the subparsers of the `cospa bags` group."""
    validate = bags_subparsers.add_parser(
        'validate', help='check every bag of an archive against the cospa bag format',
        description='Decode every deployment bag of DIR with the same checks as training '
        '(topics, types, metadata, joint names, episode boundaries, NaN/inf, stamps, '
        'command lengths, one task per archive) and list each problem with its bag, topic, '
        'time and fix. Exit status 0: clean; 2: problems.', epilog=EPILOG)
    validate.add_argument('dir', type=Path, metavar='DIR',
                          help='an archive (a directory of deployment bags) or one bag')
    validate.add_argument('--task', metavar='T',
                          help='the task the archive must match: a built-in name (goal1d, '
                          'goal2d, wind2d) or a task YAML; default: the task recorded in the bags')
    validate.add_argument('--salvage', action='store_true',
                          help='read cut-off bags (no metadata.yaml, or an mcap cut mid-write) '
                          'up to their last complete chunk, keeping complete episodes')
    validate.set_defaults(func=run_validate)

    inspect = bags_subparsers.add_parser(
        'inspect', help='summarise an archive: deployments, episodes, topics, rates, task, z',
        description='Print deployments, episodes, topics with counts and rates, durations, '
        'the task and, for simulated archives, the recorded z of each episode.', epilog=EPILOG)
    inspect.add_argument('dir', type=Path, metavar='DIR', help='an archive or one bag')
    inspect.add_argument('--salvage', action='store_true', help='as for validate')
    inspect.add_argument('--json', action='store_true', help='print the summary as JSON')
    inspect.set_defaults(func=run_inspect)


def register_cache(commands: argparse._SubParsersAction) -> None:
    """Add the `cache` group (`cospa cache clear`) to the top-level commands."""
    cache = commands.add_parser(
        'cache', help='the cache of decoded archives',
        description='read_archive keeps each decoded archive under $XDG_CACHE_HOME/cospa_ros '
        f'(now {bag_cache.cache_dir()}), at most $COSPA_CACHE_MAX_BYTES (default '
        f'{bag_cache.DEFAULT_MAX_BYTES // 2**30} GiB), least recently used first out.',
        epilog=EPILOG)
    actions = cache.add_subparsers(dest='cache_command', required=True, metavar='ACTION')
    actions.add_parser('clear', help='remove every cached decode').set_defaults(
        func=run_cache_clear)


def run_cache_clear(args: argparse.Namespace) -> int:
    removed, freed = bag_cache.clear()
    print(f'{bag_cache.cache_dir()}: removed {removed} cached archive(s), {freed / 1e6:.1f} MB')
    return 0


def _fail(text: str) -> int:
    print(text, file=sys.stderr)
    return 2


def run_validate(args: argparse.Namespace) -> int:
    try:
        task = get_task(args.task) if args.task else None
    except ValueError as error:
        return _fail(f'error: {error}')
    problems = validate_archive(args.dir, task, salvage=args.salvage)
    if problems:
        return _fail(str(BagError(problems)))
    print(f'{args.dir}: OK')
    return 0


def run_inspect(args: argparse.Namespace) -> int:
    try:
        info = inspect_archive(args.dir, salvage=args.salvage)
    except BagError as error:
        return _fail(str(error))
    print(json.dumps(info, indent=2) if args.json else format_inspection(info))
    return 2 if info['problems'] else 0


def main(argv: list[str] | None = None) -> int:
    """`python -m cospa_ros.bags_cli validate|inspect ...`, the same as `cospa bags ...`."""
    parser = argparse.ArgumentParser(prog='cospa bags', description=__doc__.splitlines()[0])
    register(parser.add_subparsers(dest='command', required=True))
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == '__main__':
    sys.exit(main())
