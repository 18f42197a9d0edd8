"""An archive: a directory of deployment bags read into one Deployments, and checked as a whole.

One task for the archive (the majority's, naming the odd bags out), each deployment once (no
repeated ids, no copies of one recording), enough deployments to hold some out; decoded
archives are cached (cospa_ros.bag_format.cache). The checks report to Problems, each bag's
own or the archive's; `read_archive` is where they become a BagError (`checks.strict`), unless
`skip_bad` leaves the bad bags out.
"""
from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cospa_core.deployments import Deployments
from cospa_core.tasks.interface import Task
from cospa_core.tasks.registry import get_task, task_from_dict, task_to_dict
from cospa_ros.bag_format import cache as bag_cache
from cospa_ros.bag_format.bag import LoadedBag, load_bag, task_difference
from cospa_ros.bag_format.checks import BagProblem, Problems, strict
from cospa_ros.contract import FORMAT_VERSION

CACHE_VERSION = '5'  # bump when a change of the reader changes what it accepts


@dataclass
class ArchiveData:
    """The deployments of an archive as arrays, and what was read, skipped or salvaged."""

    deployments: Deployments       # numpy arrays [N, M, H, ...]
    task: Task
    bags: list[Path]               # the bag of each deployment, in order
    skipped: list[BagProblem]      # problems of the bags left out (skip_bad)
    deployment_ids: list[int]
    salvaged: dict[Path, str]      # bags read up to their cut (salvage): what each lost


def find_bags(path: Path, problems: Problems | None = None) -> list[Path]:
    """The deployment bags of an archive (a directory of bag directories, or one bag).

    No such directory, or no bag in it, is reported to `problems`; without `problems`, it is
    a BagError."""
    path = Path(path)
    if problems is None:
        problems = Problems(path)
        bags = find_bags(path, problems)
        strict(problems)
        return bags
    if not path.is_dir():
        reason = 'does not exist' if not path.exists() else 'is not a directory'
        problems.add(None, None, f'archive {reason}',
                     'pass a bag directory or a directory of bag directories')
        return []
    if (path / 'metadata.yaml').exists() or any(path.glob('*.mcap')):
        return [path]
    bags = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith('.'))
    if not bags:
        problems.add(None, None, 'no bags found', 'an archive holds one bag directory per '
                     'deployment, e.g. deployment_00000/metadata.yaml')
    return bags


def _check_one_task(loaded: list[LoadedBag]) -> None:
    """Bags whose task differs from the one most bags hold are the odd ones out."""
    tasks = Counter(json.dumps(task_to_dict(x.task), sort_keys=True)
                    for x in loaded if x.task is not None)
    if len(tasks) < 2:
        return
    majority, n = tasks.most_common(1)[0]
    holders = [x for x in loaded if x.task is not None
               and json.dumps(task_to_dict(x.task), sort_keys=True) == majority]
    main = holders[0].task
    for x in loaded:
        if x.task is not None and x.task != main:
            x.refuse(f'task {x.task.name!r} differs from the task {main.name!r} of {n} of the '
                     f'{sum(tasks.values())} bags (e.g. {holders[0].path.name}) in '
                     f'{task_difference(x.task, main)}',
                     'keep one task per archive, or pass --task')


def _check_duplicates(loaded: list[LoadedBag]) -> None:
    """One deployment, one bag: among the readable bags, refuse repeated ids, and copies of
    another bag's recording (a bag refused for other reasons spoils no good one)."""
    by_id: dict[int, list[LoadedBag]] = {}
    first_of: dict[bytes, LoadedBag] = {}
    for x in (x for x in loaded if x.arrays is not None):
        by_id.setdefault(x.deployment_id, []).append(x)
        if first_of.setdefault(x.digest, x) is not x:
            x.refuse(f'holds the same states, commands and rewards as '
                     f'{first_of[x.digest].path.name}: a copy of that recording',
                     'remove the copy from the archive')
    for deployment, holders in by_id.items():
        names = [x.path.name for x in holders]
        for x in holders if len(holders) > 1 else ():
            x.refuse(f'deployment id {deployment} is in {len(holders)} bags '
                     f'({", ".join(names)})', 'give each deployment its own id '
                     '(cospa.deployment_id and the events), or remove the wrong bag')


def scan(bags: list[Path], task: Task | None, salvage: bool, bulk: bool,
         progress: bool) -> list[LoadedBag]:
    """Load every bag, then check the archive as a whole: one task, each deployment once."""
    loaded = [load_bag(bag, task, salvage, bulk)
              for bag in tqdm(bags, 'reading bags', unit='bag', disable=not progress)]
    if task is None:
        _check_one_task(loaded)
    _check_duplicates(loaded)
    return loaded


def check_archive(path: Path, task: Task | str | None = None, salvage: bool = False
                  ) -> tuple[list[BagProblem], dict[str, str]]:
    """Every problem that `read_archive` would raise or skip, and with `salvage` the note of
    each bag it keeps part of (bag -> what it lost), from one scan of the bags."""
    task = get_task(task) if isinstance(task, str) else task
    problems = Problems(Path(path))
    loaded = scan(find_bags(path, problems), task, salvage, True, False)
    return ([*problems, *(p for x in loaded for p in x.problems)],
            {str(x.path): x.salvage_note for x in loaded if x.salvage_note})


def validate_archive(path: Path, task: Task | str | None = None,
                     salvage: bool = False) -> list[BagProblem]:
    """Every problem that `read_archive` would raise or skip; [] for a clean archive."""
    return check_archive(path, task, salvage)[0]


def read_archive(path: Path, task: Task | str | None = None, skip_bad: bool = False,
                 salvage: bool = False, cache: bool = True, progress: bool = True,
                 bulk: bool = True, train_fraction: float | None = None) -> ArchiveData:
    """Decode an archive into Deployments [N, M, H, ...], checking every bag.

    A bad bag raises BagError, or with `skip_bad` is left out and listed in `skipped`.
    Episodes shorter than H and deployments with fewer than M episodes are padded with
    mask False; hidden is NaN where it was not recorded. `salvage` reads bags that were cut
    off up to their last complete chunk and keeps their complete episodes. Decoded archives
    are cached by content (cospa_ros.bag_format.cache). `bulk=False` decodes message by message (the
    reference path, for tests and benchmarks). `task` may be a name or YAML path. With
    `train_fraction`, too few readable deployments to split into training and held-out ones
    is a BagError too.
    """
    task = get_task(task) if isinstance(task, str) else task
    bags = find_bags(path)
    key = bag_cache.cache_key([CACHE_VERSION, FORMAT_VERSION, salvage,
                               task and task_to_dict(task)], bags) if cache else None
    data = _from_cache(key, bags) if key else None
    if data is None:
        loaded = scan(bags, task, salvage, bulk, progress)
        data = _assemble(loaded, task)
        if data is None:  # not one readable bag, so nothing to skip to
            strict([p for x in loaded for p in x.problems]
                   or [BagProblem(bags[0], None, None, 'no deployments')])
        if key:
            _to_cache(key, bags, data)
    if not skip_bad:
        strict(data.skipped)
    if train_fraction is not None:
        strict(_split_problems(Path(path), data, train_fraction))
    return data


def _split_problems(path: Path, data: ArchiveData, fraction: float) -> Problems:
    """Too few readable deployments to hold some out at this train fraction."""
    problems = Problems(path)
    n = len(data.bags)
    if 0 < round(n * fraction) < n:
        return problems
    need = next(k for k in range(2, 10**6) if 0 < round(k * fraction) < k)
    skipped = sorted({p.bag.name for p in data.skipped})
    problems.add(None, None, f'{n} readable deployment(s)'
                 + (f' ({len(skipped)} bad bag(s) skipped: {", ".join(skipped)})'
                    if skipped else '')
                 + f'; a train fraction of {fraction} needs at least {need}, so that '
                 'training and held-out evaluation each get one',
                 'record more deployments, or fix the skipped bags')
    return problems


def _assemble(loaded: list[LoadedBag], task: Task | None) -> ArchiveData | None:
    """The readable bags as one ArchiveData, the others' problems as skipped; None when no bag
    is readable."""
    good = [x for x in loaded if x.arrays is not None]
    skipped = [p for x in loaded for p in x.problems]
    if not good:
        return None
    task = task or good[0].task
    m = task.episodes_per_deployment
    arrays = {}
    for name in ('obs', 'action', 'reward', 'next_obs', 'mask', 'terminal', 'hidden'):
        parts = []
        for x in good:
            a = x.arrays[name]
            pad = [(0, m - len(a))] + [(0, 0)] * (a.ndim - 1)
            parts.append(np.pad(a, pad, constant_values=np.nan if name == 'hidden' else 0))
        arrays[name] = np.stack(parts)
    deployments = Deployments(arrays['obs'], arrays['action'], arrays['reward'],
                              arrays['next_obs'], arrays['mask'], arrays['terminal'],
                              arrays['hidden'])
    return ArchiveData(deployments, task, [x.path for x in good], skipped,
                       [x.deployment_id for x in good],
                       {x.path: x.salvage_note for x in good if x.salvage_note})


def _from_cache(key: str, bags: list[Path]) -> ArchiveData | None:
    """The cached decode of `key`, or None when absent, broken or not for these bags."""
    entry = bag_cache.load(key)
    if entry is None:
        return None
    arrays, info = entry
    try:
        deployments = Deployments(*(arrays[name] for name in Deployments._fields))
        if info['bags'] != [str(b) for b in bags] or any(len(x) != len(info['good'])
                                                         for x in deployments):
            return None
        return ArchiveData(deployments, task_from_dict(info['task']),
                           [Path(b) for b in info['good']],
                           [BagProblem.from_dict(p) for p in info['skipped']],
                           info['deployment_ids'],
                           {Path(b): note for b, note in info['salvaged'].items()})
    except (KeyError, TypeError, ValueError):
        return None


def _to_cache(key: str, bags: list[Path], data: ArchiveData) -> None:
    bag_cache.save(key, data.deployments._asdict(), {
        'bags': [str(b) for b in bags], 'good': [str(b) for b in data.bags],
        'task': task_to_dict(data.task), 'skipped': [p.to_dict() for p in data.skipped],
        'deployment_ids': data.deployment_ids,
        'salvaged': {str(b): note for b, note in data.salvaged.items()}})
