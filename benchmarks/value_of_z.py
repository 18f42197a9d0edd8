"""What knowing z is worth, apart from offline RL: one online learner with z and without (issue 27).

    .venv/bin/python benchmarks/value_of_z.py [--tasks goal1d,goal2d,wind2d] [--seeds 2]
        [--total-env-steps N] [--eval-episodes 4] [--iterations 12] [--population 16]
        [--schedule Z,Z,...]

Per point-mass task and seed, the behaviour learner (online TD3, `cospa_core.learners.td3`)
trains twice with the same budget and key: `blind`, on the task's own observation (as the
behaviour policy of every archive), and `aware`, on the observation with z appended
(standardised over the schedule's support, the Oracle's input). Each policy is then scored
without exploration noise on the same fresh deployments of the schedule: the mean episode
return, and per value of z. The gap aware - blind is the most a code of the drift can add to
a learner of this class; `worth` is it as a fraction of |blind|.

On the Ants (ant_weight, ant_leg, ant_wear) the learner is the behaviour SAC
(`cospa_core.behaviour.legged.train_behaviour`, with `observe_z` for aware), scored noiseless
on --eval-episodes episodes per z. Its training states are saved to --state/TASK/, so a
rerun resumes, also into a longer run. Two processes use both cores, one per variant
(--variants blind, --variants aware, the same --state, each its own --out), and --first-seed
adds seeds beside a finished run; --merge FILE... then writes them as one result per task.

On Barkour (barkour_weight, barkour_wear) the learner is the gait's cross-entropy search
(cospa_core.behaviour.gait), from the shipped gait, on the task's deterministic return over
full episodes: `blind` searches one gait for the mean over every z, `aware` one gait per z,
each candidate played only under its own z. Both play the same number of episodes
(--iterations x --population x the values of z). Barkour starts every episode at home, so one
noiseless episode per candidate and z is its exact return.

Writes results/value_of_z.json: {"tasks": {task: {"blind": {"mean", "per_seed", "per_z"},
"aware": {...}, "worth", "steps", "seeds", "command"}}, "command"}. "steps" counts the
environment steps one variant of one seed played.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from robustness import quoted_command, record_task

if TYPE_CHECKING:
    import jax

    from cospa_core.config import TD3Config
    from cospa_core.tasks.legged import MujocoTask
    from cospa_core.tasks.point_mass import PointMassTask

ROOT = Path(__file__).resolve().parent.parent
EVAL_DEPLOYMENTS = 200
GAIT_TASKS = ('barkour_weight', 'barkour_wear')
SAC_TASKS = ('ant_weight', 'ant_leg', 'ant_wear')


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


def gait_returns(task: MujocoTask, candidates: np.ndarray, hidden: np.ndarray) -> np.ndarray:
    """The noiseless return of gait `candidates[k]` (GaitParameters as rows) under `hidden[k]`,
    every pair in one batch of simulations."""
    from cospa_core.behaviour.gait import GaitParameters, gait_action
    from cospa_core.deployments import episode_returns
    from cospa_core.sim.rollout import play_episodes, to_deployments
    gaits = [GaitParameters(*c) for c in candidates]

    def act(obs: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        action = np.empty((len(obs), task.act_dim))
        for k in np.unique(inputs[:, 0]).astype(int):
            rows = inputs[:, 0] == k
            action[rows] = gait_action(obs[rows], gaits[k], task.control_dt)
        return action
    index = np.arange(len(hidden), dtype=np.float32)[:, None]
    episodes = play_episodes(task, act, hidden, index, n_envs=len(hidden))
    return np.asarray(episode_returns(to_deployments(episodes, task, 1)))[:, 0]


def run_sac_task(name: str, seeds: range, variants: tuple[str, ...], total_env_steps: int | None,
                 episodes: int, state: Path, save: Callable[[dict], None]) -> dict:
    """The Ant's behaviour SAC trained blind and with z observed, same budget and seeds; each
    scored noiseless on `episodes` episodes per z. Seed by seed, each of `variants`, each
    result so far passed to `save`; the training states go to `state`/TASK/, so a rerun
    resumes, and processes that split the seeds or variants share them."""
    from cospa_core.analysis.stats import summarize
    from cospa_core.behaviour.legged import policy_act_fn, train_behaviour, z_observed
    from cospa_core.policy.codes import hidden_feature
    from cospa_core.sim.rollout import per_z_figures, play_episodes
    from cospa_core.tasks.registry import get_task
    from cospa_core.training.configs import mujoco_behaviour_config
    task = get_task(name)
    config = mujoco_behaviour_config('fast', 'sac')
    if total_env_steps is not None:
        config = dataclasses.replace(config, total_env_steps=total_env_steps)
    z = np.repeat(task.schedule.support(), episodes)
    acts = {'blind': policy_act_fn(task, config),
            'aware': policy_act_fn(z_observed(task), config)}
    inputs = {'blind': np.zeros((len(z), 0), np.float32), 'aware': hidden_feature(task, z)}
    start, scores = time.perf_counter(), {variant: [] for variant in variants}
    out: dict = {}
    for done, seed in enumerate(seeds, 1):
        for variant in variants:
            act = acts[variant]
            actor, _ = train_behaviour(task, config, seed, state / name / f'{variant}_{seed}',
                                       observe_z=variant == 'aware')

            def policy(obs: np.ndarray, episode_inputs: np.ndarray, act=act,
                       actor=actor) -> np.ndarray:
                return np.asarray(act(actor, np.concatenate([obs, episode_inputs], 1)))
            figures = per_z_figures(task, play_episodes(task, policy, z, inputs[variant],
                                                        n_envs=len(z), seed=30_000 + seed))
            scores[variant].append(figures)
            print(f'{name} {variant} seed {seed}: {figures["mean_return"]:.1f}', flush=True)
        for variant, runs in scores.items():
            means = np.array([f['mean_return'] for f in runs])
            out[variant] = {**summarize(means), 'per_seed': means.tolist(),
                            'per_z': {k: float(np.mean([f['per_z'][k]['return'] for f in runs]))
                                      for k in runs[0]['per_z']}}
        if len(variants) == 2:
            out['worth'] = ((out['aware']['mean'] - out['blind']['mean'])
                            / abs(out['blind']['mean']))
        out.update(steps=config.total_env_steps, seeds=done, first_seed=seeds.start,
                   learner='SAC (learners/sac.py)', seconds=time.perf_counter() - start)
        print(f'{name} after {done} seeds: ' + ', '.join(
            f'{v} {out[v]["mean"]:.1f}' for v in variants)
            + (f', worth {out["worth"]:.1%}' if 'worth' in out else ''), flush=True)
        save(out)
    return out


@dataclasses.dataclass
class GaitSearch:
    """One cross-entropy search of the gait, for the mean return under `hidden`."""

    hidden: np.ndarray          # the values of z each candidate plays
    mean: np.ndarray
    std: np.ndarray
    best_score: float = -np.inf
    best: np.ndarray | None = None


def run_gait_task(task: MujocoTask, seeds: int, iterations: int, population: int) -> dict:
    """Barkour's gait searched blind (one for every z) and aware (one per z), same budget."""
    from cospa_core.analysis.stats import summarize
    from cospa_core.behaviour.gait import GaitParameters, cem_sample, cem_update
    name = task.name
    support = task.schedule.support()
    shipped = np.array(dataclasses.astuple(GaitParameters()))
    start, runs = time.perf_counter(), {'blind': [], 'aware': []}
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        for variant, groups in (('blind', [support]), ('aware', [[z] for z in support])):
            searches = [GaitSearch(np.asarray(g), shipped, np.abs(shipped) * 0.15 + 0.1, -np.inf,
                                   shipped) for g in groups]
            for it in range(iterations):
                # every search's candidates under its values of z, in one batch
                candidates = [cem_sample(g.mean, g.std, population, rng) for g in searches]
                returns = gait_returns(
                    task, np.concatenate([np.repeat(c, len(g.hidden), 0)
                                          for c, g in zip(candidates, searches, strict=True)]),
                    np.concatenate([np.tile(g.hidden, population) for g in searches]))
                scores = np.split(returns, len(searches))
                for g, c, r in zip(searches, candidates, scores, strict=True):
                    mean_return = r.reshape(population, len(g.hidden)).mean(1)
                    g.mean, g.std = cem_update(c, mean_return)
                    if mean_return.max() > g.best_score:
                        g.best_score, g.best = float(mean_return.max()), c[mean_return.argmax()]
                print(f'{name} {variant} seed {seed} iteration {it}: best '
                      f'{np.mean([g.best_score for g in searches]):.2f}', flush=True)
            runs[variant].append({f'{z:g}': g.best_score for g in searches for z in g.hidden}
                                 if variant == 'aware' else
                                 dict(zip([f'{z:g}' for z in support], gait_returns(
                                     task, np.repeat(searches[0].best[None], len(support), 0),
                                     support).tolist(), strict=True)))
    out = {}
    for variant, per_seed in runs.items():
        means = np.array([np.mean(list(r.values())) for r in per_seed])
        out[variant] = {**summarize(means), 'per_seed': means.tolist(),
                        'per_z': {z: float(np.mean([r[z] for r in per_seed]))
                                  for z in per_seed[0]}}
        print(f'{name} {variant}: {out[variant]["mean"]:.2f} ± {out[variant]["ci95"]:.2f}',
              flush=True)
    out['worth'] = (out['aware']['mean'] - out['blind']['mean']) / abs(out['blind']['mean'])
    out.update(steps=iterations * population * len(support) * task.horizon, seeds=seeds,
               learner='gait cross-entropy search (cospa_core.behaviour.gait)',
               seconds=time.perf_counter() - start)
    return out


def merge_sac_results(parts: list[dict]) -> dict:
    """One Ant task's result from runs that split its seeds or variants (--first-seed,
    --variants): per variant, the seeds of every part (each seed once), the mean, CI and
    per-z means over all of them; `worth` where both variants are there. ValueError where the
    parts trained at different budgets or share a seed of one variant."""
    from cospa_core.analysis.stats import summarize
    if len({part['steps'] for part in parts}) > 1:
        raise ValueError(f'the parts trained for different budgets: '
                         f'{sorted({part["steps"] for part in parts})} steps')
    out: dict = {}
    for variant in ('blind', 'aware'):
        runs = [(part.get('first_seed', 0), part[variant]) for part in parts if variant in part]
        if not runs:
            continue
        seed_ids = [seed for first, run in runs
                    for seed in run.get('seed_ids', range(first, first + len(run['per_seed'])))]
        if len(set(seed_ids)) < len(seed_ids):
            raise ValueError(f'{variant}: seeds {sorted(seed_ids)} hold one seed twice; merge '
                             'each seed once')
        per_seed = [score for _, run in runs for score in run['per_seed']]
        weights = [len(run['per_seed']) for _, run in runs]
        out[variant] = {**summarize(np.array(per_seed)), 'per_seed': per_seed,
                        'seed_ids': seed_ids,
                        'per_z': {k: float(np.average([run['per_z'][k] for _, run in runs],
                                                      weights=weights))
                                  for k in runs[0][1]['per_z']}}
    if {'blind', 'aware'} <= set(out):
        out['worth'] = (out['aware']['mean'] - out['blind']['mean']) / abs(out['blind']['mean'])
    out.update(steps=parts[0]['steps'], seeds=min(v['seeds'] for k, v in out.items()
                                                  if k in ('blind', 'aware')),
               learner=parts[0]['learner'], parts=[part.get('command') for part in parts])
    return out


def strengths(text: str) -> tuple[float, ...]:
    """--schedule's values, e.g. 1.0,0.7,0.5: an argparse type that names a bad one."""
    try:
        return tuple(float(v) for v in text.split(','))
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r}: expected numbers separated by commas, '
                                         'e.g. 1.0,0.7,0.5') from None


def merge_files(parser: argparse.ArgumentParser, paths: list[Path], out: Path) -> None:
    """--merge: each Ant task found in `paths`, merged (merge_sac_results) into `out`."""
    import json
    parts: dict[str, list[dict]] = {}
    for path in paths:
        try:
            tasks = json.loads(path.read_text())['tasks']
            if not isinstance(tasks, dict):
                raise TypeError(f'its "tasks" is {tasks!r}, not a mapping')
        except (OSError, ValueError, KeyError, TypeError) as error:
            parser.error(f'--merge {path}: not a value_of_z results file ({error})')
        for name in SAC_TASKS:
            if name in tasks:
                parts.setdefault(name, []).append(tasks[name])
    if not parts:
        parser.error(f'--merge: no Ant task ({", ".join(SAC_TASKS)}) in {[str(p) for p in paths]}')
    for name, task_parts in parts.items():
        try:
            result = merge_sac_results(task_parts)
        except KeyError as error:
            parser.error(f'--merge {name}: a part lacks the field {error}; pass the files '
                         'value_of_z.py wrote')
        except (ValueError, TypeError) as error:
            parser.error(f'--merge {name}: {error}')
        result['command'] = quoted_command('benchmarks/value_of_z.py', sys.argv[1:])
        record_task(out, name, result, 'benchmarks/value_of_z.py', sys.argv[1:])
        print(f'{name}: ' + ', '.join(f'{v} {result[v]["mean"]:.1f} over seeds '
                                      f'{result[v]["seed_ids"]}' for v in ('blind', 'aware')
                                      if v in result)
              + (f', worth {result["worth"]:.1%}' if 'worth' in result else ''))
    print(f'wrote {out}')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--tasks', default='goal1d,goal2d,wind2d')
    parser.add_argument('--seeds', type=int, default=2)
    parser.add_argument('--first-seed', type=int, default=0,
                        help='the Ants: run seeds FIRST..FIRST+SEEDS-1, e.g. one more seed '
                             'beside a finished run (merge the two results by their per_seed)')
    parser.add_argument('--variants', default='blind,aware',
                        help='the Ants: blind, aware or both; two processes, one per variant, '
                             'use both cores and share --state')
    parser.add_argument('--total-env-steps', type=int, default=None,
                        help="the online learner's budget (default: the behaviour learner's "
                             "own: TD3's on the point masses, SAC's on the Ants)")
    parser.add_argument('--eval-episodes', type=int, default=4,
                        help="the Ants: noiseless episodes per z that score each policy")
    parser.add_argument('--iterations', type=int, default=12,
                        help="Barkour's gait search: cross-entropy iterations")
    parser.add_argument('--population', type=int, default=16,
                        help="Barkour's gait search: candidates per iteration and search")
    parser.add_argument('--schedule', type=strengths,
                        metavar='Z[,Z...]',
                        help="Barkour: play this cycle of z instead of the task's own, to try a "
                             'schedule before it becomes the task\'s (its result records it)')
    parser.add_argument('--state', type=Path, default=ROOT / 'runs' / 'value_of_z',
                        help="the Ants' resumable training states (default: %(default)s)")
    parser.add_argument('--merge', type=Path, nargs='+', metavar='RESULTS',
                        help="merge the Ants' results of these files (runs split by "
                             '--first-seed or --variants) into --out; trains nothing')
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'value_of_z.json')
    args = parser.parse_args()
    if args.merge:
        merge_files(parser, args.merge, args.out)
        return
    from cospa_core.tasks.point_mass import POINT_MASS_TASKS
    from cospa_core.tasks.registry import get_task
    from cospa_core.tasks.schedules import Schedule
    tasks = args.tasks.split(',')
    if args.schedule and not set(tasks) <= set(GAIT_TASKS):
        parser.error(f'--schedule tries a schedule on Barkour ({", ".join(GAIT_TASKS)}) only')
    variants = tuple(args.variants.split(','))
    if not variants or not set(variants) <= {'blind', 'aware'}:
        parser.error(f'--variants {args.variants!r}: blind, aware or blind,aware')
    if (args.first_seed or len(variants) < 2) and not set(tasks) <= set(SAC_TASKS):
        parser.error(f'--first-seed and --variants split the Ants\' runs '
                     f'({", ".join(SAC_TASKS)}) only')
    if unknown := [t for t in tasks if t not in (*POINT_MASS_TASKS, *GAIT_TASKS, *SAC_TASKS)]:
        parser.error(f'{unknown}: this benchmark measures '
                     f'{", ".join((*POINT_MASS_TASKS, *SAC_TASKS, *GAIT_TASKS))}')

    def record(name: str, result: dict) -> None:
        result['command'] = quoted_command('benchmarks/value_of_z.py', sys.argv[1:])
        record_task(args.out, name, result, 'benchmarks/value_of_z.py', sys.argv[1:])
    for name in tasks:
        if name in GAIT_TASKS:
            task = get_task(name)
            if args.schedule:
                task = dataclasses.replace(task, schedule=Schedule('cycle', values=args.schedule))
            result = run_gait_task(task, args.seeds, args.iterations, args.population)
            result['schedule'] = [round(float(z), 6) for z in task.schedule.support()]
        elif name in SAC_TASKS:
            result = run_sac_task(name, range(args.first_seed, args.first_seed + args.seeds),
                                  variants, args.total_env_steps, args.eval_episodes,
                                  args.state, lambda partial, name=name: record(name, partial))
        else:
            result = run_task(name, args.seeds, args.total_env_steps)
        record(name, result)
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
