"""How predictable must the drift be? COSPA, BOReL-- and Blind as 1D-Goal's schedule turns random.

    .venv/bin/python benchmarks/sigma_sweep.py [--sigmas 0,0.25,0.5,0.75,1] [--seeds 3]
        [--deployments 2000] [--methods cospa,borel,blind]

1D-Goal's goal flips between -1 and 1 from one episode to the next with probability
1 - sigma/2: at sigma = 0 it always flips (the next goal is known from the last), at sigma = 1
it is a fair coin (nothing about the next goal is known before the episode starts). COSPA
forecasts the next episode's code from the last ones, so it should lead while the schedule is
predictable; BOReL-- infers the goal within the episode, so it should lead once it is not
(the paper's sigma figure). One behaviour policy is trained per sigma (it never sees z) and
records the dataset; the methods then train on it and are scored on its held-out deployments.
Each sigma is written to results/sigma_sweep.json as soon as it is done, with the figure
(results/sigma_sweep.png); a sigma already there is kept, so a stopped run resumes.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def run_sigma(sigma: float, methods: tuple[str, ...], seeds: int, deployments: int,
              seed: int) -> dict:
    import jax

    from cospa_core.analysis.stats import summarize
    from cospa_core.deployments import episode_returns
    from cospa_core.tasks.registry import TASKS
    from cospa_core.training.configs import default_config
    from cospa_core.training.generate import generate_deployments
    from cospa_core.training.pipeline import fit_and_evaluate
    base = TASKS['goal1d']
    task = dataclasses.replace(base, schedule=dataclasses.replace(base.schedule, sigma=sigma))
    config = default_config(task, 'fast', seeds=seeds, n_deployments=deployments)
    start = time.perf_counter()
    key = jax.random.key(seed)
    data, _, _ = generate_deployments(task, config, jax.random.fold_in(key, 0), progress=False)
    results, _ = fit_and_evaluate(task, data, config, methods, jax.random.fold_in(key, 1),
                                  progress=False)
    rows = {}
    for name, result in results.items():
        rows[name] = {**summarize(result.open_loop), 'per_seed': result.open_loop.tolist(),
                      'failed_seeds': [s for s, h in enumerate(result.health)
                                       if not h['healthy']]}
        if 'probe_accuracy' in result.diagnostics:
            rows[name]['probe_accuracy'] = result.diagnostics['probe_accuracy']
    return {'methods': rows, 'behaviour': float(np.asarray(episode_returns(data)).mean()),
            'switch_probability': 1.0 - sigma / 2, 'seconds': time.perf_counter() - start}


def plot(table: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from cospa_core.analysis.report import LABELS
    sigmas = sorted(table['sigmas'], key=float)
    fig, ax = plt.subplots(figsize=(6, 4))
    for method in table['methods']:
        mean = np.array([table['sigmas'][s]['methods'][method]['mean'] for s in sigmas])
        ci = np.array([table['sigmas'][s]['methods'][method]['ci95'] for s in sigmas])
        x = np.array(sigmas, float)
        ax.errorbar(x, mean, yerr=ci, capsize=3, marker='o', label=LABELS.get(method, method))
    ax.set(xlabel='sigma (the goal flips with probability 1 - sigma/2)',
           ylabel='final return (mean ± 95% CI)', title='1D-Goal: predictable to random drift')
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--sigmas', default='0,0.25,0.5,0.75,1')
    parser.add_argument('--methods', default='cospa,borel,blind')
    parser.add_argument('--seeds', type=int, default=3)
    parser.add_argument('--deployments', type=int, default=2000,
                        help='recorded per sigma (the fast budget records 10000)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'sigma_sweep.json')
    args = parser.parse_args()
    methods = tuple(args.methods.split(','))
    table = (json.loads(args.out.read_text()) if args.out.exists()
             else {'task': 'goal1d', 'methods': list(methods), 'sigmas': {}})
    if table['methods'] != list(methods):
        raise SystemExit(f'{args.out} holds methods {table["methods"]}; pass --methods '
                         f'{",".join(table["methods"])} or another --out')
    for sigma in args.sigmas.split(','):
        key = f'{float(sigma):g}'
        if key in table['sigmas']:
            print(f'sigma {key}: in {args.out} already, kept')
            continue
        entry = run_sigma(float(sigma), methods, args.seeds, args.deployments, args.seed)
        entry['settings'] = {'seeds': args.seeds, 'deployments': args.deployments}
        table['sigmas'][key] = entry
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(table, indent=1))
        plot(table, args.out.with_suffix('.png'))
        print(f'sigma {key} (flip probability {entry["switch_probability"]:.3f}): ' + ', '.join(
            f'{m} {r["mean"]:.2f} ± {r["ci95"]:.2f}' for m, r in entry['methods'].items())
            + f', behaviour {entry["behaviour"]:.2f} ({entry["seconds"]:.0f} s)', flush=True)


if __name__ == '__main__':
    main()
