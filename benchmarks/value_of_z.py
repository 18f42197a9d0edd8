"""What knowing z is worth, apart from offline RL: one online learner with z and without (issue 27).

    .venv/bin/python benchmarks/value_of_z.py [--tasks goal1d,goal2d,wind2d] [--seeds 2]
        [--total-env-steps N]

Per point-mass task and seed, the behaviour learner (online TD3, `cospa_core.learners.td3`)
trains twice with the same budget and key: `blind`, on the task's own observation (as the
behaviour policy of every archive), and `aware`, on the observation with z appended
(standardised over the schedule's support, the Oracle's input). Each policy is then scored
without exploration noise on the same fresh deployments of the schedule: the mean episode
return, and per value of z. The gap aware - blind is the most a code of the drift can add to
a learner of this class; `worth` is it as a fraction of |blind|.

Writes results/value_of_z.json: {"tasks": {task: {"blind": {"mean", "per_seed", "per_z"},
"aware": {...}, "worth", "steps", "seeds"}}, "command"}. The legged rows (the Ants' SAC with
z and without, Barkour's gait searched per payload) are not measured here yet.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from robustness import record_task

if TYPE_CHECKING:
    import jax

    from cospa_core.config import TD3Config
    from cospa_core.tasks.point_mass import PointMassTask

ROOT = Path(__file__).resolve().parent.parent
EVAL_DEPLOYMENTS = 200


def z_observed(task: PointMassTask) -> PointMassTask:
    """`task` whose observation carries z standardised over the schedule's support, as the
    Oracle's input does (`cospa_core.policy.codes.hidden_feature`)."""
    import jax.numpy as jnp

    from cospa_core.tasks.point_mass import PointMassTask
    support = task.schedule.support()
    mean, std = float(support.mean()), float(support.std()) + 1e-6

    @dataclasses.dataclass(frozen=True)
    class ZObserved(PointMassTask):
        @property
        def obs_dim(self) -> int:
            return task.obs_dim + 1

        @property
        def act_dim(self) -> int:
            return task.act_dim

        def reset(self, key: jax.Array, z: jax.Array) -> jax.Array:
            return jnp.append(task.reset(key, z), (z - mean) / std)

        def step(self, obs: jax.Array, action: jax.Array, z: jax.Array):
            next_obs, reward = task.step(obs[:-1], action, z)
            return jnp.append(next_obs, (z - mean) / std).astype(jnp.float32), reward

    return ZObserved(**{f.name: getattr(task, f.name) for f in dataclasses.fields(task)})


def score(task: PointMassTask, config: TD3Config, params: dict, hidden: jax.Array,
          key: jax.Array) -> tuple[float, dict[str, float]]:
    """Mean episode return of the noiseless policy over `hidden` [N, M], and per value of z."""
    import jax

    from cospa_core.learners import td3
    from cospa_core.sim.point_mass import rollout
    act_fn = td3.behaviour_act_fn(config, params, task.max_action, noise_std=0.0)
    returns = np.asarray(jax.jit(lambda k, z: rollout(task, act_fn, k, z))(key, hidden)
                         .reward.sum(-1))
    z = np.asarray(hidden)
    return float(returns.mean()), {f'{value:.4g}': float(returns[np.isclose(z, value)].mean())
                                   for value in np.unique(z)}


def run_task(name: str, seeds: int, total_env_steps: int | None) -> dict:
    import jax

    from cospa_core.analysis.stats import summarize
    from cospa_core.config import TD3Config
    from cospa_core.learners import td3
    from cospa_core.tasks.registry import get_task
    from cospa_core.tasks.schedules import sample_hidden_parameters
    task = get_task(name)
    config = TD3Config(**({} if total_env_steps is None else
                          {'total_env_steps': total_env_steps}))
    hidden = sample_hidden_parameters(jax.random.key(10_000), task.schedule, EVAL_DEPLOYMENTS,
                                      task.episodes_per_deployment)
    start, out = time.perf_counter(), {}
    for variant, played in (('blind', task), ('aware', z_observed(task))):
        means, per_z = [], []
        for seed in range(seeds):
            params, _ = td3.train_behaviour(played, config, jax.random.key(seed), progress=False)
            mean, by_z = score(played, config, params, hidden, jax.random.key(20_000 + seed))
            means.append(mean)
            per_z.append(by_z)
        out[variant] = {**summarize(np.array(means)), 'per_seed': means,
                        'per_z': {z: float(np.mean([p[z] for p in per_z])) for z in per_z[0]}}
        print(f'{name} {variant}: {out[variant]["mean"]:.2f} ± {out[variant]["ci95"]:.2f} '
              f'({means})', flush=True)
    out['worth'] = (out['aware']['mean'] - out['blind']['mean']) / abs(out['blind']['mean'])
    out.update(steps=config.total_env_steps, seeds=seeds,
               seconds=time.perf_counter() - start)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--tasks', default='goal1d,goal2d,wind2d')
    parser.add_argument('--seeds', type=int, default=2)
    parser.add_argument('--total-env-steps', type=int, default=None,
                        help="online TD3's budget (default: the behaviour learner's own)")
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'value_of_z.json')
    args = parser.parse_args()
    from cospa_core.tasks.point_mass import POINT_MASS_TASKS
    tasks = args.tasks.split(',')
    if unknown := [t for t in tasks if t not in POINT_MASS_TASKS]:
        parser.error(f'{unknown}: this benchmark measures the point masses '
                     f'({", ".join(POINT_MASS_TASKS)}) so far')
    for name in tasks:
        record_task(args.out, name, run_task(name, args.seeds, args.total_env_steps),
                    'benchmarks/value_of_z.py', sys.argv[1:])
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
