"""Barkour-Weight's behaviour policy: the trotting gait, its search, and its network, per payload.

    .venv/bin/python benchmarks/barkour_gait.py [--search] [--iterations 12] [--population 16]
        [--eval-episodes 4]

The gait is cospa_core/behaviour/gait.py. With --search, the cross-entropy method tunes its
parameters from the shipped ones (GaitParameters' defaults) on the task's reward: each
candidate walks 700 steps under every payload, two episodes deterministic and two with the
behaviour's exploration noise; its score is the deterministic return plus 10 x the least
velocity fraction (capped at 80% of the command) less 20 x the fall rate, deterministic and
noisy. The best candidate is printed, to be pasted into GaitParameters.

Then the gait is distilled into the actor network (barkour_gait.distill), and both are played
for --eval-episodes full episodes per payload, deterministic and with the noise, reporting the
return, the forward velocity (against the 0.5 m/s command) and the falls. Writes the
network's figures to results/sim.json's "behaviour" entry (other entries are kept) and saves
the behaviour checkpoint to runs/behaviour/barkour_weight/policy for the policy node.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
from behaviour_mujoco import evaluate_per_z

from cospa_core.behaviour.gait import EXPLORATION_NOISE as NOISE

ROOT = Path(__file__).resolve().parent.parent


def score(task, params, seed: int, steps: int = 700) -> float:
    """The search's objective: walk fast enough, stay up, with and without the noise."""
    from cospa_core.behaviour.gait import gait_action, noisy
    from cospa_core.sim.rollout import per_z_figures, play_episodes
    short = dataclasses.replace(task, horizon=steps)
    figures = {}
    for noise in (0.0, NOISE):
        policy = noisy(lambda obs: gait_action(obs, params, task.control_dt), noise, seed)
        z = np.repeat(task.schedule.support(), 2)
        figures[noise] = per_z_figures(short, play_episodes(short, policy, z, n_envs=len(z),
                                                            seed=seed))
    calm, shaken = figures[0.0], figures[NOISE]
    fall_rate = lambda f: float(np.mean([e['fell'] for e in f['per_z'].values()]))  # noqa: E731
    return (calm['mean_return'] * 400 / steps + 10 * min(calm['min_velocity_fraction'] / 0.8, 1)
            - 20 * fall_rate(calm) - 20 * fall_rate(shaken))


def search(task, start, iterations: int, population: int, seed: int):
    """The cross-entropy method over the gait's parameters, from `start`."""
    from cospa_core.behaviour.gait import GaitParameters, cem_sample, cem_update
    names = [f.name for f in dataclasses.fields(GaitParameters)]
    mean = np.array(dataclasses.astuple(start))
    std = np.abs(mean) * 0.15 + 0.1
    rng = np.random.default_rng(seed)
    best = (-np.inf, start)
    for it in range(iterations):
        candidates = cem_sample(mean, std, population, rng)
        scores = np.array([score(task, GaitParameters(*c), seed * 1000 + it)
                           for c in candidates])
        mean, std = cem_update(candidates, scores)
        if scores.max() > best[0]:
            best = (float(scores.max()), GaitParameters(*candidates[scores.argmax()]))
        print(f'iteration {it}: best score {scores.max():.2f}, mean '
              + ', '.join(f'{n} {v:.3f}' for n, v in zip(names, mean, strict=True)), flush=True)
    return best[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--search', action='store_true', help='tune the gait first (CEM)')
    parser.add_argument('--iterations', type=int, default=12)
    parser.add_argument('--population', type=int, default=16)
    parser.add_argument('--eval-episodes', type=int, default=4)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'sim.json')
    args = parser.parse_args()

    import jax

    from cospa_core.behaviour.gait import GaitParameters, distill, gait_action, gait_metadata
    from cospa_core.networks import Actor
    from cospa_core.policy.deployed import save_behaviour_checkpoint
    from cospa_core.tasks.registry import TASKS
    from cospa_core.training.configs import default_config
    task = TASKS['barkour_weight']
    start = time.perf_counter()
    params = GaitParameters()
    if args.search:
        params = search(task, params, args.iterations, args.population, args.seed)
        print(f'found: {params}')
    search_s = time.perf_counter() - start
    actor, losses = distill(task, params, seed=args.seed)
    distill_s = time.perf_counter() - start - search_s
    forward = jax.jit(Actor((256, 256), task.act_dim).apply)
    policies = {'gait': lambda obs: gait_action(obs, params, task.control_dt),
                'network': lambda obs: np.asarray(forward(actor, obs))}
    figures = {}
    for name, policy in policies.items():
        for noise in (0.0, NOISE):
            f = evaluate_per_z(task, policy, args.eval_episodes, noise, args.seed + 7)
            figures[name, noise] = f
            print(f'{name}, noise {noise:g}: mean return {f["mean_return"]:.2f}, least velocity '
                  f'{f["min_velocity_fraction"]:.0%} of the command, no fall in '
                  f'{f["no_fall_fraction"]:.0%}; per z ' + ', '.join(
                      f'{z}: {e["return"]:.1f} ({e["forward_velocity"]:.2f} m/s, fell '
                      f'{e["fell"]:.0%})' for z, e in f['per_z'].items()), flush=True)
    save_behaviour_checkpoint(ROOT / 'runs' / 'behaviour' / task.name / 'policy', task,
                              default_config(task), actor, NOISE, learner=gait_metadata(params))
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    results.setdefault('behaviour', {})[task.name] = {
        **figures['network', 0.0], 'with_noise': figures['network', NOISE],
        'gait': {'parameters': dataclasses.asdict(params), **figures['gait', 0.0],
                 'with_noise': figures['gait', NOISE]},
        'imitation_loss_per_round': losses, 'search_s': search_s, 'distill_s': distill_s,
        'command': 'benchmarks/barkour_gait.py' + (' --search' if args.search else '')
                   + f' --eval-episodes {args.eval_episodes} --seed {args.seed}'}
    args.out.write_text(json.dumps(results, indent=1))
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
