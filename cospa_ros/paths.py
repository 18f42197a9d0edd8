"""Whether a path can take what a command or a node will write there, checked before the work:
a file in the way, or a folder that cannot be written, found after an hour's run loses it."""
from __future__ import annotations

import os
from pathlib import Path


def write_problem(path: Path, folder: bool) -> str | None:
    """Why `path` cannot be written as a folder (or, `folder` false, as a file), or None.
    Creates nothing; a folder that cannot be made (/proc) shows only when it is made."""
    kind, other = ('a folder', 'a file') if folder else ('a file', 'a folder')
    if path.exists():
        if path.is_dir() != folder:
            return f'{other} is in the way; give the path of {kind}'
        if not os.access(path, os.W_OK | (os.X_OK if folder else 0)):
            return 'not writable'
        return None
    parent = next(p for p in path.absolute().parents if p.exists())
    if not parent.is_dir():
        return f'{parent} is a file, so {kind} cannot go there'
    if not os.access(parent, os.W_OK | os.X_OK):
        return f'{parent} is not writable'
    return None


def make_folder(path: Path, what: str) -> Path:
    """Create `path` (a folder, with its parents) now; ValueError naming `what` if it cannot."""
    if (problem := write_problem(path, folder=True)) is not None:
        raise ValueError(f'{what} {path}: {problem}')
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise ValueError(f'{what} {path}: cannot be created ({error.strerror})') from None
    return path
