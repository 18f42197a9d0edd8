"""ament_python package: installable with pip (for the `cospa` CLI) and buildable with colcon."""
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'cospa_ros'

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(include=['cospa_core', 'cospa_core.*', 'cospa_ros', 'cospa_ros.*',
                                    'sim_nodes', 'sim_nodes.*']),
    package_data={'cospa_core': ['data/*.json']},
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', glob('config/*.yaml')),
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
            'point_mass_sim = sim_nodes.point_mass_node:main',
            'random_commander = sim_nodes.random_commander:main',
        ],
    },
)
