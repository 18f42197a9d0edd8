"""Runs as one self-contained HTML page: tables beside the paper's figures, and every plot.

`cospa report RUNS_DIR -o report.html` gathers every run under RUNS_DIR (a folder with a
metrics.json, as `cospa train`, `demo` and `run` write) and `cospa train` writes one page per
run beside its metrics.json. The page makes no request: the plots are inlined as data URIs and
the style sheet is in the page, so it opens from a mail attachment or an air-gapped robot.
"""
from __future__ import annotations

import base64
import html
import io
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from cospa_core.analysis.report import (
    DIAGNOSTICS_HEADER,
    LABELS,
    RESULTS_HEADER,
    diagnostics_rows,
    evaluated,
    failed_seed_lines,
    plot_performance_profiles,
    results_rows,
)
from cospa_core.analysis.stats import blind_oracle_scores, bootstrap_iqm, performance_profile

PROFILE_THRESHOLDS = np.linspace(-0.5, 1.5, 81)

STYLE = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 70em; color: #222; }
h1 { font-size: 1.6em; } h2 { margin-top: 2em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 1em 0; }
th, td { border: 1px solid #bbb; padding: 0.3em 0.7em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
th { background: #eef; } .failed { color: #b00; } .note { color: #555; }
figure { display: inline-block; margin: 0.5em; } img { max-width: 32em; }
figcaption { text-align: center; color: #555; }
"""

CAPTIONS = {
    'learning_curves.png': 'Held-out return during TD3+BC training',
    'td3bc_losses.png': 'TD3+BC losses',
    'latents.png': 'Each method\'s latents of held-out episodes (PCA and t-SNE)',
    'predicted_vs_inferred.png': 'Predicted against inferred codes',
}


def find_runs(path: Path) -> list[Path]:
    """The run folders at or under `path` (each holds a metrics.json), in name order."""
    path = Path(path)
    if (path / 'metrics.json').is_file():
        return [path]
    return sorted(p.parent for p in path.rglob('metrics.json'))


def _png_figure(png: bytes, caption: str) -> str:
    data = base64.b64encode(png).decode()
    caption = html.escape(caption)
    return (f'<figure><img src="data:image/png;base64,{data}" alt="{caption}">'
            f'<figcaption>{caption}</figcaption></figure>')


def _figure(png: Path) -> str:
    return _png_figure(png.read_bytes(), CAPTIONS.get(png.name, png.stem.replace('_', ' ')))


def _table(header: list[str], rows: list[list[str]]) -> str:
    head = ''.join(f'<th>{html.escape(h)}</th>' for h in header)
    body = ''.join('<tr>' + ''.join(f'<td>{html.escape(c)}</td>' for c in row) + '</tr>'
                   for row in rows)
    return f'<table><tr>{head}</tr>{body}</table>'


def _results_table(metrics: dict[str, Any]) -> str:
    """Evaluated runs: returns beside the paper's; every run: what training tells without z
    (the rows of cospa_core.analysis.report, which prints the same tables)."""
    parts = [_table(RESULTS_HEADER, results_rows(metrics))] if evaluated(metrics) else []
    parts.append('<p class="note">Training diagnostics, which need no z (mean over seeds):</p>'
                 + _table(DIAGNOSTICS_HEADER, diagnostics_rows(metrics)))
    parts += [f'<p class="failed">{html.escape(line)}</p>' for line in failed_seed_lines(metrics)]
    return ''.join(parts)


def read_metrics(run: Path) -> dict:
    """A run's metrics.json; ValueError naming the file where it is not one `cospa` wrote."""
    path = run / 'metrics.json'
    try:
        metrics = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f'{path}: not readable as JSON ({error})') from None
    if not (isinstance(metrics, dict) and isinstance(metrics.get('task'), dict)
            and isinstance(metrics['task'].get('name'), str)
            and isinstance(metrics.get('methods'), dict)):
        raise ValueError(f'{path}: not the metrics of a run (`cospa train` writes a task and '
                         'methods there)')
    return metrics


def _run_section(run: Path, metrics: dict, base: Path) -> str:
    task = metrics['task']['name']
    name = html.escape(str(run.relative_to(base)) if run != base else run.name)
    archives = metrics.get('archives') or []
    source = (f'trained on {", ".join(html.escape(str(a)) for a in archives)}' if archives
              else 'trained on deployments generated in process')
    shape = metrics.get('deployments')
    size = (f'{shape[0]} deployments of {shape[1]} episodes of {shape[2]} steps; '
            if shape else '')
    plots = ''.join(_figure(png) for png in sorted(run.glob('*.png')))
    left_out = [f'skipped: {problem}' for problem in metrics.get('bags_skipped') or []] + [
        f'salvaged: {bag}: {note}' for bag, note in (metrics.get('bags_salvaged') or {}).items()]
    left_out_text = ('<p class="note">Bags skipped or salvaged:</p><ul class="note">'
                     + ''.join(f'<li>{html.escape(line)}</li>' for line in left_out) + '</ul>'
                     if left_out else '')
    return (f'<section><h2>{html.escape(task)}: {name}</h2><p class="note">{size}{source}</p>'
            f'{left_out_text}{_results_table(metrics)}{plots}</section>')


def _aggregate_section(runs: dict[str, dict[str, Any]]) -> str:
    """rliable's aggregate over every run that scored Blind and the Oracle: each seed's return
    normalised by the run's Blind (0) and Oracle (1) means, then the IQM with a stratified
    bootstrap CI and the performance profiles. Empty without such a run."""
    scores, _ = blind_oracle_scores({
        name: {method: entry['per_seed'] for method, entry in metrics['methods'].items()
               if 'per_seed' in entry} for name, metrics in runs.items()})
    if not scores:
        return ''
    rows = []
    for method, by_run in scores.items():
        agg = bootstrap_iqm(by_run)
        rows.append([LABELS.get(method, method),
                     f'{agg["iqm"]:.2f} [{agg["ci_low"]:.2f}, {agg["ci_high"]:.2f}]',
                     str(len(by_run)), str(agg['runs'])])
    buffer = io.BytesIO()
    plot_performance_profiles({m: performance_profile(s, PROFILE_THRESHOLDS)
                               for m, s in scores.items()}, PROFILE_THRESHOLDS, buffer)
    return ('<section><h2>Aggregate over runs</h2><p class="note">Each seed\'s return '
            'normalised per run (Blind\'s mean 0, the Oracle\'s 1); the interquartile mean '
            'with a 95% stratified bootstrap CI, as rliable reports it.</p>'
            + _table(['method', 'IQM [95% CI]', 'runs', 'seeds in all'], rows)
            + _png_figure(buffer.getvalue(), 'Performance profiles over every run and seed')
            + '</section>')


def render(runs: dict[Path, dict], base: Path) -> str:
    """The page of `runs` (folders under `base`, with their metrics); a run whose metrics
    lack what a section needs (another version's, or edited by hand) is left out, and said so
    on stderr and on the page, so that one old run does not stop the report of the others."""
    sections, left_out = {}, []
    for run, metrics in runs.items():
        try:
            sections[run] = _run_section(run, metrics, base)
        except (KeyError, TypeError, IndexError, AttributeError, ValueError) as error:
            left_out.append(f'{run / "metrics.json"} ({type(error).__name__}: {error})')
            print(f'cospa report: left out {left_out[-1]}: not the metrics this cospa writes',
                  file=sys.stderr)
    if not sections:
        raise ValueError(f'{base}: no run whose metrics this cospa can read: '
                         + '; '.join(left_out))
    runs = {run: runs[run] for run in sections}
    note = (f'<p class="note">Left out, metrics this cospa cannot read: '
            f'{html.escape("; ".join(left_out))}.</p>' if left_out else '')
    overview = [[html.escape(metrics['task']['name']),
                 html.escape(str(r.relative_to(base)) if r != base else r.name),
                 ', '.join(LABELS.get(m, m) for m in metrics['methods'])]
                for r, metrics in runs.items()]
    return ('<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">'
            '<title>COSPA report</title>'
            f'<style>{STYLE}</style></head><body><h1>COSPA report</h1>'
            f'<p class="note">{len(runs)} run(s) under {html.escape(str(base))}.</p>' + note
            + _table(['task', 'run', 'methods'], overview)
            + _aggregate_section({str(r.relative_to(base)) if r != base else r.name: metrics
                                  for r, metrics in runs.items()})
            + ''.join(sections.values())
            + '</body></html>')


def write_report(path: Path, out: Path) -> Path:
    """Write the page of every run at or under `path` to `out`."""
    runs = find_runs(path)
    if not runs:
        raise ValueError(f'{path}: no run here (a run is a folder with a metrics.json, as '
                         '`cospa train --out DIR` writes)')
    metrics = {run: read_metrics(run) for run in runs}
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(render(metrics, Path(path)))
    return out
