"""The benchmarks' --set: a value of the wrong kind is a one-line usage error before any work,
not a traceback from inside a compiled update."""
from __future__ import annotations

import subprocess
import sys

import pytest
from helpers import REPO


@pytest.mark.parametrize(('setting', 'says'), [
    ('td3bc.alpha=x', "td3bc.alpha takes a number, not 'x'"),
    ('td3bc.layer_norm=1', 'td3bc.layer_norm takes True or False, not 1'),
    ('cpc.train_steps=1e5', 'cpc.train_steps takes a whole number, not 100000.0'),
])
def test_a_setting_of_the_wrong_kind_is_refused_by_name(setting: str, says: str) -> None:
    result = subprocess.run([sys.executable, 'benchmarks/paper_table_mujoco.py', '--tasks',
                             'barkour_wear', '--set', setting], cwd=REPO, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 2, result.stderr[-2000:]
    assert result.stderr.strip().splitlines()[-1].endswith(says), result.stderr[-2000:]
