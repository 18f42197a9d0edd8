"""The geometry of COSPA's code: how far apart the codes of the drift's values lie.

    .venv/bin/python benchmarks/code_geometry.py [--task barkour_wear] [--seeds 3]
        [--work runs/paper_table_mujoco]

A policy learner given z as one number ends above one given z one-hot (z_input.py), so what a
code is worth to TD3+BC may depend on whether nearby drifts get nearby codes. On the legged table's
archive (`paper_table_mujoco.py`'s --work), each seed fits CPC and the predictor as the table
does (the same keys, so the same codes), then takes the mean training code of each of the
schedule's values and reports:
- `distances`: between those means, in the schedule's sorted order ([K, K], standardised codes);
- `distance_correlation`: over the pairs of values, the correlation of their codes' distance
  with their difference in z (Pearson; `rank_correlation`, Spearman's): 1 for z itself, as the
  Oracle gets it; undefined for one-hot, which sets every value apart alike;
- `spectrum`: the share of the means' variance on each principal axis.

Writes results/code_geometry.json: {"tasks": {task: {"z": [...], "per_seed": [{"distances",
"distance_correlation", "rank_correlation", "spectrum"}], "distance_correlation": {"mean", ...},
"rank_correlation": {...}, "scale"}}, "command"}.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
from paper_table_mujoco import diagnostic_arguments, table_archive
from robustness import record_task


def geometry(codes: np.ndarray, hidden: np.ndarray) -> dict:
    """Codes [N, M, d] of episodes with z `hidden` [N, M]: the figures above."""
    from scipy.stats import pearsonr, spearmanr
    values = np.unique(hidden)
    means = np.stack([codes[hidden == z].mean(0) for z in values])
    distances = np.linalg.norm(means[:, None] - means[None], axis=-1)
    pairs = np.triu_indices(len(values), 1)
    gaps = np.abs(np.subtract.outer(values, values))[pairs]
    singular = np.linalg.svd(means - means.mean(0), compute_uv=False) ** 2
    return {'distances': distances.round(4).tolist(),
            'distance_correlation': float(pearsonr(distances[pairs], gaps).statistic),
            'rank_correlation': float(spearmanr(distances[pairs], gaps).statistic),
            'spectrum': (singular / singular.sum()).round(4).tolist()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    diagnostic_arguments(parser, 'code_geometry.json')
    args = parser.parse_args()

    import jax

    from cospa_core.analysis.stats import summarize
    from cospa_core.config import with_task_action_units
    from cospa_core.deployments import split
    from cospa_core.training.cospa_fit import fit_cospa
    from cospa_core.training.pipeline import method_keys
    task, data, config = table_archive(parser, args)
    config = with_task_action_units(task, config)
    train, held = split(data, config.train_fraction)
    hidden = np.asarray(train.hidden)
    per_seed = []
    for seed in range(args.seeds):
        method_key, _, _ = method_keys(jax.random.key(seed), 'cospa')  # the table's codes
        codes, *_ = fit_cospa(task, train, held, config, method_key, not args.quiet)
        per_seed.append(geometry(np.asarray(codes[0]), hidden))
        print(f"{args.task} seed {seed}: distance correlation "
              f"{per_seed[-1]['distance_correlation']:.2f}, rank correlation "
              f"{per_seed[-1]['rank_correlation']:.2f}, distances between the z's mean codes\n"
              f"{np.round(per_seed[-1]['distances'], 2)}", flush=True)
    row = {'z': np.unique(hidden).round(4).tolist(), 'per_seed': per_seed,
           **{name: summarize(np.array([s[name] for s in per_seed]))
              for name in ('distance_correlation', 'rank_correlation')},
           'scale': {'deployments': int(data.shape[0]), 'seeds': args.seeds,
                     'cpc_steps': config.cpc.train_steps, 'settings': args.set}}
    record_task(args.out, args.task, row, 'benchmarks/code_geometry.py', sys.argv[1:])
    correlation, ranks = (row[name]['mean'] for name in ('distance_correlation',
                                                         'rank_correlation'))
    print(f"{args.task}: the codes' distances correlate with z's differences at "
          f'{correlation:.2f} (ranks: {ranks:.2f}; z itself: 1)')
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
