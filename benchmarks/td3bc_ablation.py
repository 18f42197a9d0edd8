"""TD3+BC ablations on one task's dataset: the sweeps behind docs/results.md "What mattered".

    .venv/bin/python benchmarks/td3bc_ablation.py --task goal1d --methods blind,oracle \\
        --deployments 1000 "dict()" "dict(critic_action_scale=1.0)" "dict(alpha=0.025)"

Each SPEC is a dict of TD3BCConfig overrides (e.g. hidden=(64, 64), train_steps=100_000,
critic_action_scale=1.0 for the critic fed actions in [-1, 1]). One dataset (behaviour policy +
recording) is shared by every spec; 2 seeds by default. Prints each method's final return per
seed and its learning curve, and writes results/td3bc_ablation_<task>.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from cospa_core.tasks.registry import get_task
from cospa_core.training.configs import default_config
from cospa_core.training.generate import generate_deployments
from cospa_core.training.pipeline import fit_and_evaluate

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('specs', nargs='+', metavar='SPEC', help='TD3BCConfig overrides')
    parser.add_argument('--task', default='goal1d')
    parser.add_argument('--methods', default='blind,oracle')
    parser.add_argument('--deployments', type=int, help="default: the fast budget's")
    parser.add_argument('--seeds', type=int, default=2)
    parser.add_argument('--budget', default='fast')
    args = parser.parse_args()
    task = get_task(args.task)
    overrides = {'seeds': args.seeds}
    if args.deployments:
        overrides['n_deployments'] = args.deployments
    base = default_config(task, args.budget, **overrides)
    deployments, _, _ = generate_deployments(task, base, jax.random.key(1000), progress=False)
    behaviour = float((deployments.reward * deployments.mask).sum(-1).mean())
    print(f'{task.name}: {base.n_deployments} deployments, behaviour return {behaviour:.1f}')
    runs = []
    for spec in args.specs:
        changes = eval(spec, {'__builtins__': {}, 'dict': dict})  # a trusted CLI argument
        config = dataclasses.replace(base, td3bc=dataclasses.replace(base.td3bc, **changes))
        start = time.perf_counter()
        results, _ = fit_and_evaluate(task, deployments, config,
                                      tuple(args.methods.split(',')), jax.random.key(0),
                                      progress=False)
        run = {'spec': spec, 'seconds': time.perf_counter() - start, 'methods': {
            name: {'final': r.open_loop.tolist(), 'curve_steps': r.curve_steps.tolist(),
                   'curve': r.curve_returns.mean(1).tolist()} for name, r in results.items()}}
        runs.append(run)
        print(f'{spec}  ({run["seconds"]:.0f} s)')
        for name, r in run['methods'].items():
            print(f'  {name:7s} final per seed {np.round(r["final"], 1).tolist()}  '
                  f'curve {np.round(r["curve"], 1).tolist()}', flush=True)
    out = ROOT / 'results' / f'td3bc_ablation_{task.name}.json'
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({'task': task.name, 'n_deployments': base.n_deployments,
                               'behaviour_return': behaviour, 'runs': runs}, indent=1))
    print(f'wrote {out}')


if __name__ == '__main__':
    main()
