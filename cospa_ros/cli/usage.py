"""What every `cospa` command shares: the usage error, the argument types, the checks of the
paths and tasks a user names, and `run`, which runs a parsed command and prints what went
wrong as one line.

A command raises what the user can fix (a UsageError, the bag reader's BagError, a
CheckpointError) and `run` prints it once, as `cospa: error: ...`, with exit 2 and no
traceback; anything else is a bug: one line, and its traceback in a file (exit 1).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the parser imports no JAX: the learning code loads per command
    from cospa_core.tasks.interface import Task


class UsageError(Exception):
    """A user error: printed as one clear message, exit code 2, no traceback."""


def noise_levels(text: str) -> tuple[float, ...]:
    """An argparse type: comma-separated exploration-noise stds, each finite and >= 0."""
    try:
        levels = tuple(float(part) for part in text.split(','))
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a comma-separated list of numbers, '
                                         'e.g. 0.1,0.5,1.0') from None
    if not all(0 <= level < float('inf') for level in levels):
        raise argparse.ArgumentTypeError(f'every level must be a finite std >= 0, got {text!r}')
    return levels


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


def traceback_file() -> str:
    """The exception being handled, its traceback written to a new temporary file: its path."""
    import tempfile
    import traceback
    fd, log = tempfile.mkstemp(prefix='cospa-traceback-', suffix='.log')
    with open(fd, 'w') as stream:
        traceback.print_exc(file=stream)
    return log


def run(args: argparse.Namespace) -> int:
    """Run the parsed command `args.func(args)`: its exit code, or that of what it raised
    (2: the user's to fix, 130: interrupted, 1: a bug), each said in one line."""
    from cospa_core.policy.checkpoint import CheckpointError
    from cospa_ros.bag_format.checks import BagError
    from cospa_ros.user_cache import use_compilation_cache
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
              f'full traceback is in {traceback_file()} (please report it)', file=sys.stderr)
        return 1
