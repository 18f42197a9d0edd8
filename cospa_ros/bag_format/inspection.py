"""What an archive holds, for `cospa bags inspect`: deployments, episodes, topics, task and z."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from cospa_core.tasks.registry import task_to_dict
from cospa_ros.bag_format.archive import find_bags, scan


def inspect_archive(path: Path, salvage: bool = False) -> dict:
    """A summary of an archive: deployments, episodes, topics with counts and rates, task, z."""
    bags = find_bags(path)
    loaded = scan(bags, None, salvage, True, False)
    good = [x for x in loaded if x.arrays is not None]
    task = next((x.task for x in loaded if x.task is not None), None)
    duration = sum((x.span_ns[1] - x.span_ns[0]) / 1e9 for x in loaded if x.span_ns)
    topics: dict[str, dict] = {}
    for x in loaded:
        for topic, count in x.counts.items():
            entry = topics.setdefault(topic, {'type': x.types.get(topic), 'count': 0})
            entry['count'] += count
    for entry in topics.values():
        entry['rate_hz'] = entry['count'] / duration if duration > 0 else None
    steps = [int(x.arrays['mask'].sum()) for x in good]
    hidden = [[None if np.isnan(z) else z for z in x.arrays['hidden'].tolist()] for x in good]
    return {
        'archive': str(path), 'bags': len(bags), 'deployments': len(good),
        'episodes': sum(len(x.arrays['mask']) for x in good), 'steps': sum(steps),
        'task': task and task_to_dict(task),
        'duration_s': duration, 'deployment_duration_s': duration / len(loaded) if loaded else 0,
        'topics': dict(sorted(topics.items())),
        'hidden': hidden if any(z is not None for zs in hidden for z in zs) else None,
        'salvaged': {str(x.path): x.salvage_note for x in loaded if x.salvage_note},
        'problems': [str(p) for x in loaded for p in x.problems],
    }


def format_inspection(info: dict) -> str:
    """The text form of `inspect_archive`."""
    task = info['task']
    if task and task.get('kind') == 'robot':
        kind = f'a robot of {len(task["joints"])} joints, training defaults of {task["defaults"]}'
    else:
        kind = task and (task.get('dynamics')
                         or f'{task.get("robot")}, z scales {task.get("hidden")}')
    lines = [f'archive   {info["archive"]}',
             f'task      {task["name"]} ({kind}, H={task["horizon"]}, '
             f'M={task["episodes_per_deployment"]})' if task else 'task      unknown',
             f'bags      {info["bags"]} ({info["deployments"]} readable deployments)',
             f'episodes  {info["episodes"]} ({info["steps"]} steps)',
             f'duration  {info["duration_s"]:.3f} s (mean {info["deployment_duration_s"]:.3f} s '
             'per deployment)', '']
    rows = [('topic', 'type', 'count', 'rate Hz')] + [
        (topic, entry['type'] or '?', str(entry['count']),
         '-' if entry['rate_hz'] is None else f'{entry["rate_hz"]:.1f}')
        for topic, entry in info['topics'].items()]
    widths = [max(len(row[i]) for row in rows) for i in range(4)]
    lines += ['  '.join([row[0].ljust(widths[0]), row[1].ljust(widths[1]),
                         row[2].rjust(widths[2]), row[3].rjust(widths[3])]) for row in rows]
    if info['hidden'] is not None:
        lines += ['', 'z per episode (recorded in simulation):']
        lines += [f'  {i:5d}: ' + ' '.join('-' if z is None else f'{z:.3g}' for z in zs)
                  for i, zs in enumerate(info['hidden'][:10])]
        if len(info['hidden']) > 10:
            lines.append(f'  ... {len(info["hidden"]) - 10} more deployments')
    if info['salvaged']:
        lines += ['', 'salvaged (read up to the cut):',
                  *(f'  {b}: {note}' for b, note in info['salvaged'].items())]
    if info['problems']:
        lines += ['', f'{len(info["problems"])} problem(s):',
                  *(f'  {p}' for p in info['problems'])]
    return '\n'.join(lines)
