"""What the package ships beside its code: the archive `cospa demo` trains on, the bring-up
YAML and the behaviour policies. Each is found next to the sources, in a colcon install's
share/cospa_ros, or in a pip install's <prefix>/share/cospa_ros, in that order."""
from __future__ import annotations

import sys
from pathlib import Path

PACKAGE = 'cospa_ros'
ARCHIVE = Path('bags') / 'goal2d'
POLICIES = Path('policies')


def candidates(relative: Path) -> list[Path]:
    """Where `relative` (a path under the repository root or share/cospa_ros) may lie."""
    found = [Path(__file__).resolve().parent.parent / relative]
    try:  # no ament index (AMENT_PREFIX_PATH unset, or a pip install without the ROS wheels)
        from ament_index_python.packages import get_package_share_directory
        found.append(Path(get_package_share_directory(PACKAGE)) / relative)
    except (ImportError, LookupError, OSError):
        pass
    return found + [Path(sys.prefix) / 'share' / PACKAGE / relative]


def shipped(relative: Path) -> Path | None:
    """The first copy of `relative` that exists, or None."""
    return next((path for path in candidates(relative) if path.exists()), None)


def resolve(path: Path) -> Path:
    """`path` as given or, where it does not exist and names a shipped file (`policies/ant_weight`),
    the shipped copy: so the documented paths work from any directory after an install."""
    if path.exists() or path.is_absolute():
        return path
    return shipped(path) or path


def behaviour_policy(task_name: str) -> Path | None:
    """The shipped behaviour checkpoint that records `task_name`'s archives, if there is one."""
    path = shipped(POLICIES / task_name)
    return path if path is not None and (path / 'checkpoint.json').is_file() else None
