"""The shipped archive bags/goal2d reads bit for bit as pinned: a change of the reader that
alters what `cospa train` gets from it (read_archive) fails here."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from helpers import masked_equal

from cospa_ros.bag_format import read_archive

ARCHIVE = Path(__file__).resolve().parents[1] / 'bags' / 'goal2d'
# name: (shape, dtype, sha256 of the C-order bytes), as read_archive read them when `make bags`
# recorded the archive with the default noise levels (0.1, 0.5, 1.0; issue 28)
PINNED = {
    'obs': ((150, 20, 50, 2), 'float32',
            '474e5db9c7e82c997b23d444a1de216c07f72f3a542a753d00d18cbb29773192'),
    'action': ((150, 20, 50, 2), 'float32',
               '77c93f81ff4164dc00fdbcebdb2490ed5cb0e6e984a58d8af62eae4e78676047'),
    'reward': ((150, 20, 50), 'float32',
               '6581059db354dc0f0151ca98ba68fad590f505df2e00a325f0c6b6e78fa804c3'),
    'next_obs': ((150, 20, 50, 2), 'float32',
                 '3bf91b5192b1191dd7d755e0dd291a5c62732e9ef57e55cee86e290f65f37624'),
    'mask': ((150, 20, 50), 'bool',
             '53399c43cfcbc825e17d227fb9213043bdd0bde2c1923ca81927ad053f39a676'),
    'terminal': ((150, 20, 50), 'bool',
                 'dd3df6b01f055a24175224d8bd5cc6f2e9b5b29e7c027a1b137cdda762aee179'),
    'hidden': ((150, 20), 'float32',
               'cf400e8fa27aa70041970c62f1b04cae0f8a8d562898ed061fcbd5d65a1d1276'),
}


def _fingerprint(array: np.ndarray) -> tuple:
    return array.shape, str(array.dtype), hashlib.sha256(np.ascontiguousarray(array)).hexdigest()


def test_the_shipped_archive_reads_as_pinned():
    data = read_archive(ARCHIVE, cache=False, progress=False)   # the whole archive: < 1 s
    assert data.task.name == 'goal2d' and data.deployment_ids == list(range(150))
    assert data.bags == [ARCHIVE / f'deployment_{i:05d}' for i in range(150)]
    assert data.skipped == [] and data.salvaged == {}
    got = {name: _fingerprint(a) for name, a in data.deployments._asdict().items()}
    assert got == PINNED
    # The reference path (message by message) reads a shipped bag as the bulk path does.
    one = read_archive(ARCHIVE / 'deployment_00007', cache=False, progress=False, bulk=False)
    assert masked_equal(one.deployments, type(data.deployments)(
        *(x[7:8] for x in data.deployments)))
