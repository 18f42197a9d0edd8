"""Does a policy that starts with no context gain when the predictor also trains on the padded
windows of a deployment's first episodes?

    .venv/bin/python benchmarks/predictor_short_windows.py [--tasks goal1d,goal2d] [--seeds 5]
        [--budget fast]

A policy node started without `context_bag` forecasts its first N_c episodes from padded
windows (`cospa_core.policy.codes.padded_window`). The paper and the reference code train the
predictor on full windows only, so it has never seen those windows. Per task, in one run:
1. the behaviour policy records the dataset, and COSPA trains on it;
2. two predictors train on the same seeds' training codes, with the same keys: one on full
   windows only (`full_windows_only`, the paper's) and one on every episode's window (the
   default). Each is swapped into the same CPC encoders and policies;
3. both are scored on the same held-out deployments:
   - the forecast's MSE by episode index, against the standardised codes (variance 1 per
     dimension): the first episode (zero window), the padded ones (1..N_c-1), the full ones;
   - the closed loop from no context, as the policy node plays it: the mean return over the
     first N_c episodes and over all of them.
Writes results/predictor_short_windows.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = {'full_windows_only': True, 'every_window': False}


def run_task(task_name: str, seeds: int, budget: str, seed: int) -> dict:
    import jax

    from cospa_core.analysis.stats import summarize
    from cospa_core.deployments import split
    from cospa_core.learners import predictor
    from cospa_core.learners.seed_training import train_seeds
    from cospa_core.policy.codes import deployment_windows, episode_codes, predict
    from cospa_core.tasks.registry import get_task
    from cospa_core.training.configs import default_config
    from cospa_core.training.evaluate import play_closed_loop
    from cospa_core.training.generate import generate_deployments
    from cospa_core.training.pipeline import fit

    start = time.perf_counter()
    task = get_task(task_name)
    config = default_config(task, budget, seeds=seeds)
    key = jax.random.key(seed)
    deployments, _, _ = generate_deployments(task, config, jax.random.fold_in(key, 0),
                                             progress=False)
    results, held = fit(task, deployments, config, ('cospa',), jax.random.fold_in(key, 1),
                        progress=False, curves=False)
    cospa = results['cospa'].policy
    train, _ = split(deployments, config.train_fraction)

    encoder = {k: cospa[k] for k in ('cpc', 'feature_norm', 'latent_norm')}

    def codes_of(d):
        return jax.vmap(lambda a: episode_codes(config, a, d))(encoder)

    codes_train, codes_held = codes_of(train), codes_of(held)
    n_context = config.predictor.context
    pred_keys = jax.random.split(jax.random.fold_in(key, 2), seeds)
    out = {}
    for name, full_only in VARIANTS.items():
        pred_config = dataclasses.replace(config.predictor, full_windows_only=full_only)
        state = jax.vmap(lambda k, c=pred_config: predictor.init(c, k, config.cpc.latent_dim))(
            pred_keys)
        state, _ = train_seeds(predictor.make_update(pred_config), state, (codes_train,), (0,),
                               pred_config.train_steps // pred_config.updates_per_call,
                               name, False)
        forecast = jax.vmap(lambda p, c, pc=pred_config: predict(
            pc, p, deployment_windows(c, n_context)))(state.params, codes_held)
        mse = np.asarray(((forecast - codes_held) ** 2).mean((1, 3)))        # [S, M]
        policy = {**cospa, 'predictor': jax.tree.map(np.asarray, state.params)}
        played = play_closed_loop(task, config, policy, np.asarray(held.hidden),
                                  jax.random.fold_in(key, 3))
        returns = np.asarray(played.reward.sum(-1).mean(1))                 # [S, M]
        out[name] = {
            'mse_first_episode': summarize(mse[:, 0]),
            'mse_padded_windows': summarize(mse[:, 1:n_context].mean(1)),
            'mse_full_windows': summarize(mse[:, n_context:].mean(1)),
            'mse_by_episode': mse.mean(0).tolist(),
            'closed_loop_first_episodes': summarize(returns[:, :n_context].mean(1)),
            'closed_loop_all_episodes': summarize(returns.mean(1)),
            'closed_loop_by_episode': returns.mean(0).tolist()}
    return {**out, 'n_context': n_context, 'episodes_per_deployment':
            task.episodes_per_deployment, 'held_out_deployments': int(held.shape[0]),
            'seconds': time.perf_counter() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--tasks', default='goal1d,goal2d')
    parser.add_argument('--seeds', type=int, default=5)
    parser.add_argument('--budget', default='fast', choices=('fast', 'paper', 'tiny'))
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', type=Path,
                        default=ROOT / 'results' / 'predictor_short_windows.json')
    args = parser.parse_args()
    results = json.loads(args.out.read_text()) if args.out.exists() else {'tasks': {}}
    for name in args.tasks.split(','):
        task = run_task(name, args.seeds, args.budget, args.seed)
        results['tasks'][name] = task
        results['command'] = (f'benchmarks/predictor_short_windows.py --tasks {args.tasks} '
                              f'--seeds {args.seeds} --budget {args.budget} --seed {args.seed}')
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))
        for variant in VARIANTS:
            r = task[variant]
            print(f'{name} {variant}: MSE first {r["mse_first_episode"]["mean"]:.3f}, padded '
                  f'{r["mse_padded_windows"]["mean"]:.3f}, full {r["mse_full_windows"]["mean"]:.3f}'
                  f'; closed loop first {task["n_context"]} episodes '
                  f'{r["closed_loop_first_episodes"]["mean"]:.2f} ± '
                  f'{r["closed_loop_first_episodes"]["ci95"]:.2f}, all '
                  f'{r["closed_loop_all_episodes"]["mean"]:.2f} ± '
                  f'{r["closed_loop_all_episodes"]["ci95"]:.2f}', flush=True)
        print(f'{name}: {task["seconds"]:.0f} s', flush=True)


if __name__ == '__main__':
    main()
