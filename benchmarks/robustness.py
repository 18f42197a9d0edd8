"""Does any seed fail? Every method and seed against the behaviour policy that recorded the data.

    .venv/bin/python benchmarks/robustness.py [--seeds 5] [--tasks goal1d,goal2d,wind2d]
        [--phases fixed,random] [--budget fast] [--methods cospa,blind,oracle]
        [--set td3bc.layer_norm=True] [--set policy_code=predicted]

On a robot's archive no return can be measured, so a seed that ends below the behaviour policy
that recorded the data must be caught by training's own diagnostics. Per task and schedule
phase (fixed: every deployment starts at phase 0, as in the paper; random: a phase drawn per
deployment), one dataset trains COSPA, Blind and Oracle; a seed counts as failed when it ends
more than 10% below the behaviour policy's return (with its noise, as recorded), or when
training flagged it (it then keeps no checkpoint). Writes results/robustness.json.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import shlex
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MARGIN = 0.10  # a seed may end at most this fraction of |behaviour return| below it


def of_kind(current: object, value: object) -> bool:
    """Whether `value` can replace a setting now at `current`: a flag by a flag, a count by an
    int, a float by a number; other settings (strings, tuples, None) are left to the config."""
    if isinstance(current, bool):
        return isinstance(value, bool)
    if isinstance(current, int):
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(current, float):
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    return True


def overridden(config, settings: list[str]):
    """`config` with `section.field=value` or `field=value` settings applied (values as Python
    literals, or else strings). A setting that names no field, or a value the configuration
    refuses, is a ValueError that says which."""
    for setting in settings:
        path, sep, text = setting.partition('=')
        if not sep:
            raise ValueError(f'--set {setting!r}: expected [SECTION.]FIELD=VALUE')
        try:
            value = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            value = text
        *section, name = path.split('.')
        if len(section) > 1:
            raise ValueError(f'--set {setting!r}: expected [SECTION.]FIELD=VALUE')
        target = getattr(config, section[0], None) if section else config
        if not dataclasses.is_dataclass(target) or name not in {
                f.name for f in dataclasses.fields(target)}:
            raise ValueError(f'--set {setting!r}: {path!r} is not a setting of PipelineConfig')
        current = getattr(target, name)
        if not of_kind(current, value):
            kind = {bool: 'True or False', int: 'a whole number'}.get(type(current), 'a number')
            raise ValueError(f'--set {setting!r}: {path} takes {kind}, not {value!r}')
        try:
            part = dataclasses.replace(target, **{name: value})
        except (TypeError, ValueError) as error:
            raise ValueError(f'--set {setting!r}: {error}') from None
        config = part if not section else dataclasses.replace(config, **{section[0]: part})
    return config


def run(task_name: str, random_phase: bool, seeds: int, budget: str, seed: int,
        settings: list[str], method_names: tuple[str, ...] = ('cospa', 'blind', 'oracle')
        ) -> dict:
    import jax

    from cospa_core.deployments import episode_returns
    from cospa_core.tasks.registry import get_task
    from cospa_core.training.configs import default_config
    from cospa_core.training.generate import generate_deployments
    from cospa_core.training.pipeline import fit_and_evaluate
    task = get_task(task_name)
    config = overridden(default_config(task, budget, seeds=seeds, random_phase=random_phase),
                        settings)
    start = time.perf_counter()
    key = jax.random.key(seed)
    deployments, _, _ = generate_deployments(task, config, jax.random.fold_in(key, 0),
                                             progress=False)
    behaviour = float(np.asarray(episode_returns(deployments)).mean())
    threshold = behaviour - MARGIN * abs(behaviour)
    results, _ = fit_and_evaluate(task, deployments, config, method_names,
                                  jax.random.fold_in(key, 1), progress=False)
    methods = {}
    for name, result in results.items():
        flagged = [s for s, h in enumerate(result.health) if not h['healthy']]
        below = [s for s, r in enumerate(result.open_loop) if r < threshold]
        methods[name] = {'per_seed': result.open_loop.tolist(), 'flagged_seeds': flagged,
                         'below_behaviour_seeds': below,
                         'undetected_failures': sorted(set(below) - set(flagged)),
                         'reasons': {s: result.health[s]['reasons'] for s in flagged}}
    return {'behaviour': behaviour, 'threshold': threshold, 'methods': methods,
            'ok': not any(m['flagged_seeds'] or m['below_behaviour_seeds']
                          for m in methods.values()),
            'seconds': time.perf_counter() - start}


def quoted_command(script: str, argv: list[str]) -> str:
    """`script argv` less its --out, quoted so that it runs as written in a shell."""
    kept = [a for i, a in enumerate(argv)
            if a != '--out' and not a.startswith('--out=') and (i == 0 or argv[i - 1] != '--out')]
    return shlex.join([script, *kept])


def record_task(out: Path, name: str, result: dict, script: str, argv: list[str]) -> None:
    """Write `result` as task `name` of the JSON at `out`, keeping the tasks already there
    (a benchmark resumes task by task), with the command that ran it (less its --out), quoted
    so that it runs as written in a shell."""
    results = json.loads(out.read_text()) if out.exists() else {'tasks': {}}
    results['tasks'][name] = result
    results['command'] = quoted_command(script, argv)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1))


def check_settings(parser: argparse.ArgumentParser, settings: list[str]) -> None:
    """Exit with the parser's one-line usage error where a --set is not a valid setting."""
    from cospa_core.training.configs import default_config
    try:
        overridden(default_config('goal1d'), settings)
    except ValueError as error:
        parser.error(str(error))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--tasks', default='goal1d,goal2d,wind2d')
    parser.add_argument('--phases', default='fixed,random')
    parser.add_argument('--seeds', type=int, default=5)
    parser.add_argument('--budget', default='fast', choices=('fast', 'paper', 'tiny'))
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--methods', default='cospa,blind,oracle')
    parser.add_argument('--set', action='append', default=[], metavar='[SECTION.]FIELD=VALUE',
                        help='override a setting, e.g. td3bc.layer_norm=True or '
                             'policy_code=predicted')
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'robustness.json')
    args = parser.parse_args()
    check_settings(parser, args.set)
    results = json.loads(args.out.read_text()) if args.out.exists() else {'tasks': {}}
    for task in args.tasks.split(','):
        for phase in args.phases.split(','):
            entry = run(task, phase == 'random', args.seeds, args.budget, args.seed, args.set,
                        tuple(args.methods.split(',')))
            entry['settings'] = args.set
            results['tasks'].setdefault(task, {})[phase] = entry
            results['margin'] = MARGIN
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=1))
            print(f'{task} {phase}: behaviour {entry["behaviour"]:.2f}, ' + ', '.join(
                f'{m} {np.round(e["per_seed"], 1).tolist()} flagged {e["flagged_seeds"]} '
                f'below {e["below_behaviour_seeds"]}' for m, e in entry['methods'].items())
                + f' ({entry["seconds"]:.0f} s)', flush=True)


if __name__ == '__main__':
    main()
