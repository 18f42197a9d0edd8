"""The policy node with a real (tiny) checkpoint: the fault tests.

In process: the drift alarm (out-of-support z fires it, in-support z does not) and a context
primed from an archive. In real graphs on loopback, each in its own netns: lockstep against
the simulator (s_H unanswered, context, monitoring, a quiet end, SIGINT); a
robot-like client at a control rate (lifecycle transitions through the change_state service,
bad states dropped, the watchdog within 2 control periods, SIGTERM and its safe command);
refused checkpoints (one error line, exit 2, no traceback).
"""
from __future__ import annotations

import json
import logging
import re
import shutil
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO, needs_netns, run_in_netns
from helpers import run_graph as helpers_run_graph

from cospa_core.deployments import Deployments
from cospa_core.policy.deployed import load_policy
from cospa_core.tasks.point_mass import PointMassTask
from cospa_core.tasks.registry import get_task
from cospa_ros.policy_context import context_codes_from_archive
from cospa_ros.policy_modes import LockstepController


def run_graph(script: str, out: Path, checkpoint: Path, domain: int, timeout: float) -> None:
    """helpers.run_graph with the checkpoint as CHECKPOINT."""
    helpers_run_graph('CHECKPOINT = ARGS[0]\n' + textwrap.dedent(script), out, domain, timeout,
                      [str(checkpoint)])


def random_episodes(task: PointMassTask, hidden: np.ndarray, seed: int) -> Deployments:
    """Deployments [N, M] played with uniform random commands (no behaviour TD3: cheap), the
    encoder's training distribution for `checkpoint`."""
    import jax

    from cospa_core.sim.point_mass import rollout

    def act(obs: jax.Array, episode_input: jax.Array, key: jax.Array) -> jax.Array:
        return jax.random.uniform(key, (task.act_dim,), minval=-task.max_action,
                                  maxval=task.max_action)
    return rollout(task, act, jax.random.key(seed), np.asarray(hidden, np.float32)).to_numpy()


@pytest.fixture(scope='module')
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One seed of COSPA at the tiny budget on 40 random-command goal1d deployments, no z."""
    import jax

    from cospa_core.policy.deployed import save_policy_checkpoint
    from cospa_core.tasks.schedules import sample_hidden_parameters
    from cospa_core.training.configs import default_config
    from cospa_core.training.pipeline import fit

    task = get_task('goal1d')
    config = default_config(task, 'tiny', n_deployments=40, seeds=1)
    hidden = sample_hidden_parameters(jax.random.key(1), task.schedule, 40,
                                      task.episodes_per_deployment, False)
    d = random_episodes(task, hidden, seed=2)
    d = d._replace(hidden=np.full_like(d.hidden, np.nan))   # as a robot records it
    results, _ = fit(task, d, config, ('cospa',), jax.random.key(0), progress=False)
    path = tmp_path_factory.mktemp('policy') / 'cospa'
    return save_policy_checkpoint(path, task, config, results['cospa'], [0])


# -- in process ----------------------------------------------------------------------------------

def test_drift_alarm_fires_out_of_support_and_stays_quiet_in_support(checkpoint: Path) -> None:
    """Episodes under the schedule's z (-1, 1) stay under the threshold, z = +-6 exceed it."""
    policy = load_policy(checkpoint)

    def episodes(z: float) -> Deployments:
        return random_episodes(policy.task, np.full((1, 4), z), seed=int(abs(z) * 10) + 7)

    def distances(d: Deployments) -> list[float]:
        return [policy.drift_distance(policy.encode(d.obs[0, i], d.action[0, i],
                                                    d.reward[0, i], d.next_obs[0, i]))
                for i in range(d.obs.shape[1])]

    in_support = distances(episodes(-1.0)) + distances(episodes(1.0))
    out_of_support = distances(episodes(6.0)) + distances(episodes(-6.0))
    assert max(in_support) <= policy.drift_threshold < min(out_of_support), \
        (in_support, policy.drift_threshold, out_of_support)

    # The controller raises it from an episode it drives itself under z = 6.
    c = LockstepController(policy, logging.getLogger('test'))
    c.activate(0)
    obs = np.array([0.5], np.float32)
    command = c.on_state(['x'], obs, [], 0)
    while command is not None:
        obs, reward = policy.task.step(obs, np.asarray(command, np.float32), 6.0)
        c.on_reward(float(reward))
        command = c.on_state(['x'], np.asarray(obs), [], 0)
    deadline, reports = time.monotonic() + 30, []
    while not reports and time.monotonic() < deadline:
        reports = c.take_reports()
        time.sleep(0.01)
    assert reports[0].drift_distance > policy.drift_threshold and c.status(0).drift_alarm
    assert 'drift alarm' in c.status(0).conditions
    c.close()


def test_context_primed_from_an_archive(checkpoint: Path, tmp_path: Path,
                                        private_cache: None) -> None:
    from cospa_ros.bag_format import write_deployments

    policy = load_policy(checkpoint)
    task = policy.task
    hidden = np.tile(np.array([-1.0, 1.0], np.float32), (1, task.episodes_per_deployment // 2))
    d = random_episodes(task, hidden, seed=3)
    write_deployments(d, task, tmp_path / 'bags', progress=False)
    codes = context_codes_from_archive(policy, tmp_path / 'bags')
    assert codes.shape == (policy.n_context, policy.latent_dim)
    last = policy.encode(d.obs[0, -1], d.action[0, -1], d.reward[0, -1], d.next_obs[0, -1])
    np.testing.assert_allclose(codes[-1], last, rtol=1e-5, atol=1e-5)
    c = LockstepController(policy, logging.getLogger('test'), context=codes)
    assert c.status(0).conditions == ['inactive']   # primed: no "no context yet"
    np.testing.assert_allclose(c.episode_input(), policy.predict(codes), rtol=1e-5, atol=1e-6)
    c.close()


def test_a_context_archive_of_other_dynamics_is_refused(tmp_path: Path) -> None:
    """Same joints (x, y), another drift: a goal encoder would code wind episodes as nothing."""
    from types import SimpleNamespace

    from helpers import make_deployments, small_task

    from cospa_core.tasks.registry import TASKS
    from cospa_ros.bag_format import write_deployments
    goal2d = small_task(TASKS['goal2d'])
    write_deployments(make_deployments(goal2d, 2), goal2d, tmp_path / 'goal', progress=False)
    with pytest.raises(ValueError, match='an archive of goal2d dynamics .* trained on wind2d'):
        context_codes_from_archive(SimpleNamespace(task=TASKS['wind2d']), tmp_path / 'goal')


# -- graphs in a network namespace ---------------------------------------------------------------

def test_a_stop_during_autostart_configure_is_no_activation_and_a_second_one_interrupts(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A SIGINT while the autostart configure runs: no activate after it, the spin returns; the
    first signal's handler gives the next one the default (KeyboardInterrupt)."""
    import signal
    from types import SimpleNamespace

    from rclpy.lifecycle import TransitionCallbackReturn

    from cospa_ros import node_runtime, policy_node
    calls: list[str] = []

    class Node:
        def get_parameter(self, name: str) -> SimpleNamespace:
            return SimpleNamespace(value=True)

        def trigger_configure(self) -> TransitionCallbackReturn:
            calls.append('configure')
            node_runtime.request_stop(signal.SIGINT)
            return TransitionCallbackReturn.SUCCESS

        def trigger_activate(self) -> TransitionCallbackReturn:
            calls.append('activate')
            return TransitionCallbackReturn.SUCCESS

    monkeypatch.setattr(node_runtime, 'SingleThreadedExecutor', lambda: SimpleNamespace(
        add_node=lambda node: None, spin_once=lambda timeout_sec: calls.append('spin')))
    previous, interval = signal.getsignal(signal.SIGINT), sys.getswitchinterval()
    try:
        signal.signal(signal.SIGINT, node_runtime.request_stop)
        policy_node.spin(Node())
        assert calls == ['configure'] and node_runtime.stop_requested()
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    finally:
        signal.signal(signal.SIGINT, previous)
        node_runtime._STOP.clear()
        sys.setswitchinterval(interval)


@needs_netns
def test_lockstep_with_the_simulator_context_monitoring_and_a_quiet_end(
        checkpoint: Path, tmp_path: Path) -> None:
    """3 episodes of 10 steps (the sim's horizon, not the checkpoint's 50): every state but
    s_H answered, a return and a predicted code per episode, diagnostics from "no context
    yet" to "ok"; once the sim has ended its deployment and exited, no state is stale and
    SIGINT sends no command (none awaits one), so the run ends without a warning."""
    run_graph('''
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import Float64, Float64MultiArray
        from cospa_ros.node_runtime import DATA_QOS
        policy = start('policy', 'cospa_ros.policy_node', f'checkpoint:={CHECKPOINT}',
                       'state_timeout:=1.0', 'command_subscribers:=2')  # the sim and this
        rclpy.init()
        mon = rclpy.create_node('monitor')
        got = {'commands': [], 'returns': [], 'codes': [], 'diagnostics': []}
        subscriptions = [
            mon.create_subscription(Float64MultiArray, '/commands', lambda m: got['commands']
                                    .append((time.monotonic(), list(m.data))), DATA_QOS),
            mon.create_subscription(Float64, '/cospa/episode_return',
                                    lambda m: got['returns'].append(m.data), 10),
            mon.create_subscription(Float64MultiArray, '/cospa/predicted_code',
                                    lambda m: got['codes'].append(list(m.data)), 10),
            mon.create_subscription(DiagnosticArray, '/diagnostics', lambda m: got['diagnostics']
                                    .append([(ord(s.level), s.message) for s in m.status]), 10)]
        ex = SingleThreadedExecutor()
        ex.add_node(mon)
        # Every count below is exact: the monitor hears the policy node before the sim starts.
        spin_until(ex, lambda: all(s.get_publisher_count() >= 1 for s in subscriptions), 60,
                   "the policy node's topics")
        def state_reliability():  # lockstep: reliable, since a lost state stalls the sim
            return [info.qos_profile.reliability.name for info in
                    mon.get_subscriptions_info_by_topic('/joint_states')
                    if info.node_name == 'policy_node']
        spin_until(ex, state_reliability, 30, "the policy node's state subscription")
        got['state_reliability'] = state_reliability()
        sim = start('sim', 'sim_nodes.sim_node', 'task:=goal1d', 'episodes:=3',
                    'horizon:=10', 'start_delay:=3.0')
        spin_until(ex, lambda: sim.poll() is not None, 120, 'the simulator to finish')
        assert sim.returncode == 0, 'sim rc'
        spin_for(ex, 2.5)
        policy.send_signal(signal.SIGINT)
        got['policy_rc'] = policy.wait(timeout=30)
        (OUT / 'got.json').write_text(json.dumps(got))
    ''', tmp_path, checkpoint, domain=41, timeout=200)

    got = json.loads((tmp_path / 'got.json').read_text())
    policy_log, sim_log = (tmp_path / 'policy.log').read_text(), (tmp_path / 'sim.log').read_text()
    assert got['policy_rc'] == 0 and 'Traceback' not in policy_log
    assert got['state_reliability'] == ['RELIABLE']
    assert 'ignored' not in sim_log          # no command without a state awaiting one
    # 10 commands per episode (none for s_H), and after the deployment's end none: no stale
    # state's safe command (2.5 s > state_timeout), none at SIGINT.
    _, commands = zip(*got['commands'], strict=True)
    assert len(commands) == 3 * 10
    assert all(0 < abs(c[0]) <= 0.1 for c in commands)
    assert len(got['returns']) == 3 and all(r < 0 for r in got['returns'])
    assert len(got['codes']) == 3 and len({len(c) for c in got['codes']}) == 1
    messages = [s[0][1] for s in got['diagnostics']]
    assert 'no context yet' in messages[0]
    assert 'ok' in messages[1:]                                    # context after episode 0
    # (stale only while waiting for the simulator's first state:) none after the run's end
    assert messages[-1] in ('ok', 'drift alarm')                 # a drift alarm may be raised
    assert 'stale state' not in ''.join(messages[messages.index('ok'):])
    assert 'stale state' not in policy_log
    assert [line for line in policy_log.splitlines()    # a drift alarm may be raised
            if 'WARN' in line and 'drift alarm' not in line] == [], policy_log


@needs_netns
def test_control_rate_commands_carry_their_states_stamps_into_a_realtime_bag(
        checkpoint: Path, tmp_path: Path) -> None:
    """Against the simulator in realtime mode (2 states a control step, jittered steps), with
    the logger: /cospa/command_stamp follows each command, every nonzero stamp names a
    JointState of the bag, and the deployment validates and reads by the pairing rule."""
    from helpers import read_bag

    from cospa_ros.bag_format import read_archive, validate_archive
    from cospa_ros.bag_format.cdr import TYPESTORE
    from cospa_ros.bag_format.storage import read_storage
    from cospa_ros.contract import COMMAND_STAMP_TOPIC, COMMANDS_TOPIC, JOINT_STATES_TOPIC

    run_graph('''
        logger = start('logger', 'cospa_ros.logger_node', f'output_dir:={OUT}/archive')
        policy = start('policy', 'cospa_ros.policy_node', f'checkpoint:={CHECKPOINT}',
                       'control_rate:=100.0', 'state_timeout:=1.0', 'command_subscribers:=2')
        # The policy holds its commands until /commands has the logger's subscription as the
        # policy sees it; both sides have matched once the logger says so. No command flows
        # before the simulator's states (whose events may still reach the logger late).
        wait_for(lambda: all(log_has('logger', f'{topic}: 1 publisher(s) matched')
                             for topic in ('/commands', '/cospa/command_stamp')), 30,
                 "the logger's readers of the policy's topics to match")
        sim = start('sim', 'sim_nodes.sim_node', 'task:=goal1d', 'mode:=realtime',
                    'real_time_factor:=2.0', 'state_rate:=2', 'step_jitter:=0.2',
                    'episodes:=3', 'horizon:=10', 'wait_for_subscribers:=2')
        wait_for(lambda: sim.poll() is not None, 150, 'the simulator to finish')
        assert sim.returncode == 0, 'sim rc'
        time.sleep(1.0)
        # The controller stops before its recorder, as on a robot, so that the logger hears
        # its last command and that command's stamp.
        policy.send_signal(signal.SIGINT)
        assert policy.wait(timeout=30) == 0, 'policy rc'
        logger.send_signal(signal.SIGINT)
        assert logger.wait(timeout=30) == 0, 'logger rc'
    ''', tmp_path, checkpoint, domain=43, timeout=240)

    archive = tmp_path / 'archive'
    assert validate_archive(archive) == []
    d = read_archive(archive, cache=False, progress=False).deployments
    assert d.mask.shape[:2] == (1, 3) and (d.mask.sum(-1) >= 5).all()
    messages, types, _ = read_bag(archive / 'deployment_00000')
    decoded = {topic: [TYPESTORE.deserialize_cdr(raw, types[topic])
                       for x, _, raw in messages if x == topic]
               for topic in (COMMAND_STAMP_TOPIC, JOINT_STATES_TOPIC)}
    # By publication (the DDS source timestamps, which the bag keeps as the MCAP publish
    # times, each before its reception), each command is followed by its stamp; by bag time a
    # loaded machine may swap the two, and the reader pairs them by publish time.
    raw = read_storage(archive / 'deployment_00000', salvage=False)
    assert all((raw.published[t] < raw.times[t]).all() for t in (COMMANDS_TOPIC,
                                                                  COMMAND_STAMP_TOPIC))
    order = [topic for _, topic in sorted(
        [(t, COMMANDS_TOPIC) for t in raw.published[COMMANDS_TOPIC]]
        + [(t, COMMAND_STAMP_TOPIC) for t in raw.published[COMMAND_STAMP_TOPIC]])]
    assert order == [COMMANDS_TOPIC, COMMAND_STAMP_TOPIC] * (len(order) // 2)
    recorded = {m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                for m in decoded[JOINT_STATES_TOPIC]}
    named = [m.stamp.sec * 10**9 + m.stamp.nanosec for m in decoded[COMMAND_STAMP_TOPIC]]
    # 3 episodes of 10 steps at the command rate: about 30 commands lie in the deployment's
    # bag (the timer drifts against the jittered steps by one now and then), each stamped
    assert len(named) >= 25 and all(stamp in recorded for stamp in named if stamp)


@needs_netns
def test_control_rate_lifecycle_bad_states_watchdog_and_sigterm(checkpoint: Path,
                                                                 tmp_path: Path) -> None:
    """A robot-like client at 50 Hz drives the node's lifecycle through its services. Its
    driver publishes best effort (sensor-data QoS), which a reliable subscription never
    matches, and stamps its states but one."""
    rate, timeout = 20.0, 0.1
    run_graph(f'''
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState, GetState
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from cospa_ros.node_runtime import BEST_EFFORT_QOS, DATA_QOS
        policy = start('policy', 'cospa_ros.policy_node', f'checkpoint:={{CHECKPOINT}}',
                       'control_rate:={rate}', 'state_timeout:={timeout}', 'autostart:=false',
                       'max_tilts:=0.5')  # a typo: warned of, with the name it is nearest
        rclpy.init()
        mon = rclpy.create_node('robot')
        commands, sent = [], {{'last': None}}

        def subscribe_commands(into):
            return mon.create_subscription(
                Float64MultiArray, '/commands',
                lambda m: into.append((time.monotonic(), list(m.data))), DATA_QOS)
        driver = subscribe_commands(commands)
        state_pub = mon.create_publisher(JointState, '/joint_states', BEST_EFFORT_QOS)
        mode = {{'publish': True, 'bad': []}}

        def publish_state():
            if not mode['publish']:
                return
            names, position, stamped = (mode['bad'].pop(0) if mode['bad'] else
                                        (['x'], [0.5], True))
            msg = JointState(name=names, position=position)
            if stamped:
                msg.header.stamp = mon.get_clock().now().to_msg()
            state_pub.publish(msg)
            sent['last'] = time.monotonic()
        mon.create_timer(1 / 50, publish_state)
        change = mon.create_client(ChangeState, '/policy_node/change_state')
        get_state = mon.create_client(GetState, '/policy_node/get_state')
        ex = SingleThreadedExecutor()
        ex.add_node(mon)
        result = {{}}

        def call(client, request, what):
            future = client.call_async(request)
            spin_until(ex, future.done, 120, what)
            return future.result()

        def transition(tid, what):
            return call(change, ChangeState.Request(transition=Transition(id=tid)), what).success

        def state_label():
            return call(get_state, GetState.Request(), 'get_state').current_state.label

        spin_until(ex, lambda: change.service_is_ready() and get_state.service_is_ready(), 60,
                   'the lifecycle services')
        result['initial'] = state_label()
        # An outside manager's transition that the state does not offer: refused, not fatal.
        result['activate_first'] = transition(Transition.TRANSITION_ACTIVATE, 'early activate')
        result['after_early_activate'] = state_label()
        result['configure'] = transition(Transition.TRANSITION_CONFIGURE, 'configure')
        result['after_configure'] = state_label()
        spin_until(ex, lambda: state_pub.get_subscription_count() > 0 and
                   driver.get_publisher_count() > 0, 30, 'the state and command matches')
        spin_for(ex, 3.0)  # states flow, and an inactive node must answer none of them
        result['inactive_commands'] = len(commands)
        result['activate'] = transition(Transition.TRANSITION_ACTIVATE, 'activate')
        spin_for(ex, 2.0)
        mode['bad'] = [(['x'], [float('nan')], True), (['x'], [0.5, 0.5], True),
                       (['y'], [0.5], True), (['x'], [0.5], False)]
        spin_for(ex, 1.0)
        result['active_commands'] = [c for _, c in commands]
        mode['publish'] = False
        spin_for(ex, 1.0)
        result['stop'] = sent['last']
        result['stale_commands'] = [(t, c) for t, c in commands if t > sent['last']]
        mode['publish'] = True
        spin_for(ex, 1.0)
        n = len(commands)
        result['resumed'] = [c for _, c in commands[-5:]]
        # The robot's driver restarts: the commands computed meanwhile are not replayed.
        mon.destroy_subscription(driver)
        spin_for(ex, 1.5)
        k = len(commands)
        driver = subscribe_commands(commands)
        spin_until(ex, lambda: len(commands) > k, 30, 'the restarted driver')
        spin_for(ex, 1.0)
        result['after_restart'] = [t - commands[k][0] for t, _ in commands[k:]]
        result['deactivate'] = transition(Transition.TRANSITION_DEACTIVATE, 'deactivate')
        result['deactivated_at'] = time.monotonic()
        spin_for(ex, 1.5)
        result['after_deactivate'] = commands[n:]
        result['cleanup'] = transition(Transition.TRANSITION_CLEANUP, 'cleanup')
        result['after_cleanup'] = state_label()
        result['reconfigure'] = (transition(Transition.TRANSITION_CONFIGURE, 'configure') and
                                 transition(Transition.TRANSITION_ACTIVATE, 'activate'))
        n = len(commands)
        spin_for(ex, 2.0)
        result['reactivated_commands'] = len(commands) - n
        n = len(commands)
        policy.send_signal(signal.SIGTERM)
        result['rc'] = policy.wait(timeout=30)
        spin_for(ex, 1.0)
        result['at_exit'] = [c for _, c in commands[n:]]
        (OUT / 'result.json').write_text(json.dumps(result))
    ''', tmp_path, checkpoint, domain=42, timeout=240)

    r = json.loads((tmp_path / 'result.json').read_text())
    log = (tmp_path / 'policy.log').read_text()
    assert r['initial'] == 'unconfigured' and r['configure'] and r['after_configure'] == \
        'inactive'
    assert not r['activate_first'] and r['after_early_activate'] == 'unconfigured'
    assert "unknown parameter 'max_tilts', ignored: did you mean 'max_tilt'?" in log
    assert "transition 3 refused: the node's current state does not offer it" in log
    assert r['inactive_commands'] == 0                   # configured: no commands yet
    assert r['activate'] and len(r['active_commands']) >= 2.0 * rate
    assert all(c != [0.0] and abs(c[0]) <= 0.1 for c in r['active_commands'])
    # each bad state has a reason of its own, and each new reason is logged at once
    assert log.count('dropped a state') == 3 and 'NaN' in log
    assert 'JointState has 2 positions for 1 names' in log and "joint names ['y']" in log
    # an unstamped state is taken, and warned of: its recording would be refused
    assert log.count('header.stamp is zero; the bag reader refuses') == 1
    # Watchdog: the first safe command within 2 control periods of the state turning stale,
    # then one every period; no policy command from a stale state.
    after_stop = r['stale_commands']
    first = next(i for i, (_, c) in enumerate(after_stop) if c == [0.0])
    assert all(t <= r['stop'] + timeout + 1 / rate for t, _ in after_stop[:first])
    safe = after_stop[first:]
    assert all(c == [0.0] for _, c in safe)
    assert safe[0][0] - (r['stop'] + timeout) <= 2 / rate, safe[0][0] - r['stop']
    assert len(safe) >= 0.5 * rate * (1.0 - timeout)
    assert all(c != [0.0] for c in r['resumed'])           # commanding again
    # After the driver's restart, the latest command at once, then one a period: no burst of
    # the ~30 computed while no one listened.
    assert sum(t < 0.5 / rate for t in r['after_restart']) <= 2, r['after_restart'][:10]
    assert len(r['after_restart']) >= 0.5 * rate
    # Deactivated: the safe command once, then silence. Policy commands sent while the request
    # was in flight may still arrive, but none after the safe command or after the reply.
    assert r['deactivate']
    *in_flight, (_, last) = r['after_deactivate']
    assert last == [0.0]
    assert all(c != [0.0] and t <= r['deactivated_at'] + 1 / rate for t, c in in_flight)
    assert r['cleanup'] and r['after_cleanup'] == 'unconfigured'
    assert r['reconfigure'] and r['reactivated_commands'] >= rate
    # SIGTERM while commanding: the safe command goes out last, before a clean exit.
    *in_flight, last = r['at_exit']
    assert last == [0.0] and all(c != [0.0] for c in in_flight)
    assert r['rc'] == 0 and 'Traceback' not in log


def _corrupt(checkpoint: Path, out: Path) -> Path:
    copy = shutil.copytree(checkpoint, out)
    data = bytearray((copy / 'arrays.npz').read_bytes())
    data[len(data) // 2] ^= 0xFF
    (copy / 'arrays.npz').write_bytes(bytes(data))
    return copy


@needs_netns
@pytest.mark.parametrize('case', ['corrupt', 'other_task', 'other_mode', 'missing'])
def test_refused_checkpoint_is_one_error_line_and_exit_2(checkpoint: Path, tmp_path: Path,
                                                         case: str) -> None:
    params = {'corrupt': [f'checkpoint:={_corrupt(checkpoint, tmp_path / "bad")}'],
              'other_task': [f'checkpoint:={checkpoint}', 'task:=goal2d'],
              'other_mode': [f'checkpoint:={checkpoint}', 'mode:=behaviour'],
              'missing': [f'checkpoint:={tmp_path / "nowhere"}']}[case]
    argv = [sys.executable, '-m', 'cospa_ros.policy_node', '--ros-args']
    for p in params:
        argv += ['-p', p]
    domain = 43 + ['corrupt', 'other_task', 'other_mode', 'missing'].index(case)
    result = run_in_netns(argv, domain, timeout=120, cwd=REPO)
    output = result.stdout + result.stderr
    assert result.returncode == 2, output
    assert 'Traceback' not in output
    errors = [line for line in output.splitlines() if 'ERROR' in line]
    assert len(errors) == 1 and 'refused' in errors[0], output
    expected = {'corrupt': 'arrays.npz', 'other_task': "['x', 'y']", 'other_mode': "'behaviour'",
                'missing': 'nowhere'}[case]
    assert expected in errors[0], errors[0]


REFUSED_PARAMETERS = [
    ('cospa_ros.policy_node', 'state_timeout:=-1.0', 'state_timeout out of range'),
    ('cospa_ros.policy_node', 'seed:=abc', "parameter 'seed'"),
    ('sim_nodes.sim_node', 'task:=nope', "unknown task 'nope'"),
    ('sim_nodes.sim_node', 'deployments:=0', 'deployments out of range'),
    ('sim_nodes.sim_node', 'first_deployment:=99999 deployments:=2', 'the ids would pass 99999'),
    ('sim_nodes.sim_node', 'task:=ant_weight gif:=/proc/none/run.gif', '/proc/none: cannot be'),
    ('sim_nodes.sim_node', 'task:=ant_weight gif:=/tmp/run.png', 'name it *.gif'),
    ('sim_nodes.sim_node', 'seed:=-1', 'seed out of range'),
    ('sim_nodes.sim_node', 'task:=ant_weight step_period:=0.01', 'steps its physics 0.05 s'),
    ('sim_nodes.random_commander', 'horizon:=-1', 'horizon out of range'),
    ('cospa_ros.logger_node', 'compress:=maybe', "parameter 'compress'"),
    ('cospa_ros.logger_node', 'output_dir:=/proc/bags', 'output_dir /proc/bags: cannot be')]


@needs_netns
@pytest.mark.parametrize(('module', 'parameter', 'named'), REFUSED_PARAMETERS)
def test_a_refused_parameter_is_one_error_line_and_exit_2(module: str, parameter: str,
                                                          named: str) -> None:
    """Of the wrong type, out of its range, or a value the node cannot use: no traceback."""
    domain = 70 + REFUSED_PARAMETERS.index((module, parameter, named))
    argv = [sys.executable, '-m', module, '--ros-args']
    for setting in parameter.split():
        argv += ['-p', setting]
    result = run_in_netns(argv, domain, timeout=120, cwd=REPO)
    output = result.stdout + result.stderr
    assert result.returncode == 2, output
    assert 'Traceback' not in output
    errors = [line for line in output.splitlines() if 'ERROR' in line]
    assert len(errors) == 1 and 'refused parameters' in errors[0] and named in errors[0], output


@needs_netns
def test_safety_over_ros_blend_rate_limit_tilt_estop_period_and_diagnostics(
        tmp_path: Path) -> None:
    """The shipped Ant behaviour policy (its exploration noise moves every command) at 20 Hz,
    driven by a robot-like client whose states come every 20 ms: the blend-in and the rate
    limit shape the first commands, a tilt and then an e-stop (a best-effort topic, then the
    service) latch the safe command until deactivate and activate, and /diagnostics names each
    latch, an invalid state's reason and the forward pass's times; the state period is warned
    of."""
    blend, rate_limit, max_tilt = 40, 0.02, 0.5
    run_graph(f'''
        import math
        from diagnostic_msgs.msg import DiagnosticArray
        from lifecycle_msgs.msg import Transition
        from lifecycle_msgs.srv import ChangeState
        from nav_msgs.msg import Odometry
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Bool, Float64MultiArray
        from std_srvs.srv import Trigger
        from cospa_core.tasks.registry import get_task
        from cospa_ros.node_runtime import DATA_QOS
        from cospa_ros.observations import fill_odometry
        policy = start('policy', 'cospa_ros.policy_node', f'checkpoint:={{CHECKPOINT}}',
                       'control_rate:=20.0', 'autostart:=false', 'blend_periods:={blend}',
                       'rate_limit:={rate_limit}', 'max_tilt:={max_tilt}', 'noise_seed:=1',
                       'state_timeout:=0.5')  # the wrong names' spell trips no stale state
        rclpy.init()
        robot = rclpy.create_node('robot')
        names = list(get_task('ant_weight').joint_names)
        commands, diagnostics, marks = [], [], {{}}
        command_sub = robot.create_subscription(
            Float64MultiArray, '/commands',
            lambda m: commands.append((time.monotonic(), list(m.data))), DATA_QOS)
        diagnostic_sub = robot.create_subscription(
            DiagnosticArray, '/diagnostics', lambda m: diagnostics.append(
                [time.monotonic(), ord(m.status[0].level), m.status[0].message,
                 {{kv.key: kv.value for kv in m.status[0].values}}]), 10)
        state_pub = robot.create_publisher(JointState, '/joint_states', DATA_QOS)
        odom_pub = robot.create_publisher(Odometry, '/odom', DATA_QOS)
        # A teleop's e-stop, published best effort: the node's subscription must match it.
        estop_pub = robot.create_publisher(Bool, '/cospa/estop', QoSProfile(
            depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        pose = {{'roll': 0.0, 'names': names}}

        def publish_state():
            stamp = robot.get_clock().now().to_msg()
            half = pose['roll'] / 2
            odom = fill_odometry(Odometry(), [0, 0, 0.55, math.sin(half), 0, 0, math.cos(half),
                                              0, 0, 0, 0, 0, 0])
            odom.header.stamp = stamp
            odom_pub.publish(odom)
            msg = JointState(name=pose['names'], position=[0.0] * 8, velocity=[0.0] * 8)
            msg.header.stamp = stamp
            state_pub.publish(msg)
        robot.create_timer(0.02, publish_state)
        change = robot.create_client(ChangeState, '/policy_node/change_state')
        estop = robot.create_client(Trigger, '/cospa/estop')
        ex = SingleThreadedExecutor()
        ex.add_node(robot)

        def call(client, request, what):
            future = client.call_async(request)
            spin_until(ex, future.done, 120, what)
            return future.result()

        def transition(tid, what):
            assert call(change, ChangeState.Request(transition=Transition(id=tid)),
                        what).success, what

        def mark(name, seconds):
            marks[name] = time.monotonic()
            spin_for(ex, seconds)

        spin_until(ex, change.service_is_ready, 60, 'the lifecycle service')
        transition(Transition.TRANSITION_CONFIGURE, 'configure')
        spin_until(ex, lambda: all(p.get_subscription_count() >= 1
                                   for p in (state_pub, odom_pub, estop_pub))
                   and command_sub.get_publisher_count() >= 1
                   and diagnostic_sub.get_publisher_count() >= 1 and estop.service_is_ready(),
                   30, 'the matches')
        spin_for(ex, 1.5)
        transition(Transition.TRANSITION_ACTIVATE, 'activate')
        mark('activated', 4.0)
        pose['names'] = ['a'] * 8                  # wrongly named states, for a moment
        spin_for(ex, 0.1)
        pose['names'] = names
        mark('invalid_done', 1.2)
        pose['roll'] = 0.8                        # tipped past max_tilt...
        mark('tilted', 0.3)
        pose['roll'] = 0.0                        # ...and upright again: still latched
        mark('upright', 1.0)
        marks['clearing'] = time.monotonic()
        transition(Transition.TRANSITION_DEACTIVATE, 'deactivate')
        transition(Transition.TRANSITION_ACTIVATE, 'activate')
        spin_for(ex, 1.0)
        estop_pub.publish(Bool(data=True))
        mark('estop_topic', 1.0)
        marks['clearing_again'] = time.monotonic()
        transition(Transition.TRANSITION_DEACTIVATE, 'deactivate')
        transition(Transition.TRANSITION_ACTIVATE, 'activate')
        spin_for(ex, 1.0)
        marks['estop_service'] = time.monotonic()
        answer = call(estop, Trigger.Request(), 'the e-stop service')
        spin_for(ex, 1.5)
        policy.send_signal(signal.SIGINT)
        rc = policy.wait(timeout=30)
        (OUT / 'got.json').write_text(json.dumps({{
            'commands': commands, 'diagnostics': diagnostics, 'marks': marks, 'rc': rc,
            'answer': [answer.success, answer.message]}}))
    ''', tmp_path, REPO / 'policies' / 'ant_weight', domain=20, timeout=240)

    got = json.loads((tmp_path / 'got.json').read_text())
    log = (tmp_path / 'policy.log').read_text()
    marks, commands = got['marks'], [(t, np.array(c)) for t, c in got['commands']]
    assert got['rc'] == 0 and 'Traceback' not in log

    def between(start: str, end: str | None = None, lag: float = 0.3) -> list[np.ndarray]:
        hi = marks[end] if end else float('inf')
        return [c for t, c in commands if marks[start] + lag < t <= hi]

    # Blend-in: the k-th of the first 40 commands is at most k/40 of an action beyond the
    # noise's reach (1.5) from the safe command (zero); then the policy's own, which goes
    # further. Rate limit: no joint moves more than 0.02 of its range [-1, 1] a period, and
    # the noise makes it bind; every command inside the bounds.
    first = [c for t, c in commands if t < marks['invalid_done']]
    steps = np.abs(np.diff(np.array(first), axis=0)).max(axis=1)
    assert all(np.abs(c).max() <= 1.5 * (k + 1) / blend + 1e-9
               for k, c in enumerate(first[:blend])), [np.abs(c).max() for c in first[:8]]
    assert max(np.abs(c).max() for c in first[blend:]) > 1.5 * 8 / blend
    assert steps.max() <= 2 * rate_limit + 1e-9 and steps.max() >= 2 * rate_limit - 1e-9
    assert all(np.abs(c).max() <= 1.0 for _, c in commands)
    # Tilt: the safe command from the tipped state on, upright or not, until deactivate and
    # activate; then the policy again, blended in anew (its first command small).
    latched = between('tilted', 'clearing')
    assert latched and all(not c.any() for c in latched)
    resumed = [c for c in between('clearing', 'estop_topic', lag=0.0) if c.any()]
    assert len(resumed) > 5 and np.abs(resumed[0]).max() <= 1.5 / blend + 1e-9
    assert 'tilt cutoff (roll 0.800 rad past max_tilt 0.5)' in log
    # E-stop, the topic, then the service: latched until deactivate and activate.
    assert all(not c.any() for c in between('estop_topic', 'clearing_again'))
    assert between('clearing_again', 'estop_service', lag=0.8)[-1].any()
    assert all(not c.any() for c in between('estop_service'))
    assert got['answer'] == [True, 'e-stop: from the /cospa/estop service']
    # Diagnostics: each latch (ERROR), the invalid state's reason (WARN), the forward pass.
    by_message = {m: (level, values) for _, level, m, values in got['diagnostics']}
    assert any(m.startswith('tilt cutoff: roll 0.800') and lv == 2
               for m, (lv, _) in by_message.items())
    assert any(m.startswith('e-stop: from /cospa/estop') and lv == 2
               for m, (lv, _) in by_message.items())
    assert any(m.startswith("invalid state: joint names ['a'") and lv == 1
               for m, (lv, _) in by_message.items()), list(by_message)
    values = got['diagnostics'][-1][3]
    assert 0 < float(values['inference_p50_ms']) <= float(values['inference_p99_ms'])
    # States every 20 ms for a task of 50 ms steps: warned of, at most every 10 s.
    periods = [(float(line.split('] [')[1]), float(m[1])) for line in log.splitlines()
               if (m := re.search(r'states come every ([0-9.]+) ms', line))]
    assert periods and all(18.0 <= p <= 22.0 for _, p in periods), periods
    warned = [t for t, _ in periods]
    assert all(b - a >= 10.0 for a, b in zip(warned, warned[1:], strict=False))
    assert log.count("joint names ['a', 'a'") == 1        # that reason, once
    assert 'may not have reached' not in log              # the exit's safe command acknowledged
