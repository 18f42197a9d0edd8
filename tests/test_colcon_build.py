"""colcon builds the package, `ros2 run cospa_ros <exe>` would find what it installed, and
package.xml declares the ROS packages the code imports.

There is no ros2cli wheel, so the executables are resolved here the way ros2run does
(ros2pkg.api.get_executable_paths): the package prefix from the ament index, then the
executable files under <prefix>/lib/<package> whose basename matches.
"""
from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from helpers import REPO, needs_netns, run_in_netns

PACKAGE = 'cospa_ros'
EXECUTABLES = ('logger_node', 'trainer', 'policy_node', 'sim_node', 'random_commander',
               'episode_node')
COLCON = shutil.which('colcon') or shutil.which('colcon', path=str(Path(sys.executable).parent))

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
    if COLCON is None:
        pytest.skip('colcon is not installed')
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
    assert (install / 'share' / PACKAGE / 'config' / 'custom_task.yaml').is_file()
    assert (install / 'share' / PACKAGE / 'policies' / 'ant_weight' / 'arrays.npz').is_file()


def test_cospa_demo_finds_the_shipped_archive_in_the_install(install: Path,
                                                             tmp_path: Path) -> None:
    """From a colcon install, away from the sources, the demo trains on share/cospa_ros/bags."""
    code = 'from cospa_ros.shipped import ARCHIVE, shipped; print(shipped(ARCHIVE))'
    result = subprocess.run([sys.executable, '-c', code], env=_env(install), cwd=tmp_path,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    found = Path(result.stdout.strip())
    assert found == install / 'share' / PACKAGE / 'bags' / 'goal2d'
    assert len(list(found.glob('deployment_*/metadata.yaml'))) == len(
        list((REPO / 'bags' / 'goal2d').glob('deployment_*/metadata.yaml')))


def test_setup_bash_puts_the_package_on_the_ament_path(install: Path) -> None:
    """What ROS users source (colcon-bash); colcon-core alone writes only setup.sh."""
    setup = install.parent / 'setup.bash'
    assert setup.is_file()
    result = subprocess.run(['bash', '-c', f'source {setup} && echo "$AMENT_PREFIX_PATH"'],
                            env={k: v for k, v in os.environ.items() if k != 'AMENT_PREFIX_PATH'},
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert str(install) in result.stdout.strip().split(os.pathsep)


def _ament_packages() -> set[str]:
    index = Path(sys.prefix) / 'share/ament_index/resource_index/packages'
    return {p.name for p in index.iterdir()}


def _imported_top_level(*dirs: str) -> set[str]:
    names = set()
    for path in (p for d in dirs for p in (REPO / d).rglob('*.py')):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {alias.name.split('.')[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names.add(node.module.split('.')[0])
    return names


def test_package_xml_declares_every_ros_package_the_code_imports() -> None:
    root = ET.parse(REPO / 'package.xml').getroot()
    declared = {e.text for e in root if e.tag in ('depend', 'exec_depend')}
    imported = (_imported_top_level('cospa_core', 'cospa_ros', 'sim_nodes', 'launch')
                & _ament_packages())
    assert 'rclpy' in imported and imported <= declared, imported - declared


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
