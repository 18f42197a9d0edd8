"""colcon builds the package, and `ros2 run cospa_ros <exe>` would find what it installed.

There is no ros2cli wheel, so the executables are resolved here the way ros2run does
(ros2pkg.api.get_executable_paths): the package prefix from the ament index, then the
executable files under <prefix>/lib/<package> whose basename matches.
"""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from conftest import REPO, needs_netns, run_in_netns

PACKAGE = 'cospa_ros'
EXECUTABLES = ('logger_node', 'trainer', 'point_mass_sim')
COLCON = shutil.which('colcon') or shutil.which('colcon', path=str(Path(sys.executable).parent))

pytestmark = pytest.mark.skipif(COLCON is None, reason='colcon is not installed')

RESOLVE = '''
import json, os, sys
from ament_index_python.packages import get_package_prefix
prefix = get_package_prefix(sys.argv[1])
found = {}
for name in sys.argv[2:]:
    paths = []
    for dirpath, dirnames, filenames in os.walk(os.path.join(prefix, 'lib', sys.argv[1])):
        dirnames[:] = [d for d in dirnames if not d.startswith('.')]
        paths += [os.path.join(dirpath, f) for f in filenames
                  if f == name and os.access(os.path.join(dirpath, f), os.X_OK)]
    found[name] = paths
print(json.dumps({'prefix': prefix, 'found': found}))
'''


@pytest.fixture(scope='module')
def install(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """colcon build of the repository (the repository root is the package) into a temp dir."""
    base = tmp_path_factory.mktemp('colcon')
    result = subprocess.run(
        [COLCON, '--log-base', str(base / 'log'), 'build', '--base-paths', str(REPO),
         '--build-base', str(base / 'build'), '--install-base', str(base / 'install')],
        capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return base / 'install' / PACKAGE


def _env(install: Path) -> dict[str, str]:
    site = next((install / 'lib').glob('python3*/site-packages'))
    return {**os.environ, 'AMENT_PREFIX_PATH': str(install),
            'PYTHONPATH': os.pathsep.join(filter(None, [str(site),
                                                        os.environ.get('PYTHONPATH')]))}


def test_install_layout(install: Path) -> None:
    assert (install / 'share/ament_index/resource_index/packages' / PACKAGE).is_file()
    assert (install / 'share' / PACKAGE / 'package.xml').is_file()


def test_executables_resolve_like_ros2run(install: Path) -> None:
    result = subprocess.run([sys.executable, '-c', RESOLVE, PACKAGE, *EXECUTABLES],
                            env=_env(install), capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert Path(report['prefix']) == install
    for name in EXECUTABLES:
        assert report['found'][name] == [str(install / 'lib' / PACKAGE / name)], name


@needs_netns
def test_installed_logger_node_starts_and_stops_on_sigint(install: Path, tmp_path: Path) -> None:
    script = textwrap.dedent(f'''
        import signal, subprocess, sys, time
        p = subprocess.Popen([{str(install / 'lib' / PACKAGE / 'logger_node')!r}, '--ros-args',
                              '-p', 'output_dir:={tmp_path / 'bags'}'],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        line = p.stdout.readline()
        print(line, end='')
        time.sleep(1.0)  # into rclpy.spin: a signal during construction has nothing to close
        p.send_signal(signal.SIGINT)
        print(p.communicate(timeout=20)[0])
        sys.exit(p.returncode if 'recording' in line else 3)
    ''')
    result = run_in_netns([sys.executable, '-c', script], domain=35, timeout=60,
                          env=_env(install))
    assert result.returncode == 0, result.stdout + result.stderr
    assert 'logger closed: 0 bag(s)' in result.stdout
