"""Bring-up: the simulator, the policy node and the logger, from one YAML file per bring-up.

`cospa launch record --checkpoint runs/behaviour --output-dir bags/recorded`
`cospa launch deploy --checkpoint runs/mine/checkpoints/cospa --output-dir bags/deployed`

`record` drives the simulator with the behaviour policy (with its exploration noise) to record
a dataset; `deploy` drives it with a trained COSPA policy, which keeps its own context, while
the logger records the policy's deployments for the next round of training. The parameters
are in config/record.yaml and config/deploy.yaml; the ROS launch files
(launch/record.launch.py, launch/deploy.launch.py) start the same executables with the same
files through `launch_description`. launch has no pip wheel, so `cospa launch` is the pip
equivalent: it starts each node's executable with `--ros-args --params-file <yaml>` (and `-p`
overrides, which beat the file), forwards SIGINT and SIGTERM to them, and ends them with SIGINT
once the simulator has run its last deployment. Its exit status is the first non-zero one.
The command itself, its options and their checks, is cospa_ros/cli/launch.py.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from cospa_ros.shipped import PACKAGE, candidates, shipped

BRINGUPS = {'record': 'the behaviour policy records a dataset',
            'deploy': 'a trained COSPA policy drives while its deployments are recorded'}
# (node name, executable, module): the node names key the YAML files.
NODES = (('sim_node', 'sim_node', 'sim_nodes.sim_node'),
         ('policy_node', 'policy_node', 'cospa_ros.policy_node'),
         ('logger_node', 'logger_node', 'cospa_ros.logger_node'))
STOP_TIMEOUT = 30.0  # seconds a node may take to close after SIGINT (the logger flushes its bag)


def config_file(bringup: str) -> Path:
    """config/<bringup>.yaml, shipped with the package."""
    name = Path('config') / f'{bringup}.yaml'
    path = shipped(name)
    if path is None:
        raise FileNotFoundError(f'{name} not found in {", ".join(map(str, candidates(name)))}')
    return path


def launch_description(bringup: str) -> Any:
    """The ROS launch description of a bring-up (for launch/*.launch.py): the same nodes and
    YAML as `cospa launch`; ends the launch when the simulator exits, or when another node
    fails (a refused checkpoint: a lockstep simulator would wait for its commands forever)."""
    from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
    from launch.event_handlers import OnProcessExit
    from launch.events import Shutdown
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    from launch import LaunchDescription

    def shutdown_on_failure(event: Any, _context: Any) -> list[Any] | None:
        if not event.returncode:
            return None
        return [EmitEvent(event=Shutdown(reason=f'{event.action.name} exited with '
                                                f'{event.returncode}'))]

    params = str(config_file(bringup))
    overrides = {'policy_node': {'checkpoint': LaunchConfiguration('checkpoint')},
                 'logger_node': {'output_dir': LaunchConfiguration('output_dir')}}
    nodes = [Node(package=PACKAGE, executable=executable, name=name, output='screen',
                  parameters=[params, *([overrides[name]] if name in overrides else [])])
             for name, executable, _ in NODES]
    return LaunchDescription([
        DeclareLaunchArgument('checkpoint', description='the policy checkpoint directory'),
        DeclareLaunchArgument('output_dir', description='the archive the logger writes'),
        *nodes,
        RegisterEventHandler(OnProcessExit(target_action=nodes[0], on_exit=[
            EmitEvent(event=Shutdown(reason='the simulator has finished'))])),
        *(RegisterEventHandler(OnProcessExit(target_action=node, on_exit=shutdown_on_failure))
          for node in nodes[1:])])


def node_commands(bringup: str, params: dict[str, list[str]],
                  config: Path | None = None) -> list[tuple[str, list[str]]]:
    """(node name, argv) of each node: its module under this interpreter, the YAML, then the
    `name:=value` overrides for that node."""
    config = config or config_file(bringup)
    commands = []
    for name, _, module in NODES:
        argv = [sys.executable, '-m', module, '--ros-args', '--params-file', str(config)]
        for item in params.get(name, []):
            argv += ['-p', item]
        commands.append((name, argv))
    return commands


def run(commands: list[tuple[str, list[str]]], poll: float = 0.1) -> int:
    """Start the nodes; stop them all with SIGINT when the first (the simulator) exits, when
    any exits with an error, or on SIGINT / SIGTERM (forwarded as they came). Each node runs
    in its own process group, so that a Ctrl-C in the terminal reaches it once, from here."""
    received: list[int] = []
    handlers = {s: signal.signal(s, lambda number, _: received.append(number))
                for s in (signal.SIGINT, signal.SIGTERM)}
    processes = [(name, subprocess.Popen(argv, process_group=0)) for name, argv in commands]
    try:
        while not received:
            codes = [p.poll() for _, p in processes]
            if codes[0] is not None or any(c not in (None, 0) for c in codes):
                break
            time.sleep(poll)
        stop = received[0] if received else signal.SIGINT
        for _, process in processes:
            if process.poll() is None:
                process.send_signal(stop)
        status = 0
        for name, process in processes:
            try:
                code = process.wait(timeout=STOP_TIMEOUT)
            except subprocess.TimeoutExpired:
                print(f'cospa launch: {name} did not stop in {STOP_TIMEOUT:g} s; killed',
                      file=sys.stderr)
                process.kill()
                code = process.wait()
            if code != 0:
                print(f'cospa launch: {name} exited with {code}', file=sys.stderr)
                status = status or (code if code > 0 else 128 - code)
        return status
    finally:
        for number, handler in handlers.items():
            signal.signal(number, handler)
