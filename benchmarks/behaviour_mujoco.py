"""The Ants' behaviour policies: SAC or TD3 with MuJoCo in the loop on this CPU, per z.

    .venv/bin/python benchmarks/behaviour_mujoco.py [--task ant_weight] [--algorithm sac|td3]
        [--steps 10000000] [--hours 1.0] [--state runs/behaviour/ant_weight]

Trains the blind behaviour learner (cospa_core/behaviour/legged.py with learners/td3_mujoco.py
or learners/sac.py, the `fast` budget of training.configs.mujoco_behaviour_config) until --steps
env steps or --hours of wall time, saving its state every 500k steps to --state/ALGORITHM so
that a rerun resumes. Then plays
the deterministic policy and the noisy one (the recording policy) for one full episode per z
value and --eval-episodes seeds, and reports the return, the forward velocity and the falls
per z. (Barkour's behaviour is its gait, distilled: benchmarks/barkour_gait.py.) Prints the learning
curve (return against wall time and env steps) and writes results/sim.json's "behaviour"
entry for the task (other entries are kept), plus a behaviour checkpoint in --state/policy
for the policy node. A run of an algorithm other than the default
(configs.DEFAULT_BEHAVIOUR_ALGORITHM, whose policy records the archives) is an experiment
beside it: its entry goes to "behaviour_other_algorithms"/TASK/ALGORITHM and its checkpoint
to --state/policy_ALGORITHM, so it replaces neither.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import json
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def evaluate_per_z(task, policy, episodes: int, noise: float, seed: int) -> dict:
    """Return, forward velocity and falls per z value of `policy` (observations [n, obs] ->
    actions), with Gaussian `noise` added, over `episodes` full episodes per z."""
    from cospa_core.sim.rollout import per_z_figures, play_episodes
    rng = np.random.default_rng(seed)

    def act(obs: np.ndarray, _inputs: np.ndarray) -> np.ndarray:
        action = np.asarray(policy(obs))
        return np.clip(action + noise * rng.standard_normal(action.shape), -1, 1)
    z = np.repeat(task.schedule.support(), episodes)
    return per_z_figures(task, play_episodes(task, act, z, n_envs=len(z), seed=seed))


def learning_curve(metrics: dict[str, np.ndarray], points: int = 100) -> list[dict]:
    """The training return against wall time: the mean of `points` equal runs of episodes."""
    chunks = np.array_split(np.arange(len(metrics['return'])), points)
    return [{'wall_s': float(metrics['wall_s'][c[-1]]),
             'env_steps': int(metrics['env_steps'][c[-1]]),
             'return': float(metrics['return'][c].mean())} for c in chunks if len(c)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--task', default='ant_weight')
    parser.add_argument('--algorithm', default=None, choices=('td3', 'sac'),
                        help='the behaviour learner (default: configs\' default, SAC)')
    parser.add_argument('--steps', type=int, default=10_000_000)
    parser.add_argument('--hours', type=float, default=1.0,
                        help='wall-time budget of the training (default: %(default)s)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--eval-episodes', type=int, default=2)
    parser.add_argument('--state', type=Path, default=None,
                        help='resumable training state (default: runs/behaviour/TASK)')
    parser.add_argument('--set', action='append', default=[], metavar='FIELD=VALUE',
                        help='override a field of the algorithm\'s config (a Python literal), e.g. '
                             'update_every=1')
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'sim.json')
    args = parser.parse_args()

    from cospa_core.behaviour.legged import learner_metadata, policy_act_fn, train_behaviour
    from cospa_core.policy.deployed import save_behaviour_checkpoint
    from cospa_core.tasks.registry import get_task
    from cospa_core.training.configs import (
        DEFAULT_BEHAVIOUR_ALGORITHM,
        default_config,
        mujoco_behaviour_config,
    )
    task = get_task(args.task)
    if getattr(task, 'robot', None) != 'ant':
        parser.error(f'{task.name}: this script trains an Ant\'s learner; Barkour\'s behaviour '
                     'is its gait (benchmarks/barkour_gait.py), a point mass\'s `cospa behaviour`')
    overrides = {k: ast.literal_eval(v) for k, v in (s.split('=', 1) for s in args.set)}
    args.algorithm = args.algorithm or DEFAULT_BEHAVIOUR_ALGORITHM
    config = dataclasses.replace(mujoco_behaviour_config('fast', args.algorithm),
                                 total_env_steps=args.steps, **overrides)
    state = args.state or ROOT / 'runs' / 'behaviour' / task.name
    state.mkdir(parents=True, exist_ok=True)
    actor, metrics = train_behaviour(task, config, args.seed, state / args.algorithm, 500_000,
                                     progress=False, max_wall_s=args.hours * 3600,
                                     log=lambda summary: print(json.dumps(summary), flush=True))
    act = policy_act_fn(task, config)
    policy = lambda obs: act(actor, obs)  # noqa: E731
    deterministic = evaluate_per_z(task, policy, args.eval_episodes, 0.0, args.seed)
    noisy = evaluate_per_z(task, policy, args.eval_episodes, config.expl_noise, args.seed + 1)
    default = args.algorithm == DEFAULT_BEHAVIOUR_ALGORITHM
    save_behaviour_checkpoint(state / ('policy' if default else f'policy_{args.algorithm}'),
                              task, default_config(task), actor, config.expl_noise,
                              learner={**learner_metadata(config),
                                       'env_steps': int(metrics['env_steps'][-1]),
                                       'wall_s': float(metrics['wall_s'][-1])})
    wall = metrics['wall_s']
    returns = metrics['return']
    print(f'{task.name}: {len(returns)} training episodes, {int(metrics["env_steps"][-1])} env '
          f'steps in {wall[-1]:.0f} s')
    for fraction in (0.25, 0.5, 0.75, 1.0):
        k = max(1, int(fraction * len(returns)))
        print(f'  at {wall[k - 1]:6.0f} s, {int(metrics["env_steps"][k - 1]):7d} steps: return '
              f'{returns[max(0, k - 20):k].mean():8.1f} (last 20 training episodes, with noise)')
    print(f'deterministic: mean return {deterministic["mean_return"]:.1f}; per z ' + ', '.join(
        f'{z}: {e["return"]:.0f} ({e["forward_velocity"]:.2f} m/s, fell {e["fell"]:.0%})'
        for z, e in deterministic['per_z'].items()))
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    entries = (results.setdefault('behaviour', {}) if default else
               results.setdefault('behaviour_other_algorithms', {}).setdefault(task.name, {}))
    entries[task.name if default else args.algorithm] = {
        **deterministic, 'with_noise': noisy, 'algorithm': args.algorithm,
        'env_steps': int(metrics['env_steps'][-1]),
        'wall_s': float(wall[-1]), 'config': dataclasses.asdict(config),
        'curve': learning_curve(metrics),
        'command': 'benchmarks/behaviour_mujoco.py ' + ' '.join(
            f'--{k.replace("_", "-")} {v}' for k, v in vars(args).items() if k != 'out')}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
