"""The simulator nodes: LockstepRun's events through the logger's recorder, the node cores free
of rclpy, and the nodes' parameters, QoS and publishing order in a ROS graph of their own."""
from __future__ import annotations

import dataclasses
import json
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, bag_metadata, needs_netns, run_graph, run_in_netns

from cospa_core.tasks.registry import TASKS, sized_task
from cospa_ros.bag_format import read_archive
from cospa_ros.bag_format.cdr import TYPESTORE, event_message
from cospa_ros.contract import (
    COMMANDS_TOPIC,
    COMMANDS_TYPE,
    DEPLOYMENT_START,
    EPISODE_START,
    EPISODE_TOPIC,
    JOINT_STATE_TYPE,
    JOINT_STATES_TOPIC,
    META_HIDDEN_RECORDED,
    REWARD_TOPIC,
    REWARD_TYPE,
    EpisodeEvent,
)
from cospa_ros.deployment_recorder import DeploymentRecorder
from sim_nodes.lockstep import LockstepRun, Reward, SimTime, State, command_problem

TASK = dataclasses.replace(TASKS['goal2d'], horizon=3, episodes_per_deployment=4)


def _cdr(msgtype: str, **fields: object) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(TYPESTORE.types[msgtype](**fields), msgtype))


def _joint_state(obs: np.ndarray, stamp_ns: int) -> bytes:
    stamp = TYPESTORE.types['builtin_interfaces/msg/Time'](stamp_ns // 10**9, stamp_ns % 10**9)
    header = TYPESTORE.types['std_msgs/msg/Header'](stamp, '')
    return _cdr(JOINT_STATE_TYPE, header=header, name=list(TASK.joint_names),
                position=obs.astype(np.float64), velocity=np.zeros(0), effort=np.zeros(0))


def _command(action: np.ndarray) -> bytes:
    layout = TYPESTORE.types['std_msgs/msg/MultiArrayLayout']([], 0)
    return _cdr(COMMANDS_TYPE, layout=layout, data=action.astype(np.float64))


def _record(run: LockstepRun, recorder: DeploymentRecorder) -> list:
    """Play `run` with random commands, recording what a logger would receive; its events."""
    rng = np.random.default_rng(0)
    events, time_ns = [], 0
    outputs = run.begin()
    while True:
        for output in outputs:
            time_ns += 1
            match output:
                case EpisodeEvent():
                    events.append(output)
                    recorder.record(EPISODE_TOPIC, time_ns, event_message(output))
                case Reward(value):
                    recorder.record(REWARD_TOPIC, time_ns, _cdr(REWARD_TYPE, data=value))
                case State(state, stamp_ns):
                    recorder.record(JOINT_STATES_TOPIC, time_ns,
                                    _joint_state(state.position, stamp_ns))
                case SimTime():
                    pass  # /clock: the logger records no clock
        if run.done:
            return events
        action = rng.uniform(-TASK.max_action, TASK.max_action, TASK.act_dim)
        time_ns += 1
        recorder.record(COMMANDS_TOPIC, time_ns, _command(action))
        outputs = run.command(action)


@pytest.mark.parametrize('hidden_in_events', [True, False])
def test_hidden_in_events_decides_whether_a_recorded_bag_holds_z(tmp_path: Path,
                                                                   hidden_in_events: bool):
    run = LockstepRun(TASK, deployments=2, hidden_in_events=hidden_in_events)
    recorder = DeploymentRecorder(tmp_path, logging.getLogger('test'), compress=False)
    events = _record(run, recorder)
    recorder.close()

    starts = [e for e in events if e.event == DEPLOYMENT_START]
    assert [e.get('hidden_recorded') for e in starts] == [hidden_in_events] * 2
    episodes = [e for e in events if e.event == EPISODE_START]
    assert len(episodes) == 2 * TASK.episodes_per_deployment
    assert all((e.get('hidden') is not None) == hidden_in_events for e in episodes)
    assert [bag_metadata(bag)[META_HIDDEN_RECORDED] for bag in recorder.bags] == \
        [str(hidden_in_events).lower()] * 2
    hidden = read_archive(tmp_path, TASK, cache=False, progress=False).deployments.hidden
    if hidden_in_events:
        assert np.array_equal(hidden, run.hidden)
    else:
        assert hidden.shape == run.hidden.shape and np.isnan(hidden).all()  # as from a robot


def test_a_command_of_the_wrong_length_or_not_finite_is_refused_and_one_out_of_bounds_clipped():
    joints = ', '.join(TASK.joint_names)
    assert command_problem(TASK, np.zeros(3)) == f'command of length 3; expected 2 ({joints})'
    assert command_problem(TASK, np.zeros((1, 2))) is not None
    for bad in (np.nan, np.inf, -np.inf):
        assert 'NaN or infinite' in command_problem(TASK, np.array([0.0, bad]))
    far = np.array([100.0, -100.0])
    assert command_problem(TASK, far) is None
    runs = [LockstepRun(TASK, deployments=1) for _ in range(2)]
    for run in runs:
        run.begin()
    stepped = [run.command(command) for run, command in
               zip(runs, (far, np.clip(far, -TASK.max_action, TASK.max_action)), strict=True)]
    states = [[o.state.position for o in outputs if isinstance(o, State)] for outputs in stepped]
    assert np.array_equal(states[0], states[1])  # the simulator clips, as a robot's drivers do


def _first_states_and_z(run: LockstepRun) -> list[tuple[np.ndarray, float]]:
    """(s_0 of episode 0, z of episode 0) of each deployment of `run`, played with zeros."""
    starts, outputs = [], run.begin()
    while True:
        begun = [isinstance(o, EpisodeEvent) and o.event == DEPLOYMENT_START for o in outputs]
        if any(begun):
            state = next(o for o in outputs[begun.index(True):] if isinstance(o, State))
            starts.append((state.state.position, run.hidden[run.deployment, 0]))
        if run.done:
            return starts
        outputs = run.command(np.zeros(TASK.act_dim))


def test_a_run_continued_at_first_deployment_draws_new_initial_states_and_z():
    """Deployment k's s_0 and z depend on the seed and k, not on where the run started: the
    same as in one long run, and not the first run's again."""
    one_run = _first_states_and_z(LockstepRun(TASK, 4, seed=3, random_phase=True))
    first = _first_states_and_z(LockstepRun(TASK, 2, seed=3, random_phase=True))
    continued = _first_states_and_z(LockstepRun(TASK, 2, 2, seed=3, random_phase=True))
    for (s, z), (s_long, z_long) in zip(first + continued, one_run, strict=True):
        np.testing.assert_array_equal(s, s_long)
        assert z == z_long
    assert not np.array_equal(continued[0][0], first[0][0])
    assert len({z for _, z in one_run}) > 1   # the phases differ too: a test that could fail


def test_a_task_run_with_another_horizon_or_episodes_is_named_for_them():
    """`-p horizon:=10 -p episodes:=4` on goal2d records `goal2d_h10_m4`: its bags and
    checkpoints must not claim the built-in goal2d (H 50, M 20)."""
    goal2d = TASKS['goal2d']
    assert sized_task(goal2d) is goal2d and sized_task(goal2d, 50, 20) is goal2d
    short = sized_task(goal2d, horizon=10, episodes=4)
    assert (short.name, short.horizon, short.episodes_per_deployment) == ('goal2d_h10_m4', 10, 4)
    assert dataclasses.replace(short, name='goal2d', horizon=50, episodes_per_deployment=20) \
        == goal2d                                      # nothing else changes
    assert sized_task(goal2d, horizon=10).name == 'goal2d_h10_m20'
    assert sized_task(goal2d, episodes=4).name == 'goal2d_h50_m4'
    assert sized_task(short, horizon=7).name == 'goal2d_h7_m4'   # renamed, not suffixed twice
    assert sized_task(TASKS['ant_weight'], 20, 6).name == 'ant_weight_h20_m6'


def test_a_command_no_state_awaits_is_refused_by_the_core():
    run = LockstepRun(TASK, deployments=1)
    with pytest.raises(RuntimeError, match='no state awaits a command'):
        run.command(np.zeros(TASK.act_dim))     # before begin()
    _first_states_and_z(run)
    with pytest.raises(RuntimeError, match=r'at sim time .* \(deployment 0, episode 3, step 3\)'):
        run.command(np.zeros(TASK.act_dim))     # after the last deployment


@needs_netns
def test_a_lockstep_simulator_left_without_its_command_says_so(tmp_path: Path):
    """A commander that skips states (its horizon is not the task's) would hang the run in
    silence: the simulator warns, naming where it waits."""
    run_graph('''
    sim = start('sim', 'sim_nodes.sim_node', 'task:=goal1d', 'start_delay:=0.5')
    commander = start('commander', 'sim_nodes.random_commander', 'horizon:=5')
    deadline = time.monotonic() + 60
    while not log_has('sim', 'no command for') and time.monotonic() < deadline:
        time.sleep(0.2)
    for p in (commander, sim):
        p.send_signal(signal.SIGINT)
        p.wait(timeout=20)
    assert log_has('sim', 'for the state at sim time 0.120 s (deployment 0, episode 0, step 5)')
    ''', tmp_path, domain=65, timeout=120)


@pytest.mark.parametrize('module', ['cospa_ros.deployment_recorder', 'cospa_ros.policy_core',
                                    'sim_nodes.lockstep', 'sim_nodes.pacing'])
def test_node_cores_import_no_rclpy(module: str):
    """The cores that the nodes glue to the graph run, and are tested, without ROS."""
    code = f'import sys, {module}; print("rclpy" in sys.modules)'
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=120, cwd=REPO)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == ['False']


# In its own netns: both nodes' parameters, the QoS of their contract endpoints, and the topics
# the simulator publishes, in order, for the first state and the steps of one episode.
NODES_SCRIPT = '''
import json
import sys

import numpy as np
import rclpy
from rclpy.parameter import Parameter

from cospa_ros.contract import EPISODE_TOPIC, TOPIC_TYPES
from cospa_ros.node_runtime import DATA_QOS, EPISODE_QOS
from sim_nodes.sim_node import SimNode
from sim_nodes.random_commander import RandomCommander


def changed(value):
    return not value if isinstance(value, bool) else value + type(value)(1)


def parameters(node, rclpy_own):
    out = {}
    for name, param in node.get_parameters_by_prefix('').items():
        if name in rclpy_own:
            continue
        result = node.set_parameters([Parameter(name, value=changed(param.value))])[0]
        out[name] = {'read_only': node.describe_parameter(name).read_only,
                     'refused': not result.successful,
                     'unchanged': node.get_parameter(name).value == param.value}
    return out


def endpoint_qos(node):
    endpoints = [*node.publishers, *node.subscriptions]
    return sorted([e.topic_name, e.qos_profile == (EPISODE_QOS if e.topic_name == EPISODE_TOPIC
                                                   else DATA_QOS)]
                  for e in endpoints if e.topic_name in TOPIC_TYPES)


class Recorder:
    def __init__(self, order, topic):
        self.order, self.topic = order, topic

    def publish(self, msg):
        self.order.append(self.topic)


rclpy.init(args=['--ros-args', '-p', 'task:=goal1d', '-p', 'horizon:=2'])
sim, commander, bare = SimNode(), RandomCommander(), rclpy.create_node('bare')
rclpy_own = set(bare.get_parameters_by_prefix(''))  # e.g. use_sim_time, honoured while running
report = {'parameters': {'sim': parameters(sim, rclpy_own),
                         'commander': parameters(commander, rclpy_own)},
          'qos': {'sim': endpoint_qos(sim), 'commander': endpoint_qos(commander)}}
order = []
for topic in ('clock', 'reward', 'state', 'episode'):
    setattr(sim.pubs, topic, Recorder(order, topic))
begun = sim.run.begin()
report['task'] = [sim.task.name, begun[0].get('task')['name'], begun[0].get('task')['horizon']]
sim.pubs.publish(begun)
for _ in range(2):
    order.append('|')
    sim.pubs.publish(sim.run.command(np.zeros(1)))
report['order'] = order
for node in (sim, commander, bare):
    node.destroy_node()
rclpy.try_shutdown()
print(json.dumps(report))
'''


@needs_netns
def test_nodes_parameters_qos_and_clock_first(tmp_path: Path):
    script = tmp_path / 'nodes.py'
    script.write_text(textwrap.dedent(NODES_SCRIPT))
    env = {**os.environ, 'PYTHONPATH': os.pathsep.join(filter(None, [
        str(REPO), os.environ.get('PYTHONPATH')]))}  # this checkout's nodes, wherever installed
    result = run_in_netns([sys.executable, str(script)], domain=62, timeout=120, env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])

    assert {'max_action', 'seed', 'horizon', 'command_subscribers'} == \
        set(report['parameters']['commander'])
    assert {'task', 'hidden_in_events', 'step_period', 'state_rate', 'step_jitter'} < \
        set(report['parameters']['sim'])
    assert report['task'] == ['goal1d_h2_m10', 'goal1d_h2_m10', 2]  # -p horizon:=2 renames it
    for node, params in report['parameters'].items():
        for name, outcome in params.items():
            assert outcome == {'read_only': True, 'refused': True, 'unchanged': True}, \
                (node, name)  # read once at start: a change would be silently ignored
    assert report['qos']['sim'] == [['/commands', True], ['/cospa/episode', True],
                                    ['/joint_states', True], ['/reward', True]]
    assert report['qos']['commander'] == [['/commands', True], ['/cospa/episode', True],
                                          ['/joint_states', True]]
    # /clock first in every step, then r_t, then s_{t+1}; the episode of H = 2 ends after step 2
    assert report['order'] == ['episode', 'episode', 'clock', 'state',
                               '|', 'clock', 'reward', 'state',
                               '|', 'clock', 'reward', 'state', 'episode', 'episode', 'clock',
                               'state']


def offscreen_rendering() -> str | None:
    """Why MuJoCo cannot render offscreen here (no EGL), or None when it can."""
    probe = subprocess.run([sys.executable, '-c', textwrap.dedent('''
        from cospa_core.sim.video import mujoco
        model = mujoco.MjModel.from_xml_string('<mujoco><worldbody/></mujoco>')
        mujoco.Renderer(model, 8, 8).render()
    ''')], capture_output=True, text=True, timeout=120)
    return None if probe.returncode == 0 else probe.stderr.strip().splitlines()[-1]


@needs_netns
def test_a_real_time_run_can_be_watched_as_a_gif(tmp_path: Path):
    """`-p gif:=...` renders the Ant offscreen as it walks in real time and writes the GIF when
    the run ends: frames at 20 per sim second, the camera following the torso."""
    from PIL import Image, ImageSequence
    reason = offscreen_rendering()
    if reason:
        pytest.skip(f'MuJoCo cannot render offscreen here: {reason}')
    run_graph('''
        rclpy.init()
        sim = start('sim', 'sim_nodes.sim_node', 'task:=ant_weight', 'horizon:=30',
                    'episodes:=1', 'mode:=realtime', 'real_time_factor:=4.0',
                    'wait_for_subscribers:=0', f'gif:={OUT / "ant.gif"}')
        commander = start('commander', 'sim_nodes.random_commander', 'max_action:=1.0')
        sim.wait(timeout=120)
        commander.send_signal(signal.SIGINT)
        commander.wait(timeout=30)
        (OUT / 'rc').write_text(str(sim.returncode))
    ''', tmp_path, domain=64, timeout=180)
    assert (tmp_path / 'rc').read_text() == '0', (tmp_path / 'sim.log').read_text()
    gif = Image.open(tmp_path / 'ant.gif')
    frames, durations = [], []
    for frame in ImageSequence.Iterator(gif):
        frames.append(np.asarray(frame.convert('RGB')))
        durations.append(frame.info['duration'])
    assert gif.size == (320, 240)
    # 1.5 s of sim time (30 steps of 0.05 s) at 20 frames a second, played at sim speed (the
    # encoder merges repeated frames, as after a fall, into longer ones).
    assert sum(durations) == 1500 and len(frames) >= 2
    assert frames[0].std() > 10                              # a scene, not a blank buffer
    assert np.abs(frames[-1].astype(int) - frames[0]).mean() > 1  # the commands moved it


@needs_netns
def test_the_legged_robot_over_ros_in_lockstep_and_in_real_time(tmp_path: Path):
    """sim_node on the Ant: /odom beside each /joint_states (one stamp, velocity included); in
    lockstep driven by a commander, in real time on its own clock with no commander at all."""
    run_graph('''
        from nav_msgs.msg import Odometry
        from sensor_msgs.msg import JointState
        from cospa_ros.node_runtime import DATA_QOS

        def stamp(msg):
            return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec

        rclpy.init()
        mon = rclpy.create_node('monitor')
        got = {}
        mon.create_subscription(Odometry, '/odom', lambda m: got['odom'].append(
            [stamp(m), m.child_frame_id, m.pose.pose.orientation.w]), DATA_QOS)
        mon.create_subscription(JointState, '/joint_states', lambda m: got['joint'].append(
            [stamp(m), list(m.name), len(m.position), len(m.velocity), time.monotonic()]),
            DATA_QOS)
        ex = SingleThreadedExecutor()
        ex.add_node(mon)
        report = {}
        for mode in ('lockstep', 'realtime'):
            got.update(odom=[], joint=[])
            # In lockstep the commander and this monitor both subscribe to the states.
            sim = start(f'sim_{mode}', 'sim_nodes.sim_node', 'task:=ant_weight', 'horizon:=10',
                        'episodes:=2', f'mode:={mode}', 'real_time_factor:=2.0',
                        f'wait_for_subscribers:={2 if mode == "lockstep" else 1}')
            commander = (start('commander', 'sim_nodes.random_commander', 'max_action:=1.0')
                         if mode == 'lockstep' else None)
            spin_until(ex, lambda: sim.poll() is not None, 120, f'the {mode} simulator')
            spin_for(ex, 0.5)
            if commander:
                commander.send_signal(signal.SIGINT)
                commander.wait(timeout=30)
            report[mode] = {**got, 'rc': sim.returncode}
        (OUT / 'report.json').write_text(json.dumps(report))
    ''', tmp_path, domain=60, timeout=240)
    report = json.loads((tmp_path / 'report.json').read_text())
    ant = TASKS['ant_weight']
    for mode, got in report.items():
        assert got['rc'] == 0, mode
        assert len(got['joint']) == len(got['odom']) == 2 * (10 + 1), mode   # H+1 per episode
        assert [j[0] for j in got['joint']] == [o[0] for o in got['odom']]   # one stamp each
        assert all(j[1:4] == [list(ant.joint_names), 8, 8] for j in got['joint'])
        assert all(o[1] == 'base_link' and 0 < abs(o[2]) <= 1 for o in got['odom'])
        stamps = np.diff([j[0] for j in got['joint']])
        assert np.all(stamps == round(ant.control_dt * 1e9)), mode          # its control step
    arrivals = np.asarray([j[4] for j in report['realtime']['joint']])
    step = ant.control_dt / 2.0                                               # factor 2
    assert arrivals[-1] - arrivals[0] >= 0.8 * step * (len(arrivals) - 1)     # never faster
    # The median interval is the timer's period, whatever a busy machine stalls now and then
    # (a stalled timer skips ahead, it does not burst); factor 1 would give twice the step.
    assert 0.8 * step <= np.median(np.diff(arrivals)) <= 1.5 * step
