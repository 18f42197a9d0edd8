"""The paper's full table: COSPA, Blind and Oracle beside VRNN, BOReL-- and ContraBAR--.

    .venv/bin/python benchmarks/paper_table_full.py [--seeds 5] [--tasks goal2d,goal1d,wind2d]

As benchmarks/paper_table_lowdim.py: per task one dataset (behaviour policy + recording) is
shared by every method and seed, and the methods train in two worker processes, one per core,
each with all its seeds in one vmapped program. Each task is written as soon as it is done
and a task already in --out is kept. Within a task, each finished method is kept in --workdir
(results/paper_table_full_unfinished/, committed), so a run that stops, even in a later session
on a fresh clone, resumes at the methods it had not finished; a run with
every task kept rewrites the .md and the aggregate from --out (after paper_table_mujoco.py
--out results/paper_table_full.json has added Ant-Weight, say). Also prints
the linear probe of every method's latent against z beside the paper's. Writes
results/paper_table_full.json and .md.
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from paper_table_lowdim import ROOT, run_task, table_lines, task_rows, timing_of, write_table

# Balanced by measured cost: TD3+BC dominates, and the belief baselines' evaluation replays
# their encoder at every step.
GROUPS = (('cospa', 'vrnn', 'borel'), ('blind', 'oracle', 'contrabar'))


def probe_lines(table: dict) -> list[str]:
    """The probe of each method's latent -> z (disjoint deployments), beside the paper's."""
    from cospa_core.analysis.report import paper_results
    paper = paper_results()['linear_probe_accuracy']
    lines = ['| task | method | probe (mean ± 95% CI) | paper |', '|---|---|---|---|']
    for task_name, methods in table['tasks'].items():
        for method, row in methods.items():
            if 'probe_accuracy' in row:
                p, ref = row['probe_accuracy'], paper.get(task_name, {}).get(method)
                lines.append(f'| {task_name} | {method} | {p["mean"]:.3f} ± {p["ci95"]:.3f} | '
                             + (f'{ref[0]:.3f} ± {ref[1]:.3f} |' if ref else '- |'))
    return lines


def aggregate(table: dict, figure: Path) -> tuple[dict, list[str]]:
    """rliable's IQM over tasks and seeds, each task's returns normalised by its Blind (0) and
    Oracle (1) means (a task whose Oracle is not above Blind is left out, as the report does),
    and the performance profiles drawn to `figure`."""
    from cospa_core.analysis.html_report import PROFILE_THRESHOLDS
    from cospa_core.analysis.report import LABELS, plot_performance_profiles
    from cospa_core.analysis.stats import blind_oracle_scores, bootstrap_iqm, performance_profile
    scores, left_out = blind_oracle_scores({
        task: {method: row['per_seed'] for method, row in rows.items()}
        for task, rows in table['tasks'].items()})
    result = {m: bootstrap_iqm(scores[m]) for m in sorted(scores)}
    plot_performance_profiles({m: performance_profile(s, PROFILE_THRESHOLDS)
                               for m, s in scores.items()}, PROFILE_THRESHOLDS, figure)
    lines = ['| method | IQM of normalised return [95% CI] | runs |', '|---|---|---|']
    lines += [f'| {LABELS.get(m, m)} | {r["iqm"]:.2f} [{r["ci_low"]:.2f}, {r["ci_high"]:.2f}] '
              f'| {r["runs"]} |' for m, r in result.items()]
    if left_out:
        lines += ['', 'Left out, the Oracle not above Blind (knowing z bought nothing at this '
                  'budget): ' + ', '.join(left_out) + '.']
    return result, lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--tasks', default='goal2d,goal1d,wind2d')
    parser.add_argument('--seeds', type=int, default=5)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', type=Path, help='default: results/paper_table_full.json, or '
                        'runs/paper_table_full_tiny.json for --budget tiny')
    parser.add_argument('--budget', choices=('fast', 'tiny'), default='fast',
                        help='fast: the table\'s budgets; tiny: a smoke run of the script in '
                             'minutes, whose numbers mean nothing (default: %(default)s)')
    parser.add_argument('--workdir', type=Path, help='where each finished method is kept '
                        'until its task is in --out (default: --out\'s name + _unfinished/, '
                        'in git, so that a later session resumes)')
    parser.add_argument('--cache', type=Path, default=ROOT / 'runs' / 'paper_table_full',
                        help='where each task\'s dataset is kept (default: %(default)s)')
    args = parser.parse_args()
    from cospa_core.tasks.point_mass import POINT_MASS_TASKS
    args.out = args.out or ROOT / ('results/paper_table_full.json' if args.budget == 'fast'
                                   else 'runs/paper_table_full_tiny.json')
    args.workdir = args.workdir or args.out.with_name(args.out.stem + '_unfinished')
    table = (json.loads(args.out.read_text()) if args.out.exists()
             else {'tasks': {}, 'timing': {}, 'budgets': {}})
    for task_name in args.tasks.split(','):
        if task_name not in table['tasks'] and task_name not in POINT_MASS_TASKS:
            parser.error(f'--tasks {task_name!r}: this script trains the point-mass tasks '
                         f'{sorted(POINT_MASS_TASKS)}; a legged task comes from '
                         'paper_table_mujoco.py --out ' + str(args.out))

    def publish() -> None:
        table['aggregate'], aggregate_lines = aggregate(
            table, args.out.with_name(args.out.stem + '_profiles.png'))
        print('\n'.join(table_lines(table)), '', *probe_lines(table), '', *aggregate_lines,
              sep='\n', flush=True)
        write_table(table, args.out, 'Every method: this run beside the paper',
                    ['## Linear probe of each latent -> z', '', *probe_lines(table), '',
                     '## Aggregate (Blind 0, Oracle 1 per task)', '', *aggregate_lines, ''])

    ran = False
    for task_name in args.tasks.split(','):
        if task_name in table['tasks']:
            print(f'{task_name}: in {args.out} already, kept')
            continue
        run = run_task(task_name, args.seeds, args.seed, args.workdir, GROUPS, args.budget,
                       args.cache)
        table['tasks'][task_name] = task_rows(run)
        table['timing'][task_name] = timing_of(run, GROUPS)
        table['budgets'][task_name] = {**run['budgets'], 'n_deployments': run['n_deployments']}
        publish()
        shutil.rmtree(run['run_dir'])
        run['data_path'].unlink()
        if not any(args.workdir.iterdir()):
            args.workdir.rmdir()
        ran = True
    if not ran:
        publish()


if __name__ == '__main__':
    main()
