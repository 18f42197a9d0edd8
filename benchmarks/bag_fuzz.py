"""Fuzz the bag reader: damaged copies of one clean bag, each read identically or refused.

    .venv/bin/python benchmarks/bag_fuzz.py [--cases 10000] [--seed 0]

The damage (byte flips, truncations, inserted and deleted bytes, MCAP record mutations and
metadata.yaml mutations) is the one the CI test tests/test_bag_fuzz.py draws with hypothesis,
drawn here by numpy. Writes results/bag_fuzz.json as {"cases", "identical", "refused",
"crashed", "wrong"} and prints the first case of each bad outcome.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / 'tests'))

from helpers import (  # noqa: E402 - tests/ holds the mutations the CI test uses
    FUZZ_KINDS,
    fuzz_clean_archive,
    fuzz_outcome,
    mutate_bag,
    small_task,
)

from cospa_core.tasks.registry import TASKS  # noqa: E402
from cospa_ros.bag_format import read_archive  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--cases', type=int, default=10_000)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', type=Path, default=REPO / 'results' / 'bag_fuzz.json')
    args = parser.parse_args()
    task = small_task(TASKS['goal2d'], horizon=8, episodes=4)
    rng = np.random.default_rng(args.seed)
    counts: Counter[str] = Counter()
    by_kind: dict[str, Counter[str]] = {k: Counter() for k in FUZZ_KINDS}
    examples: dict[str, str] = {}
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        fuzz_clean_archive(work, task)
        clean = read_archive(work / 'clean', cache=False, progress=False).deployments
        for case in range(args.cases):
            kind = FUZZ_KINDS[case % len(FUZZ_KINDS)]
            archive = work / 'case'
            shutil.rmtree(archive, ignore_errors=True)
            shutil.copytree(work / 'clean', archive)
            mutate_bag(archive / 'deployment_00000', kind, lambda n: int(rng.integers(max(n, 1))))
            outcome, detail = fuzz_outcome(archive, clean)
            counts[outcome] += 1
            by_kind[kind][outcome] += 1
            if outcome in ('crashed', 'wrong') and outcome not in examples:
                examples[outcome] = f'case {case} ({kind}): {detail}'
                print(examples[outcome], flush=True)
    result = {'cases': args.cases, **{k: counts[k] for k in ('identical', 'refused', 'crashed',
                                                              'wrong')},
              'seed': args.seed, 'seconds': round(time.perf_counter() - start, 1),
              'by_kind': {k: dict(v) for k, v in by_kind.items()}, 'examples': examples,
              'command': ' '.join(['benchmarks/bag_fuzz.py', *sys.argv[1:]])}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + '\n')
    print(json.dumps(result, indent=2))


if __name__ == '__main__':
    main()
