"""The simulator node's core on the legged robots: z per episode, the task's own reward, falls,
and states between two commands, without ROS (a few seconds)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cospa_core.tasks.interface import RobotState
from cospa_core.tasks.legged import MUJOCO_TASKS
from cospa_core.tasks.registry import TASKS
from cospa_ros.contract import EPISODE_END, EPISODE_START, TIMING_REALTIME, EpisodeEvent
from sim_nodes.lockstep import LockstepRun, Reward, SimTime, State


def play(run: LockstepRun, command_of) -> list[dict]:
    """Every episode of `run` as {'z', 'states', 'rewards', 'commands', 'models'}."""
    episodes, outputs, t = [], run.begin(), 0
    while True:
        for output in outputs:
            match output:
                case EpisodeEvent(event=event) if event == EPISODE_START:
                    episodes.append({'z': output.get('hidden'), 'states': [], 'rewards': [],
                                     'commands': [], 'models': []})
                case EpisodeEvent(event=event) if event == EPISODE_END:
                    assert output.get('steps') == run.task.horizon
                case Reward(value):
                    episodes[-1]['rewards'].append(value)
                case State(state):
                    episodes[-1]['states'].append(state)
        if run.done:
            return episodes
        command = command_of(t)
        episodes[-1]['models'].append(run.simulator.model)  # what this command steps
        episodes[-1]['commands'].append(run.task.command(run.task.action(command)))
        outputs, t = run.command(command), t + 1


def stacked(states: list[RobotState]) -> RobotState:
    return RobotState(*(np.stack(x) for x in zip(*states, strict=True)))


@pytest.mark.parametrize('name', sorted(MUJOCO_TASKS))   # every legged task
def test_z_changes_between_episodes_only_and_the_reward_is_the_tasks(name):
    task = dataclasses.replace(TASKS[name], horizon=8, episodes_per_deployment=6)
    run = LockstepRun(task, deployments=1)
    rng = np.random.default_rng(0)
    episodes = play(run, lambda t: rng.uniform(-1, 1, task.act_dim) if task.robot == 'ant'
                    else task.command(rng.uniform(-1, 1, task.act_dim)))
    assert [e['z'] for e in episodes] == run.hidden[0].tolist()
    assert len(set(run.hidden[0].tolist())) == 5           # the schedule's five values
    for e in episodes:
        assert len(e['models']) == task.horizon                    # never within an episode:
        assert all(m is task.model(e['z']) for m in e['models'])  # the one of its z
        states, commands = stacked(e['states']), np.stack(e['commands'])
        assert states.position.shape == (task.horizon + 1, task.act_dim)
        assert states.odometry.shape == (task.horizon + 1, 13)
        np.testing.assert_allclose(e['rewards'], task.reward(states, commands), rtol=1e-5,
                                   atol=1e-6)
    first = episodes[0]['states'][0]
    again = LockstepRun(task, deployments=1).simulator.reset(episodes[0]['z'], 0, 0)
    np.testing.assert_array_equal(first.position, again.position)   # reproducible per episode


def test_commands_are_clipped_to_the_tasks_bounds():
    task = dataclasses.replace(TASKS['ant_weight'], horizon=2, episodes_per_deployment=1)
    run = LockstepRun(task, deployments=1)
    run.begin()
    run.command(np.full(task.act_dim, 5.0))
    np.testing.assert_array_equal(run.simulator._data.ctrl, np.ones(task.act_dim))


def test_a_fallen_robot_stays_down_until_the_episodes_end():
    """Barkour at z = 4 commanded to its deepest crouch (every hip and knee action at +1) sinks
    below 0.18 m (the task's documented fall): the episode still has H steps, so a lockstep
    commander can count them, and the task's `terminated` finds the fall in the recorded
    states."""
    base = TASKS['barkour_weight']
    task = dataclasses.replace(base, horizon=150, episodes_per_deployment=1,
                               schedule=dataclasses.replace(base.schedule, values=(4.0,)))
    run = LockstepRun(task, deployments=1)
    crouch = task.command(np.tile([0.0, 1.0, 1.0], 4))
    [episode] = play(run, lambda t: crouch)
    states = stacked(episode['states'])
    fallen = task.terminated(states)
    assert fallen.any() and not fallen[0]
    first = int(np.argmax(fallen))
    assert np.all(states.odometry[first:] == states.odometry[first])   # it stays as it fell
    assert np.all(np.asarray(episode['rewards'][first:]) == 0.0)


def _same_output(a: object, b: object) -> bool:
    """Equal outputs of a run, a State's arrays bit for bit."""
    if isinstance(a, State) and isinstance(b, State):
        return a.stamp_ns == b.stamp_ns and all(
            np.array_equal(x, y) for x, y in zip(a.state, b.state, strict=True))
    return type(a) is type(b) and a == b


@pytest.mark.parametrize('k', [2, 5, 10])
def test_sub_steps_end_in_the_state_of_a_whole_control_step(k):
    """state_rate k on the Ant (frame_skip 5): k ticks a step, under the command of the step's
    first tick; the k-th tick returns what a whole step does, bit for bit, and the ticks before
    it the intermediate states, stamped k-ths of a step apart: real ones where a physics step
    ran since the tick before (2 and 3 of the 5 at k 2, one each at k 5), the same state again
    where none did (every other tick at k 10)."""
    task = dataclasses.replace(TASKS['ant_weight'], horizon=6, episodes_per_deployment=2)
    step_ns = round(task.control_dt * 1e9)
    whole = LockstepRun(task, 1, step_ns=step_ns, timing=TIMING_REALTIME)
    parts = LockstepRun(task, 1, step_ns=step_ns, timing=TIMING_REALTIME, state_rate=k)
    physics = [(j + 1) * task.frame_skip // k - j * task.frame_skip // k for j in range(k)]
    rng = np.random.default_rng(0)
    assert all(_same_output(a, b) for a, b in zip(whole.begin(), parts.begin(), strict=True))
    steps = 0
    while not whole.done:
        command = rng.uniform(-1, 1, task.act_dim)
        expected = whole.command(command)
        start = parts.time_ns
        between = [parts.tick(command if j == 0 else -command) for j in range(k - 1)]
        assert all(_same_output(a, b) for a, b in zip(expected, parts.tick(-command),
                                                      strict=True))
        for j, outputs in enumerate(between, start=1):
            assert [type(o) for o in outputs] == [SimTime, State]
            assert outputs[0].stamp_ns == outputs[1].stamp_ns == start + j * step_ns // k
        states = [o[1].state.position for o in between]
        moved = [not np.array_equal(a, b) for a, b in zip(states[:-1], states[1:], strict=True)]
        assert moved == [n > 0 for n in physics[1:k - 1]], (k, moved)
        steps += 1
    assert parts.done and steps == 2 * 6


def test_a_state_rate_in_lockstep_is_refused():
    task = dataclasses.replace(TASKS['ant_weight'], horizon=2, episodes_per_deployment=1)
    with pytest.raises(ValueError, match='state_rate 5: a lockstep run publishes one state per '
                                         'command'):
        LockstepRun(task, 1, state_rate=5)
    with pytest.raises(ValueError, match='an integer of at least 1'):
        LockstepRun(task, 1, timing=TIMING_REALTIME, state_rate=0)
