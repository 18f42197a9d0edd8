"""A run's results folder: metrics.json, PNG plots, the checkpoint, and the printed table."""
from __future__ import annotations

import json
from importlib import resources
from pathlib import Path
from typing import Any, BinaryIO

import matplotlib
import numpy as np

from cospa_core.analysis.embedding import TSNE_POINTS, pca_2d, tsne_2d
from cospa_core.analysis.stats import summarize
from cospa_core.config import PipelineConfig
from cospa_core.policy.deployed import save_policy_checkpoint
from cospa_core.tasks.interface import Task
from cospa_core.tasks.registry import task_to_dict
from cospa_core.training.offline_rl import MethodResult

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the headless backend)

LABELS = {'cospa': 'COSPA', 'blind': 'Blind', 'oracle': 'Oracle', 'noisy_oracle': 'Noisy Oracle',
          'vrnn': 'VRNN', 'borel': 'BOReL--', 'contrabar': 'ContraBAR--'}


def paper_results() -> dict[str, Any]:
    """The paper's table as data: {task: {method: [mean, ci95]}}."""
    text = resources.files('cospa_core').joinpath('analysis/paper_results.json').read_text()
    return json.loads(text)


def metrics_of(task: Task, results: dict[str, MethodResult], config: PipelineConfig,
               extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The JSON form of a run: per method the z-free diagnostics and seed health; where the
    run was evaluated, the mean, 95% CI and IQM across seeds, and the learning curves."""
    methods = {}
    for name, result in results.items():
        failed = [s for s, h in enumerate(result.health) if not h['healthy']]
        entry = {'diagnostics': result.diagnostics, 'health': result.health,
                 'failed_seeds': failed, 'seconds': result.diagnostics.get('seconds')}
        if result.open_loop is not None:
            entry.update(open_loop=summarize(result.open_loop),
                         per_seed=result.open_loop.tolist())
        if result.curve_steps.size:
            entry['curve'] = {'steps': result.curve_steps.tolist(),
                              'returns': result.curve_returns.tolist()}
        if result.closed_loop is not None:
            entry['closed_loop'] = summarize(result.closed_loop)
            entry['closed_loop_per_seed'] = result.closed_loop.tolist()
        for key in ('probe_accuracy', 'predictor_mse_held_out', 'cpc_accuracy_held_out'):
            if key in result.diagnostics:
                entry[key] = result.diagnostics[key]
        if 'noisy_oracle_p' in result.extras:
            entry['noisy_oracle_p'] = result.extras['noisy_oracle_p']
        methods[name] = entry
    return {'task': task_to_dict(task), 'methods': methods, 'config': config.to_dict(),
            **(extra or {})}


RESULTS_HEADER = ['method', 'return (mean ± 95% CI)', 'IQM', 'seeds', 'closed loop',
                  'probe of the code → z', 'paper']
DIAGNOSTICS_HEADER = ['method', 'healthy seeds', 'critic loss', 'actor loss', 'Q',
                      'CPC accuracy (held out)', 'predictor MSE (held out)', 'code silhouette']
MISSING = '–'


def _mean_ci(summary: dict[str, float] | None, digits: int = 2) -> str:
    if not summary:
        return MISSING
    return f'{summary["mean"]:.{digits}f} ± {summary["ci95"]:.{digits}f}'


def evaluated(metrics: dict[str, Any]) -> bool:
    return any('open_loop' in entry for entry in metrics['methods'].values())


def results_rows(metrics: dict[str, Any]) -> list[list[str]]:
    """RESULTS_HEADER's cells per method of an evaluated run (closed loop '=' where it is the
    open loop), beside the paper's figure for the task; the table and the report share them."""
    paper = paper_results()['final_reward'].get(metrics['task']['name'], {})
    rows = []
    for name, entry in metrics['methods'].items():
        s, ref = entry['open_loop'], paper.get(name)
        rows.append([LABELS.get(name, name), _mean_ci(s), f'{s["iqm"]:.2f}', str(s['seeds']),
                     _mean_ci(entry['closed_loop']) if entry.get('closed_loop') else '=',
                     _mean_ci(entry.get('probe_accuracy'), 3),
                     f'{ref[0]:.2f} ± {ref[1]:.2f}' if ref else MISSING])
    return rows


def diagnostics_rows(metrics: dict[str, Any]) -> list[list[str]]:
    """DIAGNOSTICS_HEADER's cells per method: what training tells without z (seed means)."""
    rows = []
    for name, entry in metrics['methods'].items():
        d = entry['diagnostics']
        losses = d.get('td3bc_losses', {})
        separation = d.get('code_separation')
        healthy = len(entry['health']) - len(entry['failed_seeds'])
        rows.append([LABELS.get(name, name), f'{healthy}/{len(entry["health"])}',
                     *(f'{np.mean(losses[k]):.4g}' if losses.get(k) else MISSING
                       for k in ('critic_loss', 'actor_loss', 'q')),
                     _mean_ci(d.get('cpc_accuracy_held_out'), 3),
                     _mean_ci(d.get('predictor_mse_held_out'), 4),
                     f'{np.mean([x["silhouette"] for x in separation]):.3f}' if separation
                     else MISSING])
    return rows


def failed_seed_lines(metrics: dict[str, Any]) -> list[str]:
    lines = []
    for name, entry in metrics['methods'].items():
        for seed in entry['failed_seeds']:
            reasons = '; '.join(entry['health'][seed]['reasons'])
            lines.append(f'{LABELS.get(name, name)} seed {seed} FAILED (no checkpoint kept): '
                         f'{reasons}')
    return lines


def _markdown(header: list[str], rows: list[list[str]]) -> list[str]:
    return ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header),
            *('| ' + ' | '.join(row) + ' |' for row in rows)]


def format_table(metrics: dict[str, Any]) -> str:
    """A markdown table of the run beside the paper's numbers for the same task; the
    diagnostics alone where the run could not be evaluated (no z, no simulator)."""
    if evaluated(metrics):
        lines = [f'Final return on {metrics["task"]["name"]} (mean ± 95% CI over seeds; '
                 'evaluation contexts are held-out deployments, never chosen by z)', '',
                 *_markdown(RESULTS_HEADER, results_rows(metrics))]
    else:
        lines = ['Training diagnostics (no z needed; mean over seeds)', '',
                 *_markdown(DIAGNOSTICS_HEADER, diagnostics_rows(metrics))]
    return '\n'.join(lines + [''] + failed_seed_lines(metrics)).rstrip()


def _plot_curves(results: dict[str, MethodResult], path: Path, title: str) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, result in results.items():
        mean = result.curve_returns.mean(1)
        sem = result.curve_returns.std(1) / max(1, result.curve_returns.shape[1]) ** 0.5
        ax.plot(result.curve_steps, mean, label=LABELS.get(name, name))
        ax.fill_between(result.curve_steps, mean - 1.96 * sem, mean + 1.96 * sem, alpha=0.2)
    ax.set(xlabel='TD3+BC updates', ylabel='mean episode return', title=title)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_losses(results: dict[str, MethodResult], path: Path, title: str) -> None:
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.5))
    for name, result in results.items():
        curves = result.diagnostics['td3bc_loss_curves']
        for ax, key in zip(axes, ('critic_loss', 'actor_loss', 'q'), strict=True):
            values = np.asarray(curves[key])  # [calls, seeds]
            ax.plot(np.arange(1, len(values) + 1), values.mean(1), label=LABELS.get(name, name))
            ax.set(title=key.replace('_', ' '), xlabel='TD3+BC calls')
    axes[0].set_yscale('log')
    axes[0].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_latents(results: dict[str, MethodResult], path: Path, seed: int = 0) -> None:
    """Each method's held-out episode latents, PCA above and t-SNE below (TSNE_POINTS random
    episodes, as in the paper), coloured by the true z where it is known."""
    shown = {name: r.extras for name, r in results.items() if 'held_latents' in r.extras}
    fig, axes = plt.subplots(2, len(shown), figsize=(4 * len(shown), 7), squeeze=False)
    rng = np.random.default_rng(seed)
    for column, (name, extras) in enumerate(shown.items()):
        latents = extras['held_latents'].reshape(-1, extras['held_latents'].shape[-1])
        hidden = np.asarray(extras['held_full_hidden']).reshape(-1)
        some = rng.choice(len(latents), min(TSNE_POINTS, len(latents)), replace=False)
        views = ((pca_2d(latents), hidden, 'PCA'),
                 (tsne_2d(latents[some], seed=seed), hidden[some], 't-SNE'))
        for row, (xy, z, view) in enumerate(views):
            ax = axes[row, column]
            if np.isfinite(z).all():
                points = ax.scatter(xy[:, 0], xy[:, 1], c=z, s=4, cmap='viridis')
                if column == len(shown) - 1:
                    fig.colorbar(points, ax=ax, label='true z')
            else:  # a field archive: no z to colour by
                ax.scatter(xy[:, 0], xy[:, 1], s=4)
            ax.set(title=f'{LABELS.get(name, name)}: {view}', xticks=[], yticks=[])
    fig.suptitle('Episode latents of held-out deployments')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_performance_profiles(profiles: dict[str, np.ndarray], thresholds: np.ndarray,
                              out: Path | BinaryIO) -> None:
    """rliable's performance profiles: per method, the fraction of runs above each score."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, fraction in profiles.items():
        ax.plot(thresholds, fraction, label=LABELS.get(name, name))
    ax.set(xlabel='normalised score tau (Blind 0, Oracle 1)', ylabel='fraction of runs > tau',
           ylim=(0, 1.02), title='Performance profiles')
    if profiles:  # none where every task was left out
        ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=120, format='png')
    plt.close(fig)


def _plot_prediction(extras: dict[str, Any], path: Path) -> None:
    inferred = extras['inferred'].reshape(-1, extras['inferred'].shape[-1])
    predicted = extras['predicted'].reshape(-1, extras['predicted'].shape[-1])
    dims = inferred.shape[-1]
    fig, axes = plt.subplots(1, dims, figsize=(3 * dims, 3), squeeze=False)
    for d, ax in enumerate(axes[0]):
        ax.scatter(inferred[:, d], predicted[:, d], s=3, alpha=0.5)
        lo, hi = inferred[:, d].min(), inferred[:, d].max()
        ax.plot([lo, hi], [lo, hi], 'k--', lw=1)
        ax.set(xlabel=f'inferred code dim {d}', ylabel='predicted' if d == 0 else None)
    fig.suptitle('Predicted next-episode code against the inferred one (held out)')
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_run(out_dir: Path, task: Task, results: dict[str, MethodResult],
              config: PipelineConfig, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write metrics.json, table.md, the plots and one checkpoint per method; return metrics.

    A method's checkpoint holds its healthy seeds only, stacked along the first axis of every
    array; a method with no healthy seed gets none.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    metrics = metrics_of(task, results, config, extra)
    (out_dir / 'metrics.json').write_text(json.dumps(metrics, indent=1))
    (out_dir / 'table.md').write_text(format_table(metrics) + '\n')
    if any(r.curve_steps.size for r in results.values()):
        _plot_curves(results, out_dir / 'learning_curves.png', f'TD3+BC on {task.name}')
    _plot_losses(results, out_dir / 'td3bc_losses.png', f'TD3+BC losses on {task.name}')
    if any('held_latents' in r.extras for r in results.values()):
        _plot_latents(results, out_dir / 'latents.png')
    if 'cospa' in results and results['cospa'].extras['predicted'].size:
        # (none where no held-out episode has N_c episodes before it: M <= N_c)
        _plot_prediction(results['cospa'].extras, out_dir / 'predicted_vs_inferred.png')
    for name, result in results.items():
        kept = result.healthy_seeds
        if kept:
            save_policy_checkpoint(out_dir / 'checkpoints' / name, task, config, result, kept,
                                   (extra or {}).get('archives'))
    return metrics
