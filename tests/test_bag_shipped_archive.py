"""The shipped archive bags/goal2d reads bit for bit as pinned: a change of the reader that
alters what `cospa train` gets from it (read_archive) fails here."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
from helpers import masked_equal

from cospa_ros.bag_format import read_archive

ARCHIVE = Path(__file__).resolve().parents[1] / 'bags' / 'goal2d'
# name: (shape, dtype, sha256 of the C-order bytes), as read_archive read them at 07597da
PINNED = {
    'obs': ((150, 20, 50, 2), 'float32',
            '02ba7c80db11aa2557d14bb925e916bce38b985b4f89c2d0001fc04f5a53997e'),
    'action': ((150, 20, 50, 2), 'float32',
               '537468de464caef951f72c794e96885451569316daa0fac2a5e389f31acc1f95'),
    'reward': ((150, 20, 50), 'float32',
               'd3f423d01b7bc184a40edebf3edfaafeebc8ce5db091ab97f2b2dccb80e1ccaf'),
    'next_obs': ((150, 20, 50, 2), 'float32',
                 '3801bb9e67d657f3724c46e16a0298ea643b82a48af82b8503b34c43c209daa7'),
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
    assert data.skipped == [] and data.salvaged == []
    got = {name: _fingerprint(a) for name, a in data.deployments._asdict().items()}
    assert got == PINNED
    # The reference path (message by message) reads a shipped bag as the bulk path does.
    one = read_archive(ARCHIVE / 'deployment_00007', cache=False, progress=False, bulk=False)
    assert masked_equal(one.deployments, type(data.deployments)(
        *(x[7:8] for x in data.deployments)))
