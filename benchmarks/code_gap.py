"""Where COSPA's share of the Oracle's gain is lost: in the forecast, or between code and policy.

    .venv/bin/python benchmarks/code_gap.py [--task barkour_wear] [--seeds 3]
        [--work runs/paper_table_mujoco] [--set td3bc.alpha=1.0]

On the legged table's archive (`paper_table_mujoco.py`'s --work, recorded there if missing),
each seed fits COSPA exactly as that table does (the same key, so the same policy), then scores
its policy open loop on the held-out deployments twice, on the same episodes and noise:
- `predicted`: the code forecast from the episodes before each one, the table's COSPA;
- `hindsight`: the code inferred from the episode itself (the behaviour's recording of it), the
  code the policy was trained on, as a forecast without error would give;
- `class_mean`: every episode given the mean hindsight code of the episodes that share its z, a
  code without within-z noise (a diagnostic: it reads the true z to group episodes).
The gap predicted - hindsight is what the forecast costs; the gap from hindsight to the Oracle
(in the table) is what is lost between a perfect code and the policy. Also per seed: the
forecast's mean squared error on the held-out codes and its R^2 (the codes are standardised),
the linear probe, the code's spectrum (the share of its variance on each principal axis) and
its z share (the share of its variance that the means per z explain, eta^2).

Writes results/code_gap.json: {"tasks": {task: {"predicted", "hindsight": {"mean", "ci95",
...}, "class_mean", "forecast_r2", "forecast_mse", "z_share", "spectrum", "probe", "per_seed",
"scale"}}, "command"}.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from paper_table_mujoco import diagnostic_arguments, table_archive
from robustness import record_task


def code_structure(codes: np.ndarray, hidden: np.ndarray) -> dict:
    """One seed's codes [N, K, d]: the share of their variance on each principal axis, largest
    first, and the share the means per z explain."""
    from cospa_core.policy.codes import z_mean_codes
    flat = codes.reshape(-1, codes.shape[-1])
    centred = flat - flat.mean(0)
    singular = np.linalg.svd(centred, compute_uv=False) ** 2
    between = z_mean_codes(codes, hidden).reshape(flat.shape) - flat.mean(0)
    return {'spectrum': (singular / singular.sum()).tolist(),
            'z_share': float((between ** 2).sum() / (centred ** 2).sum())}


def seed_gap(task, data, config, seed: int, progress: bool) -> dict:
    """One seed: COSPA fitted as the table fits it, scored with both codes."""
    import jax

    from cospa_core.policy.codes import episode_codes, z_mean_codes
    from cospa_core.training.evaluate import episode_inputs, evaluation_key
    from cospa_core.training.evaluate_legged import open_loop_returns
    from cospa_core.training.pipeline import fit
    key = jax.random.key(seed)
    results, held = fit(task, data, config, ('cospa',), key, progress)
    result = results['cospa']
    input_key, eval_key, _ = jax.random.split(evaluation_key(key, 'cospa'), 3)
    play_seed = int(jax.random.randint(eval_key, (), 0, 2**31 - 1))
    n_context = config.predictor.context
    predicted = episode_inputs(task, config, result, held, input_key)
    arrays = {k: result.policy[k] for k in ('cpc', 'feature_norm', 'latent_norm')}
    hindsight = np.asarray(jax.vmap(lambda a: episode_codes(config, a, held))(arrays)
                           )[:, :, n_context:]
    hidden = np.asarray(held.hidden)[:, n_context:]
    mse = float(((predicted - hindsight) ** 2).mean())
    variance = float(hindsight.reshape(-1, hindsight.shape[-1]).var(0).mean())
    plays = (('predicted', predicted), ('hindsight', hindsight),
             ('class_mean', z_mean_codes(hindsight, hidden)))
    returns = {name: float(open_loop_returns(task, config, result.policy, held, inputs,
                                             play_seed)[0])
               for name, inputs in plays}
    probe = result.diagnostics.get('probe_accuracy')
    return {**returns, 'forecast_mse': mse, 'forecast_r2': 1 - mse / variance,
            **code_structure(hindsight[0], hidden),
            'probe': None if probe is None else probe['mean']}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    diagnostic_arguments(parser, 'code_gap.json')
    args = parser.parse_args()

    from cospa_core.analysis.stats import summarize
    task, data, config = table_archive(parser, args)
    start = time.perf_counter()
    per_seed = []
    for seed in range(args.seeds):
        per_seed.append(seed_gap(task, data, config, seed, not args.quiet))
        print(f'{args.task} seed {seed}: ' + ', '.join(
            f'{k} {np.round(v, 3)}' for k, v in per_seed[-1].items() if v is not None),
            flush=True)
    row = {name: summarize(np.array([s[name] for s in per_seed]))
           for name in ('predicted', 'hindsight', 'class_mean', 'forecast_r2', 'forecast_mse',
                        'z_share')}
    row['spectrum'] = np.mean([s['spectrum'] for s in per_seed], 0).tolist()
    probes = [s['probe'] for s in per_seed if s['probe'] is not None]
    row.update(probe=float(np.mean(probes)) if probes else None,
               per_seed=per_seed, seconds=time.perf_counter() - start,
               scale={'deployments': int(data.shape[0]), 'seeds': args.seeds,
                      'cpc_steps': config.cpc.train_steps,
                      'td3bc_steps': config.td3bc.train_steps,
                      'td3bc_alpha': config.td3bc.alpha, 'settings': args.set})
    record_task(args.out, args.task, row, 'benchmarks/code_gap.py', sys.argv[1:])
    print(f"{args.task}: COSPA open loop with the forecast code {row['predicted']['mean']:.2f} "
          f"± {row['predicted']['ci95']:.2f}, with the episode's own code "
          f"{row['hindsight']['mean']:.2f} ± {row['hindsight']['ci95']:.2f}, with its z's mean "
          f"code {row['class_mean']['mean']:.2f} ± {row['class_mean']['ci95']:.2f}; forecast "
          f"R^2 {row['forecast_r2']['mean']:.3f}; z explains {row['z_share']['mean']:.1%} of "
          f"the code; spectrum {np.round(row['spectrum'], 3).tolist()}")
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
