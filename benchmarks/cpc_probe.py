"""How many CPC updates does a legged robot's code need? The probe of the code against z.

    .venv/bin/python benchmarks/cpc_probe.py [--task ant_weight] [--steps 3000,30000]
        [--seeds 3] [--set cpc.steps_per_episode=32]

On the archive benchmarks/paper_table_mujoco.py records (its --work folder; recorded here with
the shipped behaviour policy when absent), CPC and the predictor train as COSPA's fit does
(cospa_core.training.cospa_fit.fit_cospa, every seed in one vmapped program) at each CPC
budget, on the first 80% of the deployments. The linear probe (per-dimension standardisation,
disjoint deployments) classifies z from the codes of the other 20%. No TD3+BC: this measures
the code alone, at a fraction of a table's cost. Writes results/cpc_probe.json.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from paper_table_mujoco import ROOT, deployments
from robustness import check_settings, overridden


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--task', default='ant_weight')
    parser.add_argument('--steps', default='3000,30000', help='CPC updates, one budget each')
    parser.add_argument('--seeds', type=int, default=3)
    parser.add_argument('--deployments', type=int, default=100)
    parser.add_argument('--set', action='append', default=[], metavar='SECTION.FIELD=VALUE',
                        help='a config override, e.g. cpc.steps_per_episode=32')
    parser.add_argument('--work', type=Path, default=ROOT / 'runs' / 'paper_table_mujoco')
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'cpc_probe.json')
    args = parser.parse_args()
    check_settings(parser, args.set)
    import jax

    from cospa_core.tasks.registry import get_task
    from cospa_core.training.configs import default_config
    from cospa_core.training.cospa_fit import fit_cospa
    from cospa_core.training.pipeline import split
    from cospa_ros.shipped import behaviour_policy
    task = get_task(args.task)
    checkpoint = behaviour_policy(task.name)
    if checkpoint is None:
        parser.error(f'no shipped behaviour policy for {task.name}: run '
                     'benchmarks/paper_table_mujoco.py for it first')
    work = args.work / task.name
    work.mkdir(parents=True, exist_ok=True)
    data = deployments(task, checkpoint, args.deployments, work, progress=True)
    train, held = split(data, default_config(task).train_fraction)
    results = json.loads(args.out.read_text()) if args.out.exists() else {}
    rows = results.setdefault(task.name, {})
    for steps in (int(s) for s in args.steps.split(',')):
        config = overridden(default_config(task, 'fast', seeds=args.seeds), args.set)
        config = dataclasses.replace(config, cpc=dataclasses.replace(config.cpc,
                                                                     train_steps=steps))
        start = time.perf_counter()
        _, _, report, _ = fit_cospa(task, train, held, config, jax.random.key(0), progress=True)
        name = ','.join([str(steps), *args.set])
        rows[name] = {'cpc_steps': steps, 'settings': args.set, 'seeds': args.seeds,
                      'probe_accuracy': report['probe_accuracy'],
                      'cpc_accuracy_held_out': report['cpc_accuracy_held_out'],
                      'seconds': time.perf_counter() - start}
        probe = report['probe_accuracy']
        print(f'{task.name} CPC {steps} updates {" ".join(args.set)}: probe '
              f'{probe["mean"]:.3f} ± {probe["ci95"]:.3f} ({args.seeds} seeds), held-out CPC '
              f'accuracy {report["cpc_accuracy_held_out"]["mean"]:.3f}, '
              f'{rows[name]["seconds"]:.0f} s', flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
