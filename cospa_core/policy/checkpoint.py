"""Checkpoints as arrays and JSON, never pickles: loading a file from an archive runs no code.

A checkpoint is a directory with `arrays.npz` (every leaf of every parameter tree, keyed by its
path) and `checkpoint.json` (format version, kind, task, config, the shape, dtype and SHA-256
of every array, and the SHA-256 of the npz file). Loading checks all of it and refuses a
mismatched or tampered file with an error that says what differs.
"""
from __future__ import annotations

import hashlib
import io
import json
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from cospa_core import __version__

FORMAT_VERSION = 1
ARRAYS_FILE = 'arrays.npz'
META_FILE = 'checkpoint.json'
SEP = '/'


class CheckpointError(ValueError):
    """A checkpoint that cannot be used, with the reason and the path."""


def _flatten(tree: Mapping[str, Any], prefix: str = '') -> dict[str, np.ndarray]:
    flat = {}
    for key, value in tree.items():
        if SEP in str(key):
            raise ValueError(f'checkpoint keys may not contain {SEP!r}: {key!r}')
        name = f'{prefix}{key}'
        if isinstance(value, Mapping):
            flat.update(_flatten(value, name + SEP))
        else:
            flat[name] = np.asarray(value)
    return flat


def _unflatten(flat: Mapping[str, np.ndarray]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for name, value in flat.items():
        node = tree
        *parents, leaf = name.split(SEP)
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return tree


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def save_checkpoint(path: Path | str, trees: Mapping[str, Any], meta: Mapping[str, Any]) -> Path:
    """Write `trees` (nested dicts of arrays) and JSON-serialisable `meta` to directory `path`."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    flat = _flatten(trees)
    buffer = io.BytesIO()
    np.savez(buffer, **flat)
    data = buffer.getvalue()
    manifest = {name: {'shape': list(a.shape), 'dtype': str(a.dtype),
                       'sha256': _sha256(np.ascontiguousarray(a).tobytes())}
                for name, a in flat.items()}
    body = {'format_version': FORMAT_VERSION, 'cospa_version': __version__, **meta,
            'arrays_sha256': _sha256(data), 'arrays': manifest}
    (path / ARRAYS_FILE).write_bytes(data)
    (path / META_FILE).write_text(json.dumps(body, indent=1, sort_keys=True))
    return path


def load_checkpoint(path: Path | str, expect: Mapping[str, Any] | None = None
                    ) -> tuple[dict[str, Any], dict[str, Any]]:
    """(trees, meta) from a checkpoint directory; `expect` lists meta values that must match."""
    path = Path(path)
    meta_path, arrays_path = path / META_FILE, path / ARRAYS_FILE
    if not meta_path.is_file() or not arrays_path.is_file():
        raise CheckpointError(f'{path}: not a cospa checkpoint (needs {META_FILE} and '
                              f'{ARRAYS_FILE}); pass the directory that `cospa train` wrote')
    try:
        meta = json.loads(meta_path.read_text())
    except ValueError as error:
        raise CheckpointError(f'{meta_path}: unreadable JSON ({error})') from None
    if not isinstance(meta, dict):
        raise CheckpointError(f'{meta_path}: not a JSON object; not a cospa checkpoint')
    if meta.get('format_version') != FORMAT_VERSION:
        raise CheckpointError(f'{path}: checkpoint format {meta.get("format_version")!r}, this '
                              f'cospa_ros reads format {FORMAT_VERSION}; retrain or convert it')
    data = arrays_path.read_bytes()
    if _sha256(data) != meta.get('arrays_sha256'):
        raise CheckpointError(f'{arrays_path}: contents do not match the checksum in '
                              f'{META_FILE}; the file was modified or is corrupt')
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            flat = {name: npz[name] for name in npz.files}
    except (ValueError, EOFError, OSError, zipfile.BadZipFile) as error:
        raise CheckpointError(f'{arrays_path}: unreadable arrays ({type(error).__name__}: '
                              f'{error}); restore the checkpoint from a copy, or retrain'
                              ) from None
    manifest = meta.get('arrays', {})
    if not isinstance(manifest, dict) or set(manifest) != set(flat):
        raise CheckpointError(f'{path}: arrays {sorted(set(flat) ^ set(manifest))} do not '
                              'match the manifest')
    for name, array in flat.items():
        entry = manifest[name] if isinstance(manifest[name], dict) else {}
        if (list(array.shape) != entry.get('shape') or str(array.dtype) != entry.get('dtype')
                or _sha256(np.ascontiguousarray(array).tobytes()) != entry.get('sha256')):
            raise CheckpointError(f'{path}: array {name!r} has shape {list(array.shape)} '
                                  f'{array.dtype}, the manifest says {entry.get("shape")} '
                                  f'{entry.get("dtype")}, or its checksum differs')
    for key, wanted in (expect or {}).items():
        if meta.get(key) != wanted:
            raise CheckpointError(f'{path}: checkpoint {key} is {meta.get(key)!r}, '
                                  f'expected {wanted!r}')
    return _unflatten(flat), meta
