"""The paper's low-dimensional table: COSPA, Blind and Oracle on 1D-Goal, 2D-Goal and 2D-Wind.

    .venv/bin/python benchmarks/paper_table_lowdim.py [--seeds 5] [--tasks goal1d,goal2d,wind2d]

Per task, one dataset (behaviour policy + recording) is shared by every method and seed, as in
the paper. Methods then train in two worker processes, one per core (COSPA in one, Blind and
Oracle in the other: cospa_core/training/parallel.py, as `cospa train` trains), each with all
its seeds in one vmapped program. Every number printed is measured in this run. Writes
results/paper_table_lowdim.json and results/paper_table_lowdim.md.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import tempfile
import time
import traceback
from functools import partial
from pathlib import Path

import numpy as np
from robustness import check_settings, overridden

ROOT = Path(__file__).resolve().parent.parent
PAPER_TARGETS = {'goal1d': -20.4, 'goal2d': -39.1, 'wind2d': 21.3}
WORKER_GROUPS = (('cospa',), ('blind', 'oracle'))


def keep_method(run_dir: Path, method: str, result, seconds: float) -> None:
    """In the worker, as each method is done: its per-seed scores as `<method>.json` in
    `run_dir`, so that a stopped run resumes at the next method (each method's key is its own,
    so the order changes nothing)."""
    entry = {'per_seed': result.open_loop.tolist(),
             'closed_loop': None if result.closed_loop is None else result.closed_loop.tolist(),
             'probe_accuracy': result.diagnostics.get('probe_accuracy'),
             'failed_seeds': [s for s, h in enumerate(result.health) if not h['healthy']],
             'seconds': result.diagnostics['seconds'],
             'worker_seconds': seconds}
    done = run_dir / f'{method}.json'
    done.with_suffix('.part').write_text(json.dumps(entry))
    done.with_suffix('.part').rename(done)  # a killed worker leaves no half-written result


def run_task(task_name: str, seeds: int, seed: int, workdir: Path,
             groups: tuple[tuple[str, ...], ...] = WORKER_GROUPS, budget: str = 'fast',
             cache: Path | None = None, settings: tuple[str, ...] = ()) -> dict:
    """Every method of `groups` on one task's shared dataset, a worker process per group
    (cospa_core/training/parallel.py, as `cospa train` trains), one method at a time.

    Each finished method is kept in `workdir/<task>-<budget>-<seeds>seeds-<seed>/` beside the
    dataset's SHA-256, and the dataset in `cache` (default: that folder). A rerun reuses the
    methods there, so a stopped run loses only the methods in progress, even where the
    dataset has to be regenerated; methods of a dataset that came out different are rerun.
    """
    import jax

    from cospa_core.deployments import Deployments
    from cospa_core.tasks.registry import get_task
    from cospa_core.training.configs import default_config
    from cospa_core.training.generate import generate_deployments
    from cospa_core.training.parallel import fit_in_processes
    task = get_task(task_name)
    config = overridden(default_config(task, budget, seeds=seeds), list(settings))
    start = time.perf_counter()
    # Settings name a folder of their own: methods trained with others are not reused.
    tag = '-' + hashlib.sha256('\n'.join(settings).encode()).hexdigest()[:8] if settings else ''
    run_dir = workdir / f'{task_name}-{budget}-{seeds}seeds-{seed}{tag}'
    run_dir.mkdir(parents=True, exist_ok=True)
    cache = run_dir if cache is None else cache
    cache.mkdir(parents=True, exist_ok=True)
    data_path = cache / f'{run_dir.name}.npz'
    if not data_path.exists():
        deployments, _, _ = generate_deployments(task, config, jax.random.key(seed + 1000),
                                                 progress=False)
        np.savez(data_path.with_suffix('.part.npz'), **deployments._asdict())
        data_path.with_suffix('.part.npz').rename(data_path)
    with np.load(data_path) as data:
        digest = hashlib.sha256(b''.join(data[k].tobytes() for k in sorted(data))).hexdigest()
    recorded = run_dir / 'dataset.sha256'
    if recorded.exists() and recorded.read_text().strip() != digest:
        stale = sorted(p.stem for p in run_dir.glob('*.json'))
        print(f'{task_name}: the dataset regenerated differs from the one {stale} trained on '
              f'(another machine?); rerunning them', flush=True)
        for method in stale:
            (run_dir / f'{method}.json').unlink()
    recorded.write_text(digest + '\n')
    data_seconds = time.perf_counter() - start
    reused = [m for g in groups for m in g if (run_dir / f'{m}.json').exists()]
    with np.load(data_path) as data:
        deployments = Deployments(*(data[name] for name in Deployments._fields))
    try:  # each group's worker on a core of its own, with XLA on one thread
        fit_in_processes(task, deployments, config,
                         [tuple(m for m in g if m not in reused) for g in groups], seed,
                         pin=True, done=partial(keep_method, run_dir))
    except Exception as error:  # its traceback printed, then how to resume
        traceback.print_exception(error)
        raise SystemExit(f'a worker for {task_name} failed ({type(error).__name__}: {error}); '
                         f'the methods done so far are kept in {run_dir}, and rerunning '
                         'resumes from them') from None
    merged = {m: finished_method(run_dir / f'{m}.json') for g in groups for m in g}
    return {'methods': merged, 'data_seconds': data_seconds, 'run_dir': run_dir,
            'data_path': data_path, 'reused': reused,
            'worker_seconds': [sum(merged[m].pop('worker_seconds') for m in g) for g in groups],
            'wall_seconds': time.perf_counter() - start,
            'n_deployments': config.n_deployments,
            'budgets': {'td3bc_steps': config.td3bc.train_steps,
                        'cpc_steps': config.cpc.train_steps,
                        'predictor_steps': config.predictor.train_steps,
                        'behaviour_env_steps': config.behaviour.total_env_steps}}


def finished_method(path: Path) -> dict:
    """A worker's result for one method; a damaged one (edited by hand, a merge conflict) is an
    error that names the file and how to recover."""
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise SystemExit(f'{path}: not a finished method\'s result ({error}); delete it and '
                         f'rerun to train that method again') from None


def table_lines(table: dict) -> list[str]:
    """The markdown rows of every task in `table`, beside the paper's numbers."""
    from cospa_core.analysis.report import paper_results
    paper = paper_results()['final_reward']
    lines = ['| task | method | this run (mean ± 95% CI) | IQM | seeds | closed loop | paper | '
             'COSPA target |', '|---|---|---|---|---|---|---|---|']
    for task_name, methods in table['tasks'].items():
        for method, row in methods.items():
            ref = paper[task_name][method]
            closed = row.get('closed_loop')
            closed_text = f'{closed["mean"]:.2f} ± {closed["ci95"]:.2f}' if closed else '='
            target = (f'>= {PAPER_TARGETS[task_name]}'
                      if method == 'cospa' and task_name in PAPER_TARGETS else '')
            lines.append(f'| {task_name} | {method} | {row["mean"]:.2f} ± {row["ci95"]:.2f} | '
                         f'{row["iqm"]:.2f} | {row["seeds"]} | {closed_text} | '
                         f'{ref[0]:.2f} ± {ref[1]:.2f} | {target} |')
    return lines


def task_rows(run: dict) -> dict:
    """Per method of one `run_task`: its summary row (mean, CI, IQM, closed loop, probe)."""
    from cospa_core.analysis.stats import summarize
    rows = {}
    for method, entry in run['methods'].items():
        s = summarize(np.array(entry['per_seed']))
        row = {'mean': s['mean'], 'ci95': s['ci95'], 'seeds': s['seeds'], 'iqm': s['iqm'],
               'per_seed': entry['per_seed'], 'seconds': entry['seconds'],
               'failed_seeds': entry['failed_seeds']}
        if entry['closed_loop'] is not None:
            row['closed_loop'] = summarize(np.array(entry['closed_loop']))
        if entry['probe_accuracy'] is not None:
            row['probe_accuracy'] = entry['probe_accuracy']
        rows[method] = row
    return rows


def timing_of(run: dict, groups: tuple[tuple[str, ...], ...] = WORKER_GROUPS) -> dict:
    """Wall and per-worker seconds; a resumed run's wall leaves out the earlier runs', so it
    also names the methods that it reused."""
    timing = {'wall_seconds': run['wall_seconds'], 'data_seconds': run['data_seconds'],
              'worker_seconds': dict(zip(['+'.join(g) for g in groups], run['worker_seconds'],
                                         strict=True))}
    return {**timing, 'resumed_from_earlier_runs': run['reused']} if run['reused'] else timing


def write_table(table: dict, out: Path,
                title: str = 'Low-dimensional tasks: this run beside the paper',
                extra_lines: list[str] | None = None) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(table, indent=1))
    md = [f'# {title}', '', *table_lines(table), '', *(extra_lines or [])]
    for task_name, timing in table['timing'].items():
        md.append(f'- {task_name}: {timing["wall_seconds"]:.0f} s wall for behaviour policy, '
                  f'data and all methods and seeds; budgets {table["budgets"][task_name]}')
    for task_name, scale in table.get('scale', {}).items():  # a legged task's paper_table_mujoco
        md.append(f'- {task_name} (benchmarks/paper_table_mujoco.py): {scale["deployments"]} '
                  f'deployments of {scale["episodes"]} x {scale["horizon"]} steps, behaviour '
                  f'return {scale["behaviour_return"]:.1f}, CPC {scale["cpc_steps"]} and TD3+BC '
                  f'{scale["td3bc_steps"]} updates; {scale["paper"]}')
    out.with_suffix('.md').write_text('\n'.join(md) + '\n')
    print(f'wrote {out} and {out.with_suffix(".md")}')


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--tasks', default='goal1d,goal2d,wind2d')
    parser.add_argument('--seeds', type=int, default=5)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'paper_table_lowdim.json')
    parser.add_argument('--set', action='append', default=[], metavar='[SECTION.]FIELD=VALUE',
                        help="override a setting for every method, as in robustness.py (e.g. "
                             "td3bc.pre_tanh_l2=0.01); the table records them")
    parser.add_argument('--merge', nargs='+', type=Path, metavar='JSON',
                        help='combine the tables of earlier runs (e.g. one task each) into --out')
    args = parser.parse_args()
    check_settings(parser, args.set)
    table = {'tasks': {}, 'timing': {}, 'budgets': {}}
    if args.set:
        table['settings'] = args.set
    if args.merge:
        for path in args.merge:
            part = json.loads(path.read_text())
            for section in table:
                table[section].update(part[section])
        print('\n'.join(table_lines(table)))
        return write_table(table, args.out)

    with tempfile.TemporaryDirectory() as tmp:
        for task_name in args.tasks.split(','):
            run = run_task(task_name, args.seeds, args.seed, Path(tmp), settings=tuple(args.set))
            table['tasks'][task_name] = task_rows(run)
            table['timing'][task_name] = timing_of(run)
            table['budgets'][task_name] = {**run['budgets'], 'n_deployments': run['n_deployments']}
            print('\n'.join(table_lines(table)), flush=True)
            print(f'{task_name}: {run["wall_seconds"]:.0f} s wall for the whole pipeline '
                  f'({run["data_seconds"]:.0f} s behaviour policy + data)', flush=True)
    write_table(table, args.out)


if __name__ == '__main__':
    main()
