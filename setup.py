"""ament_python package: installable with pip (for the `cospa` CLI) and buildable with colcon."""
import os
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'cospa_ros'


def shipped_tree(root: str) -> list[tuple[str, list[str]]]:
    """A shipped folder's files, for share/cospa_ros/<root>: cospa_ros/shipped.py finds them
    there (`bags`: the archive `cospa demo` trains on; `policies`: behaviour policies)."""
    return [(os.path.join('share', PACKAGE, directory), [os.path.join(directory, f)
                                                         for f in files])
            for directory, _, files in sorted(os.walk(root)) if files]


setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['cospa_core', 'cospa_core.*', 'cospa_ros', 'cospa_ros.*',
                                    'sim_nodes', 'sim_nodes.*']),
    package_data={'cospa_core': ['analysis/*.json', 'tasks/models/*.xml']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.launch.py')),
        *shipped_tree('bags'),
        *shipped_tree('policies'),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='cospa_ros maintainers',
    maintainer_email='maintainers@cospa-ros.dev',
    description='COSPA offline RL under structured non-stationarity, for ROS 2 Jazzy.',
    license='Apache-2.0',
    python_requires='>=3.12',
    entry_points={
        'console_scripts': [
            'cospa = cospa_ros.cli:main',
            'logger_node = cospa_ros.logger_node:main',
            'trainer = cospa_ros.trainer:main',
            'policy_node = cospa_ros.policy_node:main',
            'sim_node = sim_nodes.sim_node:main',
            'random_commander = sim_nodes.random_commander:main',
            'episode_node = cospa_ros.episode_node:main',
        ],
    },
)
