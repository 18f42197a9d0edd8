"""benchmarks/value_of_z.py --merge: the Ants' runs split by seed or variant, as one result."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from helpers import REPO


def part(first_seed: int, **variants: list[float]) -> dict:
    """A result of value_of_z's SAC run for `variants` {name: per-seed means}, each z's
    return 10 above and below the mean."""
    return {**{name: {'mean': float(np.mean(scores)), 'per_seed': scores,
                      'per_z': {'0.5': float(np.mean(scores)) + 10,
                                '1': float(np.mean(scores)) - 10}}
               for name, scores in variants.items()},
            'steps': 750_000, 'seeds': 1, 'first_seed': first_seed, 'learner': 'SAC',
            'command': f'part {first_seed}'}


def merge(tmp_path: Path, *parts: dict) -> subprocess.CompletedProcess:
    paths = []
    for i, result in enumerate(parts):
        paths.append(tmp_path / f'part{i}.json')
        paths[-1].write_text(json.dumps({'tasks': {'ant_leg': result}}))
    return subprocess.run([sys.executable, 'benchmarks/value_of_z.py', '--merge', *paths,
                           '--out', tmp_path / 'out.json'], cwd=REPO, capture_output=True,
                          text=True, timeout=120)


def test_split_runs_merge_into_one_result_per_variant_and_seed(tmp_path: Path) -> None:
    """Seed 0 of both variants in one run; seed 1 of each in its own process."""
    run = merge(tmp_path, part(0, blind=[2000.0], aware=[1800.0]), part(1, blind=[2200.0]),
                part(1, aware=[2600.0]))
    assert run.returncode == 0, run.stderr
    result = json.loads((tmp_path / 'out.json').read_text())['tasks']['ant_leg']
    assert result['blind']['per_seed'] == [2000.0, 2200.0]
    assert result['blind']['seed_ids'] == [0, 1] and result['aware']['seed_ids'] == [0, 1]
    assert result['blind']['mean'] == 2100.0 and result['aware']['mean'] == 2200.0
    assert result['blind']['per_z'] == {'0.5': 2110.0, '1': 2090.0}
    assert result['blind']['ci95'] > 0 and result['seeds'] == 2
    assert abs(result['worth'] - 100 / 2100) < 1e-12
    assert result['parts'] == ['part 0', 'part 1', 'part 1']
    assert 'worth 4.8%' in run.stdout


def test_a_seed_merged_twice_or_another_budget_is_refused(tmp_path: Path) -> None:
    run = merge(tmp_path, part(0, blind=[2000.0]), part(0, blind=[2100.0]))
    assert run.returncode == 2 and 'hold one seed twice' in run.stderr, run.stderr
    other = {**part(1, blind=[2100.0]), 'steps': 250_000}
    run = merge(tmp_path, part(0, blind=[2000.0]), other)
    assert run.returncode == 2 and 'different budgets' in run.stderr, run.stderr
    assert not (tmp_path / 'out.json').exists()
