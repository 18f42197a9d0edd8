"""Every task by name: the point-mass tasks and the MuJoCo robots, and custom tasks from YAML.

A task's dictionary form (`task_to_dict`) is what checkpoints and bag metadata store; it names
the robot for a MuJoCo task and the dynamics for a point mass, so that `task_from_dict` builds
the same class back. Point-mass dictionaries written before the MuJoCo tasks existed read
unchanged.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import yaml

from cospa_core.mujoco_tasks import MUJOCO_TASKS, MujocoTask
from cospa_core.point_mass import POINT_MASS_TASKS, PointMassTask
from cospa_core.schedules import Schedule
from cospa_core.task_interface import Task

TASKS: dict[str, Task] = {**POINT_MASS_TASKS, **MUJOCO_TASKS}


def get_task(name_or_path: str) -> Task:
    """A built-in task by name, or a task defined in a YAML file (see config/custom_task.yaml)."""
    if name_or_path in TASKS:
        return TASKS[name_or_path]
    path = Path(name_or_path)
    if not path.is_file():
        raise ValueError(f'unknown task {name_or_path!r}: use one of {sorted(TASKS)} '
                         'or the path of a task YAML file')
    try:
        spec = yaml.safe_load(path.read_text())
    except yaml.YAMLError as error:
        raise ValueError(f'{path}: not a task YAML ({error})') from None
    return task_from_dict(spec, source=str(path))


def task_from_dict(spec: dict, source: str = '<dict>') -> Task:
    """Build a task from a mapping: optional `base` task, overrides, and a `schedule` mapping.

    Without `base`, a point-mass mapping's `dynamics` names its base (goal1d, goal2d, wind2d);
    a mapping with a `robot` is a MuJoCo task.
    """
    try:
        spec = dict(spec)
        base = TASKS.get(spec.pop('base', None) or spec.get('dynamics', ''), None)
        kind = MujocoTask if 'robot' in spec or isinstance(base, MujocoTask) else PointMassTask
        schedule_spec = spec.pop('schedule', None)
        schedule = (Schedule(**{**schedule_spec, 'values': tuple(schedule_spec.get('values', ()))})
                    if schedule_spec else base.schedule)
        fields = dataclasses.asdict(base) if base else {}
        fields.pop('schedule', None)
        fields.update(spec)
        task = kind(schedule=schedule, **fields)
        if task.horizon < 1 or task.episodes_per_deployment < 1 or not task.max_action > 0:
            raise ValueError(f'horizon {task.horizon} and episodes_per_deployment '
                             f'{task.episodes_per_deployment} must be at least 1, max_action '
                             f'{task.max_action} above 0')
        return task
    except (TypeError, ValueError, AttributeError) as error:
        raise ValueError(f'{source}: invalid task definition: {error}') from None


def task_to_dict(task: Task) -> dict:
    """The JSON/YAML form of a task, stored in checkpoints and bag metadata."""
    fields = dataclasses.asdict(task)
    fields['schedule']['values'] = list(fields['schedule']['values'])
    return fields
