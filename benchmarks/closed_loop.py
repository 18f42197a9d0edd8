"""The closed loop as a robot sees it: does COSPA keep its gain when fed its own episodes?

    .venv/bin/python benchmarks/closed_loop.py [--seeds 5] [--tasks goal1d,goal2d,wind2d]
        [--budget fast] [--policy-deployments 0.5] [--rounds 1] [--no-reencoded]
        [--set policy_code=predicted]

Per task, in one run:
1. the behaviour policy records the dataset (as `cospa bags generate`); COSPA and Blind train
   on it (round 1) and are scored on its held-out deployments: `cospa_open` (the behaviour
   policy's episodes as context) and `cospa_closed` (the policy's own episodes);
2. the first healthy COSPA seed is deployed, as on a robot, on new deployments of the same
   schedule, its first episodes forecast from padded windows (as the policy node does), and
   its own deployments are recorded;
3. COSPA retrains on both archives together (round 2, as `cospa train --bags A --bags B`) and
   is scored in the closed loop on the same held-out deployments: `cospa_closed_retrained`.
   With `--rounds R` steps 2 and 3 repeat R times, each deploying the latest policy and
   retraining on every archive so far; `cospa_closed_retrained` is the last round's;
4. beside it, CPC and the predictor retrain on both archives but TD3+BC on the behaviour
   archive alone (`pipeline.fit(..., policy_from=(0,))`): `cospa_closed_reencoded`. The
   encoder learns the policy's own episodes; the policy still imitates the behaviour policy.

The retained gain is (cospa_closed_retrained - blind) / (cospa_open - blind); it is null
(undefined) where COSPA's open loop is not above Blind, since there is no gain to keep. Writes
results/closed_loop.json: {"tasks": {task: {method: {"mean", "ci95", "seeds", ...}}}}.
"""
from __future__ import annotations

import argparse
import json
import shlex
import time
from pathlib import Path

import numpy as np
from robustness import check_settings, overridden

ROOT = Path(__file__).resolve().parent.parent


def retained_gains(methods: dict) -> dict[str, float | None]:
    """(closed loop - Blind) / (open loop - Blind), before and after retraining; None where
    COSPA's open loop is not above Blind."""
    blind = methods['blind']['mean']
    open_gain = methods['cospa_open']['mean'] - blind
    return {name: (methods[key]['mean'] - blind) / open_gain if open_gain > 0 else None
            for name, key in (('closed', 'cospa_closed'),
                              ('closed_retrained', 'cospa_closed_retrained'),
                              ('closed_reencoded', 'cospa_closed_reencoded'))
            if key in methods}


def run_task(task_name: str, seeds: int, budget: str, policy_fraction: float,
             seed: int, settings: list[str], retrain_rounds: int = 1,
             with_reencoded: bool = True) -> dict:
    import jax

    from cospa_core.analysis.stats import summarize
    from cospa_core.deployments import episode_returns
    from cospa_core.tasks.registry import get_task
    from cospa_core.tasks.schedules import sample_hidden_parameters
    from cospa_core.training.configs import default_config
    from cospa_core.training.evaluate import evaluate, play_closed_loop
    from cospa_core.training.generate import generate_deployments
    from cospa_core.training.pipeline import fit, fit_and_evaluate
    task = get_task(task_name)
    config = overridden(default_config(task, budget, seeds=seeds), settings)
    key = jax.random.key(seed)
    start = time.perf_counter()
    deployments, _, _ = generate_deployments(task, config, jax.random.fold_in(key, 0),
                                             progress=False)
    behaviour_return = float(np.asarray(episode_returns(deployments)).mean())
    round1, held = fit_and_evaluate(task, deployments, config, ('cospa', 'blind'),
                                    jax.random.fold_in(key, 1), progress=False)
    cospa = round1['cospa']
    n_policy = max(10, int(policy_fraction * deployments.shape[0]))
    archives, policy, rounds = [deployments], cospa, []
    for r in range(retrain_rounds):
        # Round 1 keeps the keys of the runs recorded before --rounds existed.
        round_key = key if r == 0 else jax.random.fold_in(key, 100 + r)
        deployed = policy.healthy_seeds[0] if policy.healthy_seeds else 0
        hidden = np.asarray(sample_hidden_parameters(
            jax.random.fold_in(round_key, 2), task.schedule, n_policy,
            task.episodes_per_deployment, config.random_phase))
        one_seed = jax.tree.map(lambda x, s=slice(deployed, deployed + 1): np.asarray(x)[s],
                                policy.policy)
        recorded = play_closed_loop(task, config, one_seed, hidden,
                                    jax.random.fold_in(round_key, 3))
        archives.append(type(recorded)(*(np.asarray(x)[0] for x in recorded)))
        fitted, _ = fit(task, archives, config, ('cospa',), jax.random.fold_in(round_key, 4),
                        progress=False, curves=False)
        policy = evaluate(task, config, fitted['cospa'], held, jax.random.fold_in(round_key, 5))
        rounds.append({'deployed_seed': deployed,
                       'policy_recorded_return': float(np.asarray(
                           episode_returns(archives[-1])).mean()),
                       'closed_loop': float(policy.closed_loop.mean()),
                       'open_loop': float(policy.open_loop.mean())})
    retrained = policy if rounds else None
    reencoded = None
    if with_reencoded and rounds:
        reencoded_fit, _ = fit(task, archives[:2], config, ('cospa',),
                               jax.random.fold_in(key, 4), progress=False, curves=False,
                               policy_from=(0,))
        reencoded = evaluate(task, config, reencoded_fit['cospa'], held,
                             jax.random.fold_in(key, 5))

    def entry(values: np.ndarray, result) -> dict:
        return {**summarize(values), 'per_seed': np.asarray(values).tolist(),
                'failed_seeds': [s for s, h in enumerate(result.health) if not h['healthy']]}

    methods = {'cospa_open': entry(cospa.open_loop, cospa),
               'cospa_closed': entry(cospa.closed_loop, cospa),
               'blind': entry(round1['blind'].open_loop, round1['blind'])}
    if retrained is not None:
        methods['cospa_closed_retrained'] = entry(retrained.closed_loop, retrained)
        methods['cospa_open_retrained'] = entry(retrained.open_loop, retrained)
    if reencoded is not None:
        methods['cospa_closed_reencoded'] = entry(reencoded.closed_loop, reencoded)
        methods['cospa_open_reencoded'] = entry(reencoded.open_loop, reencoded)
    return {**methods, 'behaviour': {'mean': behaviour_return},
            'retained_gain': retained_gains(methods), 'rounds': rounds,
            'deployed_seed': rounds[0]['deployed_seed'] if rounds else None,
            'policy_deployments': n_policy if rounds else 0,
            'behaviour_deployments': int(deployments.shape[0]),
            'policy_recorded_return': rounds[0]['policy_recorded_return'] if rounds else None,
            'seconds': time.perf_counter() - start}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--tasks', default='goal1d,goal2d,wind2d')
    parser.add_argument('--seeds', type=int, default=5)
    parser.add_argument('--budget', default='fast', choices=('fast', 'paper', 'tiny'))
    parser.add_argument('--policy-deployments', type=float, default=0.5,
                        help='deployments the policy records, as a fraction of the '
                             "behaviour archive's. Default: %(default)s")
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--rounds', type=int, default=1,
                        help='retraining rounds: each deploys the latest policy, records its '
                             'deployments and retrains on every archive so far; '
                             'cospa_closed_retrained is the last (0: none, the first '
                             'deployment alone). Default: %(default)s')
    parser.add_argument('--reencoded', action=argparse.BooleanOptionalAction, default=True,
                        help='also train the re-encoded variant (step 4). Default: on')
    parser.add_argument('--set', action='append', default=[], metavar='[SECTION.]FIELD=VALUE',
                        help='override a setting, as in robustness.py')
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'closed_loop.json')
    args = parser.parse_args()
    check_settings(parser, args.set)
    results = json.loads(args.out.read_text()) if args.out.exists() else {'tasks': {}}
    for name in args.tasks.split(','):
        task = run_task(name, args.seeds, args.budget, args.policy_deployments, args.seed,
                        args.set, args.rounds, args.reencoded)
        task['settings'] = args.set
        results['tasks'][name] = task
        results['command'] = shlex.join(
            ['benchmarks/closed_loop.py']
            + [a for k, v in vars(args).items() if k not in ('out', 'set', 'reencoded')
               for a in (f'--{k.replace("_", "-")}', str(v))]
            + ([] if args.reencoded else ['--no-reencoded'])
            + [a for s in args.set for a in ('--set', s)])
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=1))
        gains = ', '.join(f'{k} ' + ('undefined (COSPA open <= Blind)' if g is None else
                                     f'{g:.2f}') for k, g in task['retained_gain'].items())
        print(f'{name}: ' + ', '.join(f'{m} {task[m]["mean"]:.2f} ± {task[m]["ci95"]:.2f}'
                                      for m in ('cospa_open', 'cospa_closed',
                                                'cospa_closed_retrained',
                                                'cospa_closed_reencoded', 'blind') if m in task)
              + f'; behaviour {task["behaviour"]["mean"]:.2f}; retained gain {gains} '
              f'({task["seconds"]:.0f} s)', flush=True)


if __name__ == '__main__':
    main()
