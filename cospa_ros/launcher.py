"""Bring-up: the nodes of a deployment, from one YAML file per bring-up.

`cospa launch record --checkpoint runs/behaviour --output-dir bags/recorded`
`cospa launch deploy --checkpoint runs/mine/checkpoints/cospa --output-dir bags/deployed`
`cospa launch field --task ant_weight --output-dir bags/field [--checkpoint DIR]`

`record` drives the simulator with the behaviour policy (with its exploration noise) to record
a dataset; `deploy` drives it with a trained COSPA policy, which keeps its own context, while
the logger records the policy's deployments for the next round of training. `field` is a real
robot whose driver publishes its states and takes its commands: the episode node publishes
the episode events the robot does not (cospa_ros/episode_node.py) and the logger records; with
a checkpoint the policy node drives, at the task's control rate (a robot never steps in
lockstep), and otherwise whatever already commands the robot does. The parameters are in
config/record.yaml, config/deploy.yaml and config/field.yaml; the ROS launch files
(launch/<bringup>.launch.py) start the same executables with the same files through
`launch_description`. launch has no pip wheel, so `cospa launch` is the pip equivalent: it
starts each node's executable with `--ros-args --params-file <yaml>` (and `-p` overrides,
which beat the file), forwards SIGINT and SIGTERM to them, first to the bring-up's first node
(the simulator, or the episode node, which ends its deployment while the logger still
records) and then to the others, and ends them with SIGINT once the first node has exited (the
simulator has run its last deployment; the episode node's deployment has ended). Its exit
status is the first non-zero one. The command itself, its options and their checks, is
cospa_ros/cli/launch.py.
"""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cospa_ros.shipped import PACKAGE, candidates, shipped

if TYPE_CHECKING:
    from cospa_core.tasks.interface import Task

BRINGUPS = {'record': 'the behaviour policy records a dataset',
            'deploy': 'a trained COSPA policy drives while its deployments are recorded',
            'field': 'a robot with its own driver: the episode node and the logger record a '
                     'deployment (with --checkpoint, the policy node drives)'}
# (node name, executable, module): the node names key the YAML files.
SIM = ('sim_node', 'sim_node', 'sim_nodes.sim_node')
POLICY = ('policy_node', 'policy_node', 'cospa_ros.policy_node')
LOGGER = ('logger_node', 'logger_node', 'cospa_ros.logger_node')
EPISODE = ('episode_node', 'episode_node', 'cospa_ros.episode_node')
# Each bring-up's nodes; the first one's exit ends the bring-up, and it is stopped first.
BRINGUP_NODES = {'record': (SIM, POLICY, LOGGER), 'deploy': (SIM, POLICY, LOGGER),
                 'field': (EPISODE, POLICY, LOGGER)}
STOP_TIMEOUT = 30.0  # seconds a node may take to close after SIGINT (the logger flushes its bag)


def nodes(bringup: str, policy: bool = True) -> tuple[tuple[str, str, str], ...]:
    """The (name, executable, module) of a bring-up's nodes, the one that ends it first;
    without the policy node where `policy` is false (a field bring-up with no checkpoint)."""
    return tuple(n for n in BRINGUP_NODES[bringup] if policy or n is not POLICY)


def control_rate(task: Task) -> float:
    """Commands per second of the task on a robot: one per control step (a MuJoCo robot's,
    or the point masses' step in the simulator node's stamps)."""
    from cospa_ros.contract import control_period
    return round(1.0 / control_period(task), 6)


def field_parameters(task_spec: str, output_dir: str | None = None,
                     checkpoint: str | None = None) -> dict[str, dict[str, object]]:
    """The parameters a field bring-up sets beyond config/field.yaml, per node: the task
    (episode node, and the policy node, which refuses a checkpoint of another), the archive
    (episode node and logger), and the checkpoint with the task's control rate. ValueError
    where the task is unknown."""
    from cospa_core.tasks.registry import get_task
    task = get_task(task_spec)
    archive = {'output_dir': output_dir} if output_dir else {}
    params: dict[str, dict[str, object]] = {'episode_node': {'task': task_spec, **archive},
                                            'logger_node': archive}
    if checkpoint:
        params['policy_node'] = {'checkpoint': checkpoint, 'task': task_spec,
                                 'control_rate': control_rate(task)}
    return params


def config_file(bringup: str) -> Path:
    """config/<bringup>.yaml, shipped with the package."""
    name = Path('config') / f'{bringup}.yaml'
    path = shipped(name)
    if path is None:
        raise FileNotFoundError(f'{name} not found in {", ".join(map(str, candidates(name)))}')
    return path


def launch_description(bringup: str) -> Any:
    """The ROS launch description of a bring-up (for launch/*.launch.py): the same nodes and
    YAML as `cospa launch`; ends the launch when the first node exits (the simulator has
    finished, the episode node's deployment has ended), or when another node fails (a refused
    checkpoint: a lockstep simulator would wait for its commands forever). A field bring-up
    reads its task there, for the policy node's control rate."""
    from launch.actions import (
        DeclareLaunchArgument,
        EmitEvent,
        OpaqueFunction,
        RegisterEventHandler,
    )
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

    def actions(overrides: dict[str, dict[str, Any]], policy: bool = True) -> list[Any]:
        started = nodes(bringup, policy)
        launched = [Node(package=PACKAGE, executable=executable, name=name, output='screen',
                         parameters=[params, *([overrides[name]] if overrides.get(name) else [])])
                    for name, executable, _ in started]
        return [*launched,
                RegisterEventHandler(OnProcessExit(target_action=launched[0], on_exit=[
                    EmitEvent(event=Shutdown(reason=f'{started[0][0]} has finished'))])),
                *(RegisterEventHandler(OnProcessExit(target_action=node,
                                                     on_exit=shutdown_on_failure))
                  for node in launched[1:])]

    if bringup != 'field':
        return LaunchDescription([
            DeclareLaunchArgument('checkpoint', description='the policy checkpoint directory'),
            DeclareLaunchArgument('output_dir', description='the archive the logger writes'),
            *actions({'policy_node': {'checkpoint': LaunchConfiguration('checkpoint')},
                      'logger_node': {'output_dir': LaunchConfiguration('output_dir')}})])

    def field(context: Any) -> list[Any]:
        value = {name: LaunchConfiguration(name).perform(context)
                 for name in ('task', 'output_dir', 'checkpoint')}
        return actions(field_parameters(value['task'], value['output_dir'],
                                        value['checkpoint']), policy=bool(value['checkpoint']))

    return LaunchDescription([
        DeclareLaunchArgument('task', description='the task the robot runs (a built-in name '
                              'or a task YAML path)'),
        DeclareLaunchArgument('output_dir', default_value='', description='the archive the '
                              'logger writes (empty: config/field.yaml\'s)'),
        DeclareLaunchArgument('checkpoint', default_value='', description='a policy '
                              'checkpoint: the policy node drives the robot (empty: no policy '
                              'node, the robot\'s own commander drives)'),
        OpaqueFunction(function=field)])


def node_commands(bringup: str, params: dict[str, list[str]], config: Path | None = None,
                  policy: bool = True) -> list[tuple[str, list[str]]]:
    """(node name, argv) of each node of the bring-up (without the policy node where
    `policy` is false): its module under this interpreter, the YAML, then the `name:=value`
    overrides for that node."""
    config = config or config_file(bringup)
    commands = []
    for name, _, module in nodes(bringup, policy):
        argv = [sys.executable, '-m', module, '--ros-args', '--params-file', str(config)]
        for item in params.get(name, []):
            argv += ['-p', item]
        commands.append((name, argv))
    return commands


def run(commands: list[tuple[str, list[str]]], poll: float = 0.1) -> int:
    """Start the nodes; stop them all with SIGINT when the first (the simulator, the episode
    node) exits, when any exits with an error, or on SIGINT / SIGTERM (forwarded as they
    came). The first node is stopped first, and the others once it has exited, so that the
    logger still records what it sends as it stops (the episode node's deployment_end). Each
    node runs in its own process group, so that a Ctrl-C in the terminal reaches it once, from
    here."""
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
        status = 0
        for group in (processes[:1], processes[1:]):
            for _, process in group:
                if process.poll() is None:
                    process.send_signal(stop)
            for name, process in group:
                code = _wait(name, process)
                if code != 0:
                    print(f'cospa launch: {name} exited with {code}', file=sys.stderr)
                    status = status or (code if code > 0 else 128 - code)
        return status
    finally:
        for number, handler in handlers.items():
            signal.signal(number, handler)


def _wait(name: str, process: subprocess.Popen) -> int:
    """The exit code of a node asked to stop; killed after STOP_TIMEOUT."""
    try:
        return process.wait(timeout=STOP_TIMEOUT)
    except subprocess.TimeoutExpired:
        print(f'cospa launch: {name} did not stop in {STOP_TIMEOUT:g} s; killed',
              file=sys.stderr)
        process.kill()
        return process.wait()
