"""Per-task defaults follow the dynamics, and the shipped custom-task example loads."""
import dataclasses
import json
import shutil
from pathlib import Path

import pytest

from cospa_core.policy.checkpoint import CheckpointError
from cospa_core.policy.deployed import config_from_dict, load_policy
from cospa_core.tasks.registry import TASKS, get_task, task_from_dict
from cospa_core.training.configs import BUDGETS, default_config

CUSTOM_TASK = Path(__file__).resolve().parents[1] / 'config' / 'custom_task.yaml'
SHIPPED_POLICY = Path(__file__).resolve().parents[1] / 'policies' / 'ant_weight'


def test_shipped_custom_task_yaml_is_a_wind2d_variant():
    task = get_task(str(CUSTOM_TASK))
    assert task.name not in TASKS and task.dynamics == 'wind2d'
    assert task != dataclasses.replace(TASKS['wind2d'], name=task.name)  # it changes something


@pytest.mark.parametrize('budget', BUDGETS)
def test_custom_wind2d_task_gets_wind2d_settings(budget):
    task = task_from_dict({'base': 'wind2d', 'name': 'breeze', 'episodes_per_deployment': 12})
    config = default_config(task, budget)
    assert config == default_config('wind2d', budget)
    assert config.td3bc != default_config('goal2d', budget).td3bc  # what keying on the name gave
    assert default_config(str(CUSTOM_TASK), budget) == config       # a YAML path works too


def test_td3bc_action_bound_is_the_tasks_own():
    task = dataclasses.replace(TASKS['goal1d'], name='strong', max_action=0.3)
    assert default_config(task).td3bc.max_action == 0.3
    assert default_config('goal1d').td3bc.max_action == TASKS['goal1d'].max_action


@pytest.mark.parametrize('name', sorted(TASKS))
def test_builtin_name_equals_its_task_and_has_no_target_smoothing(name):
    config = default_config(name)
    assert config == default_config(TASKS[name])
    assert config.td3bc.policy_noise == config.td3bc.noise_clip == 0.0  # docs/architecture.md


def test_unknown_task_name_and_budget_are_refused():
    with pytest.raises(ValueError, match='unknown task'):
        default_config('no_such_task')
    with pytest.raises(ValueError, match='budget'):
        default_config('goal2d', 'huge')


def test_a_checkpoints_config_round_trips_and_an_older_predictor_trained_on_full_windows():
    config = default_config('goal1d', 'tiny')
    assert not config.predictor.full_windows_only
    assert config_from_dict(config.to_dict()) == config
    older = config.to_dict()
    del older['predictor']['full_windows_only']
    assert config_from_dict(older).predictor.full_windows_only


@pytest.mark.parametrize('damage', ['section', 'whole'])
def test_a_checkpoint_with_a_damaged_config_is_refused_naming_what_is_damaged(tmp_path, damage):
    checkpoint = tmp_path / 'ant_weight'
    shutil.copytree(SHIPPED_POLICY, checkpoint)
    meta_path = checkpoint / 'checkpoint.json'
    meta = json.loads(meta_path.read_text())
    if damage == 'section':
        meta['config']['predictor'] = 'garbage'
    else:
        meta['config'] = 3
    meta_path.write_text(json.dumps(meta))
    name = 'config.predictor' if damage == 'section' else 'config'
    with pytest.raises(CheckpointError, match=rf'{checkpoint}: incomplete policy metadata '
                                              rf'\(its {name} is .*, not a mapping\)'):
        load_policy(checkpoint)
