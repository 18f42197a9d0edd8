"""The paper's legged table: COSPA, Blind and Oracle on Ant-Weight, Ant-Leg and Barkour-Weight,
and on our wear tasks, ant_wear and barkour_wear (`--tasks barkour_wear --seeds 3`).

    .venv/bin/python benchmarks/paper_table_mujoco.py [--tasks ant_weight,ant_leg,barkour_weight]
        [--seeds 5,3,3] [--deployments 100] [--work runs/paper_table_mujoco]
        [--behaviour TASK=DIR] [--set policy_learner=iql]

Per task, in stages, each kept in --work so that a rerun resumes where the last one stopped:
1. the behaviour policy, blind to z: the one shipped for the task (policies/TASK: the Ants'
   SAC policy, Barkour's gait as a network), or the checkpoint given by --behaviour TASK=DIR;
   for a task with neither, trained here (SAC's `fast` budget, resumable; or the gait);
2. --deployments deployments recorded with it and its exploration noise, in MuJoCo in
   process (cospa_core/sim/rollout.py), z on the task's schedule;
3. every method, seed by seed: trained on the first 80% of the deployments (the `fast`
   budget of configs.default_config) and scored on the rest in MuJoCo, from episode N_c on,
   open loop and, for COSPA, closed loop; COSPA's linear probe of its codes against z.
   --out is rewritten after each seed and keeps each seed's figures (`seed_runs`), so a fresh
   machine that records the same archive (the same behaviour return per episode) at the same
   budgets resumes after the seeds --out holds.
Prints the table beside the paper's figures and writes results/paper_table_mujoco.json in the
shape of the low-dimensional table (its "scale" entry says what ran, beside the paper's).
"""
from __future__ import annotations

import argparse
import filecmp
import json
import shutil
import time
from pathlib import Path

import numpy as np
from robustness import check_settings, overridden

ROOT = Path(__file__).resolve().parent.parent
METHODS = ('cospa', 'blind', 'oracle')
DEFAULT_SEEDS = {'ant_weight': 5, 'ant_wear': 5}   # 3 on every other task
PAPER_SCALE = ('the paper: behaviour policies trained to convergence, 100 deployments of 20 x '
               '1000 steps (Ant) per archive, CPC 300k and TD3+BC 2M updates, 5 seeds')


def behaviour(task, work: Path, given: Path | None, progress: bool) -> Path:
    """Stage 1: the behaviour checkpoint of the task (trained once, or copied from `given`,
    then reused; the archive of stage 2 is only valid for the policy that recorded it)."""
    from cospa_core.behaviour.train import save_trained_behaviour, train_task_behaviour
    from cospa_core.training.configs import default_config
    path = work / 'behaviour'
    if given is not None:  # main checked it is a behaviour checkpoint of the task
        if not path.exists():
            shutil.copytree(given, path)
        elif not filecmp.cmp(given / 'checkpoint.json', path / 'checkpoint.json', shallow=False):
            raise SystemExit(f'{work} was recorded with another behaviour policy than {given}: '
                             'give a new --work')
    if (path / 'checkpoint.json').exists():
        return path
    trained = train_task_behaviour(task, default_config(task), 'fast',
                                   state_dir=work / 'behaviour_training', save_every=500_000,
                                   progress=progress)
    save_trained_behaviour(path, task, default_config(task), trained)
    return path


def deployments(task, checkpoint: Path, n: int, work: Path, progress: bool):
    """Stage 2: n deployments recorded with the behaviour policy and its noise."""
    import jax

    from cospa_core.deployments import Deployments
    from cospa_core.policy.deployed import load_policy
    from cospa_core.sim.rollout import play_episodes, to_deployments
    from cospa_core.tasks.schedules import sample_hidden_parameters
    path = work / f'deployments_{n}.npz'
    if not path.exists():
        policy = load_policy(checkpoint, task, noise_seed=1)
        hidden = np.asarray(sample_hidden_parameters(
            jax.random.key(1), task.schedule, n, task.episodes_per_deployment))
        played = play_episodes(task, policy.act_batch, hidden.ravel(), n_envs=40, seed=1,
                               progress=progress)
        np.savez(path.with_suffix('.tmp.npz'), **to_deployments(played, task)._asdict())
        path.with_suffix('.tmp.npz').rename(path)
    with np.load(path) as data:
        return Deployments(*(data[name] for name in Deployments._fields))


def shown(checkpoint: Path | None) -> str:
    """The behaviour checkpoint as the table records it: relative to the repository if in it."""
    if checkpoint is None:
        return 'trained in stage 1'
    checkpoint = checkpoint.resolve()
    return str(checkpoint.relative_to(ROOT) if checkpoint.is_relative_to(ROOT) else checkpoint)


def method_seed(task, data, method: str, seed: int, work: Path, stored: list[dict],
                progress: bool, settings: tuple[str, ...] = ()) -> dict:
    """Stage 3: one seed of one method, trained and scored (kept as JSON in --work, apart per
    configuration, so that neither `settings` nor a changed default reuses another's seeds;
    `stored` holds the seeds --out already has from a run at the same scale, e.g. on another
    machine)."""
    import hashlib

    import jax

    from cospa_core.training.configs import default_config
    from cospa_core.training.pipeline import fit_and_evaluate
    config = overridden(default_config(task, 'fast', seeds=1), list(settings))
    tag = hashlib.sha256(repr(config).encode()).hexdigest()[:8]
    path = work / f'{method}_seed{seed}-{tag}.json'
    if not path.exists() and seed < len(stored):
        path.write_text(json.dumps(stored[seed]))
    if path.exists():
        return json.loads(path.read_text())
    start = time.perf_counter()
    results, _ = fit_and_evaluate(task, data, config, (method,), jax.random.key(seed),
                                  progress=progress)
    result = results[method]
    probe = result.diagnostics.get('probe_accuracy')
    entry = {'return': float(result.open_loop[0]),
             'closed_loop': None if result.closed_loop is None else float(result.closed_loop[0]),
             'probe_accuracy': None if probe is None else probe['mean'],
             'healthy': bool(result.health[0]['healthy']), 'seconds': time.perf_counter() - start}
    path.write_text(json.dumps(entry))
    return entry


def summary(entries: list[dict]) -> dict:
    """A method's row, in the low-dimensional tables' shape (per_seed: the returns;
    failed_seeds: those training flagged), plus `seed_runs`: each seed's record, to resume."""
    from cospa_core.analysis.stats import summarize
    returns = [e['return'] for e in entries]
    row = {**summarize(np.array(returns)), 'per_seed': returns,
           'seconds': float(sum(e['seconds'] for e in entries)),
           'failed_seeds': [s for s, e in enumerate(entries) if not e['healthy']],
           'seed_runs': entries}
    if entries[0]['closed_loop'] is not None:
        row['closed_loop'] = summarize(np.array([e['closed_loop'] for e in entries]))
    if entries[0]['probe_accuracy'] is not None:
        row['probe_accuracy'] = summarize(np.array([e['probe_accuracy'] for e in entries]))
    return row


def table_lines(table: dict) -> list[str]:
    from cospa_core.analysis.report import paper_results
    paper = paper_results()
    lines = ['| task | method | this run (mean ± 95% CI) | IQM | seeds | closed loop | probe | '
             'paper | paper probe |', '|---|---|---|---|---|---|---|---|---|']
    for task_name, methods in table['tasks'].items():
        for method, row in methods.items():
            ref = paper['final_reward'].get(task_name, {}).get(method)  # none on a new task
            probe_ref = paper['linear_probe_accuracy'].get(task_name, {}).get(method)
            closed = row.get('closed_loop')
            probe = row.get('probe_accuracy')
            lines.append(
                f'| {task_name} | {method} | {row["mean"]:.2f} ± {row["ci95"]:.2f} | '
                f'{row["iqm"]:.2f} | {row["seeds"]} | '
                + (f'{closed["mean"]:.2f} ± {closed["ci95"]:.2f}' if closed else '') + ' | '
                + (f'{probe["mean"]:.3f}' if probe else '') + ' | '
                + (f'{ref[0]:g} ± {ref[1]:g}' if ref else '') + ' | '
                + (f'{probe_ref[0]:.3f}' if probe_ref else '') + ' |')
    return lines


def diagnostic_arguments(parser: argparse.ArgumentParser, out: str) -> None:
    """The arguments of a diagnostic that trains on one task of this table's archive."""
    parser.add_argument('--task', default='barkour_wear')
    parser.add_argument('--seeds', type=int, default=3)
    parser.add_argument('--deployments', type=int, default=100)
    parser.add_argument('--work', type=Path, default=ROOT / 'runs' / 'paper_table_mujoco',
                        help="the legged table's --work: its archive is reused")
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / out)
    parser.add_argument('--set', action='append', default=[], metavar='[SECTION.]FIELD=VALUE',
                        help='override a setting (a Python literal), e.g. td3bc.alpha=2.5')
    parser.add_argument('--quiet', action='store_true')


def table_archive(parser: argparse.ArgumentParser, args: argparse.Namespace):
    """(task, its archive, its one-seed config) for a diagnostic's --task on this table's --work
    (recorded there if missing); a usage error for a task that is not legged."""
    from cospa_core.tasks.registry import get_task
    from cospa_core.training.configs import default_config
    from cospa_core.training.generate import has_jax_dynamics
    from cospa_ros.shipped import behaviour_policy
    check_settings(parser, args.set)
    try:
        task = get_task(args.task)
    except ValueError as error:
        parser.error(f'--task {args.task}: {error}')
    if has_jax_dynamics(task):
        parser.error(f'--task {args.task}: not a legged task; this table has archives of '
                     'ant_weight, ant_leg, ant_wear, barkour_weight and barkour_wear')
    work = args.work / args.task
    work.mkdir(parents=True, exist_ok=True)
    checkpoint = behaviour(task, work, behaviour_policy(args.task), not args.quiet)
    data = deployments(task, checkpoint, args.deployments, work, not args.quiet)
    return task, data, overridden(default_config(task, 'fast', seeds=1), args.set)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--tasks', default='ant_weight,ant_leg,barkour_weight')
    parser.add_argument('--seeds',
                        help='seeds per task, in --tasks order, or one count for every task '
                             '(default: the issue\'s, 5 on the Ants\' payload and wear tasks, '
                             '3 on the others)')
    parser.add_argument('--deployments', type=int, default=100)
    parser.add_argument('--methods', default=','.join(METHODS),
                        help='also vrnn, borel, contrabar: the baselines (added to a task\'s row '
                             'of --out, its other methods kept)')
    parser.add_argument('--behaviour', action='append', default=[], metavar='TASK=DIR',
                        help='record TASK\'s archive with this behaviour checkpoint instead '
                             'of the one shipped for it in policies/TASK (e.g. one of '
                             'benchmarks/behaviour_mujoco.py\'s runs)')
    parser.add_argument('--work', type=Path, default=ROOT / 'runs' / 'paper_table_mujoco')
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'paper_table_mujoco.json')
    parser.add_argument('--set', action='append', default=[], metavar='[SECTION.]FIELD=VALUE',
                        help='override a setting of every method (a Python literal), e.g. '
                             "policy_learner=iql; the table's scale records them")
    parser.add_argument('--quiet', action='store_true')
    args = parser.parse_args()
    check_settings(parser, args.set)

    from cospa_core.tasks.registry import get_task
    from cospa_core.training.configs import default_config
    tasks = args.tasks.split(',')
    seeds = ([DEFAULT_SEEDS.get(name, 3) for name in tasks] if args.seeds is None
             else [int(s) for s in args.seeds.split(',')])
    if len(seeds) == 1:
        seeds *= len(tasks)
    if len(seeds) != len(tasks):
        parser.error(f'--seeds gives {len(seeds)} counts for {len(tasks)} tasks')
    given = {name: Path(d) for name, d in (b.split('=', 1) for b in args.behaviour)}
    if set(given) - set(tasks):
        parser.error(f'--behaviour names {sorted(set(given) - set(tasks))}, not in --tasks')
    from cospa_ros.shipped import behaviour_policy
    for name in tasks:
        if name not in given and (shipped := behaviour_policy(name)) is not None:
            given[name] = shipped
    from cospa_core.policy.checkpoint import CheckpointError
    from cospa_core.policy.deployed import load_policy
    for name, path in given.items():
        try:
            if load_policy(path, get_task(name)).method != 'behaviour':
                parser.error(f'--behaviour {name}={path}: not a behaviour policy')
        except CheckpointError as error:
            parser.error(f'--behaviour {name}={path}: {error}')
    table = json.loads(args.out.read_text()) if args.out.exists() else {}
    table.setdefault('tasks', {})
    table.setdefault('scale', {})
    for task_name, n_seeds in zip(tasks, seeds, strict=True):
        task = get_task(task_name)
        work = args.work / task_name
        work.mkdir(parents=True, exist_ok=True)
        start = time.perf_counter()
        checkpoint = behaviour(task, work, given.get(task_name), not args.quiet)
        data = deployments(task, checkpoint, args.deployments, work, not args.quiet)
        behaviour_return = float(np.where(data.mask, data.reward, 0).sum(-1).mean())
        print(f'{task_name}: {data.shape[0]} deployments, behaviour return '
              f'{behaviour_return:.1f} per episode, '
              f'{data.mask.mean():.0%} of steps before a fall', flush=True)
        config = overridden(default_config(task, 'fast'), args.set)
        scale = {
            'deployments': int(data.shape[0]), 'episodes': int(data.shape[1]),
            'horizon': int(data.shape[2]), 'seeds': n_seeds,
            'cpc_steps': config.cpc.train_steps, 'td3bc_steps': config.td3bc.train_steps,
            'td3bc_alpha': config.td3bc.alpha,
            'predictor_steps': config.predictor.train_steps,
            'behaviour_return': behaviour_return,
            'behaviour_checkpoint': shown(given.get(task_name)),
            'paper': PAPER_SCALE,
            **({'settings': args.set, 'policy_learner': config.policy_learner,
                'policy_steps': config.policy.train_steps} if args.set else {})}
        # The same archive (its behaviour return) and budgets: --out's seeds count as done
        # (--work is per machine).
        same_run = all(table['scale'].get(task_name, {}).get(key) == value
                       for key, value in scale.items()
                       if key not in ('seeds', 'behaviour_checkpoint', 'paper'))
        rows = table['tasks'].setdefault(task_name, {})
        methods = args.methods.split(',')
        stored = {m: rows.get(m, {}).get('seed_runs', []) if same_run else [] for m in methods}
        entries: dict[str, list[dict]] = {m: [] for m in methods}
        for seed in range(n_seeds):  # seed by seed: a run stopped early leaves whole seeds
            for method in methods:
                entries[method].append(method_seed(task, data, method, seed, work,
                                                   stored[method], not args.quiet,
                                                   tuple(args.set)))
                rows[method] = summary(entries[method])
            table['scale'][task_name] = {**scale, 'seeds': seed + 1,
                                         'seconds_this_run': time.perf_counter() - start}
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(table, indent=1))
            print('\n'.join(table_lines({'tasks': {task_name: {
                m: rows[m] for m in methods}}})[2:]), flush=True)
    print('\n'.join(table_lines(table)))
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
