"""The cache of decoded archives, in cospa's cache folder (cospa_ros/user_cache.py).

Decoding an archive costs seconds per hundred bags, and training reads the same archive many
times, so `read_archive` keeps each decode as `<key>.npz` (the arrays) plus `<key>.json` (what
was read, skipped and salvaged). The key is a sha256 over the content of every bag file, so a
changed bag misses. The cache holds at most `COSPA_CACHE_MAX_BYTES` (default 2 GiB): after each
write the least recently used entries go first. `cospa cache clear` empties it, and the
compiled programs kept beside it.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from cospa_ros.user_cache import cache_dir, compilation_cache_dir

DEFAULT_MAX_BYTES = 2 * 2**30


def max_bytes() -> int:
    """COSPA_CACHE_MAX_BYTES, a number of bytes; the default, with a warning, where it is
    not one (the cache is an optimisation: a typo must not stop a read)."""
    value = os.environ.get('COSPA_CACHE_MAX_BYTES')
    if value is None:
        return DEFAULT_MAX_BYTES
    try:
        return int(value)
    except ValueError:
        print(f'cospa: COSPA_CACHE_MAX_BYTES={value!r} is not a number of bytes (e.g. '
              f'2000000000); using {DEFAULT_MAX_BYTES}', file=sys.stderr)
        return DEFAULT_MAX_BYTES


def cache_key(request: object, bags: list[Path]) -> str:
    """sha256 over the JSON of `request` and the path and content of every file of every bag."""
    h = hashlib.sha256(json.dumps(request).encode())
    for bag in bags:
        h.update(str(bag.resolve()).encode() + b'\0')
        for f in sorted(p for p in bag.iterdir() if p.is_file()):
            with f.open('rb') as stream:
                h.update(f.name.encode() + b'\0' + hashlib.file_digest(stream, 'sha256').digest())
    return h.hexdigest()


def _touch(path: Path) -> None:
    """Mark an entry used now, to the nanosecond: the kernel's own file times tick coarsely
    (milliseconds), and two entries used within one tick would tie in the LRU order."""
    now = time.time_ns()
    os.utime(path, ns=(now, now))


def load(key: str) -> tuple[dict[str, np.ndarray], dict] | None:
    """(arrays, info) of entry `key`, or None when it is absent or unreadable."""
    path = cache_dir() / key
    try:
        info = json.loads(path.with_suffix('.json').read_text())
        with np.load(path.with_suffix('.npz'), allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in npz.files}
        _touch(path.with_suffix('.json'))  # recently used: evicted last
    except Exception:  # noqa: BLE001 - any damage (a cut-off npz is a BadZipFile): recompute
        return None
    return (arrays, info) if isinstance(info, dict) and info.get('key') == key else None


def save(key: str, arrays: Mapping[str, np.ndarray], info: dict) -> None:
    """Write the npz and then the JSON that makes it valid; a failed write leaves no entry."""
    path = cache_dir() / key
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix('.tmp.npz')
        np.savez(tmp, **arrays)
        os.replace(tmp, path.with_suffix('.npz'))
        path.with_suffix('.json.tmp').write_text(json.dumps({**info, 'key': key}))
        os.replace(path.with_suffix('.json.tmp'), path.with_suffix('.json'))
        _touch(path.with_suffix('.json'))
        evict(max_bytes())
    except OSError:
        return


def _entries() -> list[tuple[float, int, list[Path]]]:
    """(last use, bytes, files) of every entry; files without their JSON count as unused."""
    groups: dict[str, list[Path]] = {}
    for f in cache_dir().glob('*'):
        if f.is_file():
            groups.setdefault(f.name.split('.')[0], []).append(f)
    entries = []
    for key, files in groups.items():
        info = cache_dir() / f'{key}.json'
        used = info.stat().st_mtime if info in files else 0.0
        entries.append((used, sum(f.stat().st_size for f in files), files))
    return sorted(entries, key=lambda e: e[0])


def evict(limit: int) -> tuple[int, int]:
    """Remove least recently used entries until the cache holds at most `limit` bytes;
    returns (entries removed, bytes freed)."""
    if not cache_dir().is_dir():
        return 0, 0
    entries = _entries()
    total, removed, freed = sum(size for _, size, _ in entries), 0, 0
    for _, size, files in entries:
        if total - freed <= limit:
            break
        for f in files:
            f.unlink(missing_ok=True)
        removed, freed = removed + 1, freed + size
    return removed, freed


def clear() -> tuple[int, int]:
    """Empty the cache of decoded archives and of compiled programs; returns (archives
    removed, bytes freed). A JAX_COMPILATION_CACHE_DIR of the user's own is left alone."""
    programs = compilation_cache_dir()
    program_bytes = sum(f.stat().st_size for f in programs.rglob('*') if f.is_file())
    shutil.rmtree(programs, ignore_errors=True)
    removed, freed = evict(0)
    return removed, freed + program_bytes
