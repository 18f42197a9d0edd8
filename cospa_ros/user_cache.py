"""The folder cospa keeps what it can recompute in: `$XDG_CACHE_HOME/cospa_ros` (default
~/.cache/cospa_ros). Decoded archives live at its top (bag_format/cache.py); its `xla/` holds
XLA's persistent compilation cache (`use_compilation_cache`). On a CPU, compiling the vmapped
training programs is most of a short run, and users retrain the same shapes on new archives
again and again. JAX keys each entry by the program, its shapes and the machine, so a changed
configuration simply misses.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

COMPILATION_CACHE_ENV = 'JAX_COMPILATION_CACHE_DIR'


def cache_dir() -> Path:
    """Where the entries live; XDG_CACHE_HOME moves it (tests give each test its own)."""
    base = os.environ.get('XDG_CACHE_HOME') or Path.home() / '.cache'
    return Path(base) / 'cospa_ros'


def compilation_cache_dir() -> Path:
    return cache_dir() / 'xla'


def use_compilation_cache() -> None:
    """Let JAX keep compiled programs in `compilation_cache_dir()`, unless
    JAX_COMPILATION_CACHE_DIR names another folder (worker processes inherit the choice)."""
    directory = Path(os.environ.setdefault(COMPILATION_CACHE_ENV, str(compilation_cache_dir())))
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        del os.environ[COMPILATION_CACHE_ENV]
        print(f'cospa: compiled programs are not cached ({directory}: {error.strerror}); '
              f'set {COMPILATION_CACHE_ENV} or XDG_CACHE_HOME to a writable folder',
              file=sys.stderr)
        return
    jax = sys.modules.get('jax')
    if jax is not None and not jax.config.jax_compilation_cache_dir:
        jax.config.update('jax_compilation_cache_dir', os.environ[COMPILATION_CACHE_ENV])
