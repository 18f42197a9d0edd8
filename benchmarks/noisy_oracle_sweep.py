"""How good must an inferred z be? The Oracle given a z that is right with probability p.

    .venv/bin/python benchmarks/noisy_oracle_sweep.py [--task goal2d] [--ps 0.2,0.5,0.84,1]
        [--seeds 5] [--budget fast]

The paper's noisy-Oracle experiment: per episode, the true z is replaced by a uniform draw from
the schedule's values so that P(z~ = z) = p (p = 1 is the Oracle; p = 1/|support| is no
information). One dataset is shared by every p; Blind is trained beside them as the floor.
Where COSPA's return falls on this curve says how much of z its code carries in effect. Writes
results/noisy_oracle_sweep.json and .png.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--task', default='goal2d')
    parser.add_argument('--ps', default='0.2,0.5,0.84,1')
    parser.add_argument('--seeds', type=int, default=5)
    parser.add_argument('--budget', default='fast', choices=('fast', 'paper', 'tiny'))
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'noisy_oracle_sweep.json')
    args = parser.parse_args()
    import jax
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from cospa_core.analysis.stats import summarize
    from cospa_core.tasks.registry import get_task
    from cospa_core.training.configs import default_config
    from cospa_core.training.generate import generate_deployments
    from cospa_core.training.pipeline import fit_and_evaluate
    task = get_task(args.task)
    config = default_config(task, args.budget, seeds=args.seeds)
    key = jax.random.key(args.seed)
    start = time.perf_counter()
    data, _, _ = generate_deployments(task, config, jax.random.fold_in(key, 0), progress=False)
    blind, _ = fit_and_evaluate(task, data, config, ('blind',), jax.random.fold_in(key, 1),
                                progress=False)
    table = {'task': task.name, 'blind': summarize(blind['blind'].open_loop), 'p': {}}
    for p in (float(x) for x in args.ps.split(',')):
        results, _ = fit_and_evaluate(task, data, dataclasses.replace(config, noisy_oracle_p=p),
                                      ('noisy_oracle',), jax.random.fold_in(key, 1),
                                      progress=False)
        table['p'][f'{p:g}'] = summarize(results['noisy_oracle'].open_loop)
        print(f'p {p:g}: {table["p"][f"{p:g}"]["mean"]:.2f} ± {table["p"][f"{p:g}"]["ci95"]:.2f}'
              f' (Blind {table["blind"]["mean"]:.2f})', flush=True)
    table['seconds'] = time.perf_counter() - start
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(table, indent=1))
    ps = sorted(table['p'], key=float)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.errorbar([float(p) for p in ps], [table['p'][p]['mean'] for p in ps],
                yerr=[table['p'][p]['ci95'] for p in ps], marker='o', capsize=3,
                label='noisy Oracle')
    ax.axhline(table['blind']['mean'], color='k', ls='--', label='Blind')
    ax.set(xlabel='P(z~ = z)', ylabel='final return', title=f'{task.name}: noisy Oracle')
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out.with_suffix('.png'), dpi=120)
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
