"""The policy node's code-only mode: each episode's code, once, at its start; no commands.

In process: `EpisodeCodes` over the node's own controller (a tiny 1D-Goal COSPA at a control
rate) gives the zero-window forecast at the first episode's start, holds the next code back
while the worker encodes the episode that just ended, then gives the worker's prediction, the
input the controller then acts on, once. In a ROS graph on loopback (its own netns, domain 10):
the node with `code_only` beside the simulator in real time publishes one code per episode,
each after its episode's start and before the next one's, and has no /commands or
/cospa/command_stamp publisher, and no /cospa/estop. A lockstep or blind code-only node is
refused, and so is one with blend_periods, rate_limit or max_tilt.
"""
from __future__ import annotations

import json
import logging
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, needs_netns, run_graph

from cospa_core.policy.deployed import load_policy
from cospa_ros.code_only import EpisodeCodes
from cospa_ros.contract import DEPLOYMENT_START, EPISODE_END, EPISODE_START, EpisodeEvent
from cospa_ros.policy_core import ConfigureError, PolicySettings, configure_controller

H = 10


def test_one_code_per_episode_once_the_worker_is_done(tiny_goal1d_cospa: Path) -> None:
    settings = PolicySettings(checkpoint=str(tiny_goal1d_cospa), control_rate=50.0,
                              code_only=True)
    controller = configure_controller(settings, logging.getLogger('test'))
    codes = EpisodeCodes(controller)
    controller.activate(0)
    policy = controller.policy
    codes.on_event(EpisodeEvent(DEPLOYMENT_START, 0))
    assert codes.take() is None                       # no episode has started
    got, reports = [], []
    for episode in range(3):
        codes.on_event(EpisodeEvent(EPISODE_START, 0, episode))
        if episode:                                   # the episode before is being encoded
            assert controller.encoding == 1 and codes.take() is None
        deadline = time.monotonic() + 30
        while (code := codes.take()) is None and time.monotonic() < deadline:
            reports += controller.take_reports()      # adopts the worker's results
            time.sleep(0.005)
        got.append(code)
        assert codes.take() is None                   # once per episode
        np.testing.assert_array_equal(code, controller.episode_input())
        for k in range(H + 1):
            controller.on_state(['x'], [0.1 * k - 0.5], [], 0, None, k + 1)
            controller.tick(0)
            controller.on_reward(-0.1)
        codes.on_event(EpisodeEvent(EPISODE_END, 0, episode))
    controller.close()
    np.testing.assert_allclose(got[0], policy.predict(np.zeros((0, policy.latent_dim))),
                               rtol=1e-6)
    for code, report in zip(got[1:], reports, strict=False):
        np.testing.assert_array_equal(code, report.next_input)
    assert len(reports) == 2 and not np.allclose(got[0], got[1])


def test_a_code_only_node_needs_a_control_rate_and_a_code() -> None:
    ant = REPO / 'policies' / 'ant_weight'
    with pytest.raises(ConfigureError, match='code_only needs control_rate'):
        configure_controller(PolicySettings(checkpoint=str(ant), code_only=True),
                             logging.getLogger('test'))
    with pytest.raises(ConfigureError, match='a behaviour policy has no episode code'):
        configure_controller(PolicySettings(checkpoint=str(ant), code_only=True,
                                            control_rate=20.0), logging.getLogger('test'))
    for shaping in ({'blend_periods': 10}, {'rate_limit': 0.1}, {'max_tilt': 0.5}):
        with pytest.raises(ConfigureError, match=f'code_only refuses {next(iter(shaping))}: '
                           '.* commands the robot never received'):
            configure_controller(PolicySettings(checkpoint=str(ant), code_only=True,
                                                control_rate=20.0, **shaping),
                                 logging.getLogger('test'))


@needs_netns
def test_over_ros_one_code_per_episode_at_its_start_and_no_commands(
        tiny_goal1d_cospa: Path, tmp_path: Path) -> None:
    run_graph('CHECKPOINT = ARGS[0]\n' + textwrap.dedent('''
        from std_msgs.msg import Float64MultiArray, String
        from cospa_ros.node_runtime import DATA_QOS, EPISODE_QOS
        policy = start('policy', 'cospa_ros.policy_node', f'checkpoint:={CHECKPOINT}',
                       'code_only:=true', 'control_rate:=25.0', 'backend:=onnx')
        rclpy.init()
        mon = rclpy.create_node('monitor')
        got = {'codes': [], 'starts': [], 'commands': 0}

        def on_event(msg):
            if json.loads(msg.data)['event'] == 'episode_start':
                got['starts'].append(time.monotonic())

        def on_command(msg):
            got['commands'] += 1
        codes = mon.create_subscription(Float64MultiArray, '/cospa/predicted_code',
                                        lambda m: got['codes'].append((time.monotonic(),
                                                                       list(m.data))), 10)
        events = mon.create_subscription(String, '/cospa/episode', on_event, EPISODE_QOS)
        mon.create_subscription(Float64MultiArray, '/commands', on_command, DATA_QOS)
        ex = SingleThreadedExecutor()
        ex.add_node(mon)
        # Both sides: the monitor's subscription has the policy's publisher, and the policy's
        # publisher has the monitor's subscription (its log says so), or a first code is lost.
        spin_until(ex, lambda: codes.get_publisher_count() >= 1
                   and log_has('policy', '/cospa/predicted_code: 1 subscription(s) matched'),
                   60, "the policy's code topic")
        # At half real time: 25 steps a second, the node's control rate, 0.8 s an episode.
        sim = start('sim', 'sim_nodes.sim_node', 'task:=goal1d', 'mode:=realtime',
                    'real_time_factor:=0.5', 'episodes:=3', 'horizon:=20', 'start_delay:=2.0')
        spin_until(ex, lambda: events.get_publisher_count() >= 1, 60, 'the episode topic')
        spin_until(ex, lambda: sim.poll() is not None, 120, 'the simulator to finish')
        assert sim.returncode == 0, 'sim rc'
        spin_for(ex, 2.0)
        got['command_publishers'] = mon.count_publishers('/commands')
        got['stamp_publishers'] = mon.count_publishers('/cospa/command_stamp')
        got['estop'] = (mon.count_subscribers('/cospa/estop')
                        + sum(n == '/cospa/estop' for n, _ in mon.get_service_names_and_types()))
        policy.send_signal(signal.SIGINT)
        got['policy_rc'] = policy.wait(timeout=30)
        (OUT / 'got.json').write_text(json.dumps(got))
    '''), tmp_path, domain=10, timeout=200, args=[str(tiny_goal1d_cospa)])

    got = json.loads((tmp_path / 'got.json').read_text())
    log = (tmp_path / 'policy.log').read_text()
    assert got['policy_rc'] == 0 and 'Traceback' not in log
    assert 'backend onnx, code only' in log and '(code only)' in log
    assert got['command_publishers'] == got['stamp_publishers'] == got['commands'] == 0
    assert got['estop'] == 0                          # no e-stop topic or service to mislead
    starts, (times, codes) = got['starts'], zip(*got['codes'], strict=True)
    assert len(starts) == len(codes) == 3, (starts, got['codes'])
    # Each code after its episode's start, and before the next one's (episodes of 0.8 s). The
    # monitor hears the two topics on their own ways: a code that is ready at the start may be
    # taken before the start that caused it (by a fraction of a millisecond, measured).
    assert all(start - 0.05 <= t for start, t in zip(starts, times, strict=True))
    assert all(t < start for t, start in zip(times, starts[1:], strict=False))
    policy = load_policy(tiny_goal1d_cospa)
    np.testing.assert_allclose(codes[0], policy.predict(np.zeros((0, policy.latent_dim))),
                               rtol=1e-5, atol=1e-6)
    assert not np.allclose(codes[1], codes[0])        # the first episode's context
