"""Per-task hyperparameters: the paper's values, and the reduced budgets that run on a CPU.

`paper` keeps the paper's (and the reference code's) training budgets, which take hours per
seed on a 2-core CPU. `fast` keeps every architecture and learning hyperparameter and cuts the
number of updates and deployments; docs/results.md lists both side by side.
"""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from cospa_core.config import (
    BORELConfig,
    ContraBARConfig,
    CPCConfig,
    IQLConfig,
    PipelineConfig,
    PredictorConfig,
    ReBRACConfig,
    TD3BCConfig,
    TD3Config,
    VRNNConfig,
)
from cospa_core.tasks.interface import Task
from cospa_core.tasks.registry import get_task

_IQL_FIELDS = {f.name for f in dataclasses.fields(IQLConfig)}

if TYPE_CHECKING:  # it loads MuJoCo
    from cospa_core.behaviour.legged import BehaviourConfig

BUDGETS = ('fast', 'paper', 'tiny')


# Every table below is keyed by dynamics (each built-in task is named after its own).
# The paper's TD3+BC table (appendix); the reference code's target smoothing (none: std 0,
# clip 0), which measured better here than the original TD3+BC's 0.2 / 0.5 (docs/results.md);
# the original TD3+BC values for the rest.
_NO_SMOOTHING = dict(policy_noise=0.0, noise_clip=0.0)
_TD3BC_PAPER = {
    # pre_tanh_l2 is not the paper's: without it 2 in 5 Blind seeds saturated their actor early
    # and parked the point mass at a wall (-76.9 against the behaviour's -51.3); with 0.01 none
    # did, and the Oracle moved from -14.2 to -14.7 (docs/results.md).
    'goal1d': dict(layer_norm=True, alpha=2.5, actor_lr=3e-4, critic_lr=3e-4, train_steps=100_000,
                   pre_tanh_l2=0.01, **_NO_SMOOTHING),
    # The reference's 2D-Goal YAML has no layer norm. Without it, 1 in 5 seeds parked the point
    # mass at a wall, its actor saturated on every state, below the behaviour policy (Blind
    # -99, Oracle -96 against the behaviour's -86, docs/results.md); with it, none did.
    # pre_tanh_l2 as on 1D-Goal: on the archive of three noise levels 1 Oracle seed in 5 ended
    # at -93.9 (the others near -19); with 0.01 all five ended at -18.94 +- 0.37
    # (paper_table_lowdim.py, docs/results.md).
    'goal2d': dict(layer_norm=True, alpha=6.5, actor_lr=1e-3, critic_lr=1e-3, train_steps=10_000,
                   pre_tanh_l2=0.01, **_NO_SMOOTHING),
    'wind2d': dict(layer_norm=True, alpha=6.5, actor_lr=3e-4, critic_lr=3e-4, train_steps=100_000,
                   policy_freq=1, **_NO_SMOOTHING),  # the reference YAML's policy_freq
}
# The legged robots: the reference's Ant settings (2 x 128 units, layer norm, 2M updates), which
# the paper also used for Barkour, and TD3+BC's original learning rate. The BC weight is 1.0, not
# TD3+BC's 2.5: at 2.5 the Oracle ended below the data's own return on Barkour-Weight (17.3
# against 23.6) and Barkour-Wear (18.5 against 20.7), and at 1.0 every method rose on Ant-Weight
# and Barkour-Wear, 3 seeds each (docs/results.md). The wear tasks, not the paper's, take their
# robot's settings.
_LEGGED = ('ant_weight', 'ant_leg', 'ant_wear', 'barkour_weight', 'barkour_wear')
_TD3BC_PAPER.update(dict.fromkeys(_LEGGED, dict(
    layer_norm=True, alpha=1.0, actor_lr=3e-4, critic_lr=3e-4, train_steps=2_000_000,
    hidden=(128, 128), **_NO_SMOOTHING)))
# The reference code's CPC step counts (its YAML's vae.train_steps).
_CPC_PAPER_STEPS = {'goal1d': 10_000, 'goal2d': 100_000, 'wind2d': 30_000,
                    **dict.fromkeys(_LEGGED, 300_000)}

# What the baselines' VAEs reconstruct: the reward where z moves the goal, the state change where
# it changes the dynamics (wind, a payload, a leg's length, a motor's strength).
_DECODE = {'goal1d': 'reward', 'goal2d': 'reward', 'wind2d': 'next_obs',
           **dict.fromkeys(_LEGGED, 'next_obs')}
# The point masses' archives play each episode at one of three exploration noise stds, so that
# CPC sees more than one way of acting under each z and its code follows the dynamics, not the
# policy. With one level (0.1) the trained policy's own episodes fooled the code: the first
# deployment kept 0.30 of COSPA's gain on 2D-Goal, with these 0.88 (docs/results.md). The
# legged robots' archives record with their behaviour policy's own noise.
_BEHAVIOUR_NOISE_LEVELS = dict.fromkeys(('goal1d', 'goal2d', 'wind2d'), (0.1, 0.5, 1.0))
# BOReL--'s inference truncation T (reference notes section 6): 50 steps on Ant-Weight, 10 on the
# others (Ant-Wear takes Ant-Weight's). ContraBAR-- uses the same T.
_INFERENCE_STEPS = {'ant_weight': 50, 'ant_wear': 50}

# CPU budgets: a larger learning rate and a subset of in-batch negatives (the paper's own
# N^- negatives) cut CPC's cost ~10x; the 2D-Goal probe still reaches >= 0.99.
_CPC_FAST = dict(lr=1e-3, batch=128, n_negatives=32, steps_per_episode=8)
# Deployments: what the reference trained on (2D-Goal keeps every 10th of 10000); recording is
# cheap, and on 1D-Goal 10000 made both COSPA and Blind more stable than 1000 (docs/results.md).
_FAST = {
    'goal1d': dict(td3bc_steps=10_000, cpc_steps=1_000, predictor_steps=1_000,
                   n_deployments=10_000),
    'goal2d': dict(td3bc_steps=10_000, cpc_steps=1_500, predictor_steps=1_000, n_deployments=1000),
    'wind2d': dict(td3bc_steps=10_000, cpc_steps=2_000, predictor_steps=1_000,
                   n_deployments=10_000),
    # The reference's Ant archive keeps 100 deployments of 20 x 1000 steps (2M transitions). On
    # the SAC archive (behaviour 2092), Blind scored 1390 after 20k TD3+BC updates and 2242
    # after 80k (docs/results.md).
    **dict.fromkeys(_LEGGED, dict(
        td3bc_steps=80_000, cpc_steps=3_000, predictor_steps=1_000, n_deployments=100)),
}


# The legged robots' behaviour learner (cospa_core/behaviour/legged.py). TD3: the reference's
# 10M env steps with 96 envs and 0.005 updates per step fit an hour on 2 cores
# (results/sim.json). SAC: its own cadence, an update per transition. `tiny` is a smoke test.
_MUJOCO_BEHAVIOUR = {
    'td3': {'tiny': dict(n_envs=8, total_env_steps=4_000, warmup_env_steps=800,
                         steps_per_iteration=4, update_every=8, hidden=(64, 64)),
            'fast': {}, 'paper': {}},
    'sac': {'tiny': dict(total_env_steps=4_000, warmup_env_steps=800, update_every=8,
                         hidden=(64, 64)),
            'fast': {}, 'paper': {}}}
BEHAVIOUR_ALGORITHMS = tuple(_MUJOCO_BEHAVIOUR)
# The one whose policy records the Ants' archives: SAC's walks (2489 in an hour), TD3's
# stood or fell (850; docs/results.md).
DEFAULT_BEHAVIOUR_ALGORITHM = 'sac'


def mujoco_behaviour_config(budget: str = 'fast',
                            algorithm: str = DEFAULT_BEHAVIOUR_ALGORITHM) -> BehaviourConfig:
    """The behaviour learner of a legged robot (`td3` or `sac`) at a budget."""
    from cospa_core.behaviour.legged import CONFIGS
    if budget not in BUDGETS:
        raise ValueError(f'budget {budget!r} is not one of {BUDGETS}')
    if algorithm not in _MUJOCO_BEHAVIOUR:
        raise ValueError(f'algorithm {algorithm!r} is not one of {BEHAVIOUR_ALGORITHMS}')
    return CONFIGS[algorithm](**_MUJOCO_BEHAVIOUR[algorithm][budget])


def default_config(task: Task | str, budget: str = 'fast',
                   **overrides: object) -> PipelineConfig:
    """The configuration for a task, or a task name or YAML path (see tasks.get_task).

    Settings follow the task's dynamics, so a custom task gets the defaults of the built-in task
    with the same dynamics; TD3+BC's action bound is the task's own.
    """
    if budget not in BUDGETS:
        raise ValueError(f'budget {budget!r} is not one of {BUDGETS}')
    if isinstance(task, str):
        task = get_task(task)
    td3bc = dict(_TD3BC_PAPER[task.dynamics], max_action=task.max_action)
    cpc_steps, predictor_steps, n_deployments = _CPC_PAPER_STEPS[task.dynamics], 5_000, 10_000
    if budget == 'fast':
        fast = _FAST[task.dynamics]
        td3bc['train_steps'] = fast['td3bc_steps']
        cpc_steps, predictor_steps = fast['cpc_steps'], fast['predictor_steps']
        n_deployments = fast['n_deployments']
    elif budget == 'tiny':
        td3bc.update(train_steps=400, updates_per_call=100, hidden=(64, 64), batch_size=128)
        cpc_steps, predictor_steps, n_deployments = 200, 200, 60
    cpc = {} if budget == 'paper' else dict(_CPC_FAST)
    decode, steps = _DECODE[task.dynamics], _INFERENCE_STEPS.get(task.dynamics, 10)
    baselines = dict(train_steps=cpc_steps)
    if budget == 'tiny':
        cpc.update(batch=64, n_negatives=16)
        baselines.update(hidden=32, batch=8)
    vae = dict(baselines, decode=decode)
    config = PipelineConfig(
        cpc=CPCConfig(train_steps=cpc_steps, **cpc),
        predictor=PredictorConfig(train_steps=predictor_steps),
        td3bc=TD3BCConfig(**td3bc),
        # IQL, where selected, trains at TD3+BC's budget, widths, batch and learning rates.
        iql=IQLConfig(**{k: v for k, v in td3bc.items() if k in _IQL_FIELDS},
                      value_lr=td3bc.get('critic_lr', IQLConfig.value_lr)),
        rebrac=ReBRACConfig(**td3bc),  # ReBRAC, where selected: TD3+BC's and a critic penalty
        behaviour=TD3Config(**({'total_env_steps': 20_000} if budget == 'tiny' else {})),
        vrnn=VRNNConfig(**vae),
        borel=BORELConfig(**vae, inference_steps=steps),
        contrabar=ContraBARConfig(**baselines, inference_steps=steps),
        n_deployments=n_deployments,
        behaviour_noise_levels=_BEHAVIOUR_NOISE_LEVELS.get(task.dynamics, ()),
        seeds=2 if budget == 'tiny' else 5,
    )
    return dataclasses.replace(config, **overrides)
