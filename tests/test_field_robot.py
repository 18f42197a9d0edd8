"""Issue 31, acceptance 3 and 4: a robot that is not built in, defined only in YAML (the shipped
quadruped, config/quadruped.yaml, at a short H and M), goes through record, validate, train and
deploy over ROS, with no simulator and no episode events of its own.

The robot is a plain rclpy script with its own timing: /joint_states and /odom at twice the
control rate from a steady timer, its joints following the latest command. To record, an
external controller commands it at the control rate (no command stamps: the reader pairs by
time) while the episode node cuts episodes at every H commands and the logger records; the
archive validates and trains. To deploy, `cospa launch field --checkpoint` drives the same
robot with the trained policy: every command the robot receives has one value per joint, in
the YAML's order, inside that joint's limits (which differ by joint, so another order shows).
"""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import yaml
from helpers import REPO, needs_netns, run_graph

from cospa_core.tasks.registry import get_task
from cospa_ros.bag_format import read_archive, validate_archive

HORIZON, EPISODES, DEPLOYMENTS = 8, 4, 3

# How the two scripts below spin until SIGINT.
# SIGINT shuts rclpy's context down, also while the executor builds its wait set: that
# RCLError is the signal's, as in node_runtime.run_node, unless the context is still up.
SPIN = '''from rclpy._rclpy_pybind11 import RCLError
executor = SingleThreadedExecutor()
executor.add_node(node)
try:
    executor.spin()
except (KeyboardInterrupt, ExternalShutdownException):
    pass
except RCLError:
    if rclpy.ok():
        raise
'''

# The stand-in robot: states at 100 Hz (the control period is 0.02 s), each joint moving a fifth
# of the way to its command per state; upright, walking forward at a speed its thighs set.
ROBOT = '''
import json, sys
import numpy as np
import rclpy
from nav_msgs.msg import Odometry
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
import yaml

spec = yaml.safe_load(open(sys.argv[1]))
names = [j['name'] for j in spec['joints']]
rclpy.init()
node = rclpy.create_node('robot')
states = node.create_publisher(JointState, '/joint_states', 100)
odom = node.create_publisher(Odometry, '/odom', 100)
q = np.array([j['safe'] for j in spec['joints']], float)
command, received = q.copy(), []

def on_command(msg):
    global command
    received.append(list(msg.data))
    if len(msg.data) == len(q):
        command = np.asarray(msg.data, float)

def publish():
    global q
    step = 0.2 * (command - q)
    q = q + step
    stamp = node.get_clock().now().to_msg()
    o = Odometry()
    o.header.stamp, o.header.frame_id, o.child_frame_id = stamp, 'odom', 'base'
    o.pose.pose.position.z = 0.3
    o.pose.pose.orientation.w = 1.0
    o.twist.twist.linear.x = 0.2 + 0.1 * float(np.mean(q[1::3]))
    js = JointState()
    js.header.stamp, js.name = stamp, names
    js.position, js.velocity = q.tolist(), (step / 0.01).tolist()
    odom.publish(o)
    states.publish(js)

node.create_subscription(Float64MultiArray, '/commands', on_command, 100)
node.create_timer(0.01, publish)
''' + SPIN + '''json.dump(received, open(sys.argv[2], 'w'))
'''

# An external controller at the control rate: a trotting-like sine on every joint, inside its
# limits, with a little noise (a policy of the state's phase, which TD3+BC can imitate).
CONTROLLER = '''
import sys
import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from std_msgs.msg import Float64MultiArray
import yaml

spec = yaml.safe_load(open(sys.argv[1]))
low = np.array([j['lower'] for j in spec['joints']])
high = np.array([j['upper'] for j in spec['joints']])
rng = np.random.default_rng(0)
rclpy.init()
node = rclpy.create_node('controller')
pub = node.create_publisher(Float64MultiArray, '/commands', 100)
mid, half = (low + high) / 2, (high - low) / 2
phase = np.arange(len(low)) * 0.7
tick = [0]

def command():
    tick[0] += 1
    wave = np.sin(2 * np.pi * tick[0] * 0.02 + phase) + 0.1 * rng.standard_normal(len(low))
    pub.publish(Float64MultiArray(data=np.clip(mid + 0.6 * half * wave, low, high).tolist()))

node.create_timer(0.02, command)
''' + SPIN


# The graphs below start the scripts above as a robot's own processes, each with its log.
SCRIPTS = '''
def script(name, *args):
    return subprocess.Popen([sys.executable, str(OUT / f'{name}.py'), *map(str, args)],
                            stdout=open(OUT / f'{name}.log', 'w'), stderr=subprocess.STDOUT)
'''


def short_quadruped(out: Path) -> Path:
    """config/quadruped.yaml at H = HORIZON and M = EPISODES, under a name of its own, with
    rewards of both signs: the tiny budget's critic has barely moved from 0, which the seed
    health check then finds inside the returns the rewards allow (with the shipped rewards,
    all positive, it rightly calls that critic unfinished and keeps no checkpoint)."""
    spec = yaml.safe_load((REPO / 'config' / 'quadruped.yaml').read_text())
    spec.update(name='quadruped_short', horizon=HORIZON, episodes_per_deployment=EPISODES,
                reward={'forward_velocity': {'weight': 0.3, 'target': 0.5, 'sigma': 0.25},
                        'action_rate': {'weight': 5.0}})
    path = out / 'quadruped_short.yaml'
    path.write_text(yaml.safe_dump(spec))
    return path


@needs_netns
def test_a_robot_defined_in_yaml_records_validates_trains_and_deploys(tmp_path: Path,
                                                                      private_cache: None):
    task_yaml = short_quadruped(tmp_path)
    task = get_task(str(task_yaml))
    (tmp_path / 'robot.py').write_text(ROBOT)
    (tmp_path / 'controller.py').write_text(CONTROLLER)
    run_graph(SCRIPTS + textwrap.dedent(f'''
        robot = script('robot', '{task_yaml}', OUT / 'received_recording.json')
        controller = script('controller', '{task_yaml}')
        logger = start('logger', 'cospa_ros.logger_node', f'output_dir:={{OUT}}/archive')
        # the logger must hear the robot and its controller before a deployment starts
        wait_for(lambda: log_has('logger', '/joint_states: 1 publisher') and
                 log_has('logger', '/commands: 1 publisher'), 30, 'the logger to match')
        for deployment in range({DEPLOYMENTS}):
            episodes = start(f'episodes{{deployment}}', 'cospa_ros.episode_node',
                             'task:={task_yaml}', f'output_dir:={{OUT}}/archive', 'mode:=count')
            assert episodes.wait(timeout=60) == 0, f'episode node {{deployment}} failed'
            bag = OUT / f'archive/deployment_{{deployment:05d}}/metadata.yaml'
            wait_for(bag.exists, 20, f'bag {{deployment}}')
        for p in (controller, logger, robot):
            p.send_signal(signal.SIGINT)
            assert p.wait(timeout=30) == 0
    '''), tmp_path, domain=82, timeout=300)

    archive = tmp_path / 'archive'
    assert validate_archive(archive, task=task) == []
    d = read_archive(archive, task=task, progress=False).deployments
    assert d.shape == (DEPLOYMENTS, EPISODES, HORIZON)
    # H commands an episode, each a transition but where the robot's and the controller's
    # timers slipped past each other (a command superseded before a new state came)
    steps = np.asarray(d.mask).sum(-1)
    assert steps.min() >= HORIZON // 2 and steps.mean() >= 0.8 * HORIZON, steps
    assert np.isnan(np.asarray(d.hidden)).all()        # a robot records no z

    run = tmp_path / 'run'
    trained = subprocess.run(
        [sys.executable, '-m', 'cospa_ros.cli', 'train', '--bags', str(archive), '--task',
         str(task_yaml), '--budget', 'tiny', '--methods', 'cospa', '--seeds', '2', '--out',
         str(run), '--quiet', '--workers', '1'],
        cwd=REPO, capture_output=True, text=True, timeout=600)
    assert trained.returncode == 0, trained.stdout[-3000:] + trained.stderr[-3000:]
    checkpoint = run / 'checkpoints' / 'cospa'
    assert checkpoint.is_dir(), 'no healthy COSPA seed of 2 at the tiny budget'

    run_graph(SCRIPTS + textwrap.dedent(f'''
        robot = script('robot', '{task_yaml}', OUT / 'received_deployed.json')
        field = subprocess.Popen([sys.executable, '-m', 'cospa_ros.cli', 'launch', 'field',
                                  '--task', '{task_yaml}', '--output-dir', str(OUT / 'deployed'),
                                  '--checkpoint', '{checkpoint}'],
                                 stdout=open(OUT / 'field.log', 'w'), stderr=subprocess.STDOUT)
        assert field.wait(timeout=120) == 0, 'cospa launch field failed'
        robot.send_signal(signal.SIGINT)
        assert robot.wait(timeout=30) == 0
    '''), tmp_path, domain=83, timeout=300)

    received = json.loads((tmp_path / 'received_deployed.json').read_text())
    assert len(received) >= EPISODES * HORIZON
    commands = np.array(received)
    assert commands.shape[1:] == (len(task.joint_names),)
    low = np.array([j['lower'] for j in yaml.safe_load(task_yaml.read_text())['joints']])
    high = np.array([j['upper'] for j in yaml.safe_load(task_yaml.read_text())['joints']])
    assert ((commands >= low - 1e-9) & (commands <= high + 1e-9)).all()
    assert validate_archive(tmp_path / 'deployed', task=task) == []
