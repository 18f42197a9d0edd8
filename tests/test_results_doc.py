"""docs/results.md is generated from results/*.json (scripts/results_doc.py, `make results-doc`):
it must be up to date, and a figure in it must follow the figure in its JSON."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SCRIPT = REPO / 'scripts' / 'results_doc.py'


def results_doc(*args: object) -> subprocess.CompletedProcess:
    """Run the generator; its completed process (stdout and stderr as text)."""
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_results_md_is_up_to_date_with_the_json() -> None:
    run = results_doc('--check')
    assert run.returncode == 0, (
        f'{run.stderr}\ndocs/results.md is out of date with results/*.json or '
        f'docs/results/*.md: run `make results-doc`')


def test_a_changed_json_figure_changes_the_document(tmp_path: Path) -> None:
    results = tmp_path / 'results'
    shutil.copytree(REPO / 'results', results)
    original = tmp_path / 'original.md'
    assert results_doc('--results', results, '--out', original).returncode == 0
    before = original.read_text()
    assert before == (REPO / 'docs' / 'results.md').read_text()

    path = results / 'paper_table_lowdim.json'
    table = json.loads(path.read_text())
    cospa = table['tasks']['goal2d']['cospa']
    old = f'{cospa["mean"]:.2f} ± {cospa["ci95"]:.2f}'
    cospa['mean'] = -12.3456
    path.write_text(json.dumps(table))
    # Also a figure quoted in the narrative ({{...}} in docs/results/01-lowdim.md).
    blind = table['tasks']['wind2d']['blind']
    quoted = f'and Blind ({blind["mean"]:.2f} ± {blind["ci95"]:.2f}) end level'
    assert quoted in ' '.join(before.split())
    blind['mean'] = 99.25
    path.write_text(json.dumps(table))

    # The stale document is caught, naming the file.
    stale = results_doc('--results', results, '--out', original, '--check')
    assert stale.returncode == 1
    assert str(original) in stale.stderr and 'stale' in stale.stderr

    changed = tmp_path / 'changed.md'
    assert results_doc('--results', results, '--out', changed).returncode == 0
    after = changed.read_text()
    row = f'| 2D-Goal | COSPA | -12.35 ± {cospa["ci95"]:.2f} |'
    assert row in after and row not in before
    assert f'| 2D-Goal | COSPA | {old} |' in before and old not in after
    assert f'and Blind (99.25 ± {blind["ci95"]:.2f}) end level' in ' '.join(after.split())
    # Nothing else moved: the document differs from the original only where those figures are.
    changed_lines = [b for a, b in zip(before.split('\n'), after.split('\n'), strict=True)
                     if a != b]
    assert changed_lines and all('-12.35' in b or '99.25' in b for b in changed_lines), \
        changed_lines
    assert results_doc('--results', results, '--out', changed, '--check').returncode == 0


def test_a_missing_figure_is_an_error_naming_the_fragment(tmp_path: Path) -> None:
    results = tmp_path / 'results'
    shutil.copytree(REPO / 'results', results)
    path = results / 'closed_loop.json'
    run_data = json.loads(path.read_text())
    del run_data['tasks']['goal1d']['policy_recorded_return']
    path.write_text(json.dumps(run_data))
    run = results_doc('--results', results, '--out', tmp_path / 'out.md')
    assert run.returncode == 2
    assert 'policy_recorded_return' in run.stderr and 'docs/results/' in run.stderr
    assert not (tmp_path / 'out.md').exists()
