"""The policy node's `backend`: ONNX Runtime commands what the JAX backend commands.

Two controllers built by the node's own `configure_controller`, one per backend, take the same
state stream from an in-process lockstep simulator (the JAX one's commands step it): a tiny
COSPA on 1D-Goal, whose episode codes the context worker computes between episodes (`code_wait`
makes each episode's first state wait for its code, in both), and the shipped Ant behaviour
policy, a floating base with exploration noise (the same noise seed in both). Every command
agrees within 1e-5. Under a profiler, a state's whole way to its command with the ONNX backend
calls nothing of JAX. An unknown backend is refused, naming the parameter and the choices.
"""
from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import numpy as np
import pytest
from helpers import REPO

from cospa_core.policy.onnx_backend import OnnxActor
from cospa_core.tasks.registry import get_task
from cospa_ros.policy_controller import PolicyController
from cospa_ros.policy_core import ConfigureError, PolicySettings, configure_controller

ANT = REPO / 'policies' / 'ant_weight'


def controllers(checkpoint: Path, **settings: object) -> dict[str, PolicyController]:
    """One active lockstep controller per backend, as the node configures them."""
    built = {backend: configure_controller(
        PolicySettings(checkpoint=str(checkpoint), backend=backend, **settings),
        logging.getLogger(f'test.{backend}')) for backend in ('jax', 'onnx')}
    for c in built.values():
        c.activate(0)
    return built


def drive_both(c: dict[str, PolicyController], sim_task: object) -> tuple[np.ndarray, ...]:
    """One deployment of `sim_task`'s lockstep simulator, every event, reward and state to both
    controllers, stepped by the JAX one's commands: both command streams, and the episode
    input each command was computed with."""
    from cospa_ros.contract import EpisodeEvent
    from sim_nodes.lockstep import LockstepRun, Reward, State
    run = LockstepRun(sim_task, deployments=1)
    sent = {'jax': [], 'onnx': []}
    inputs = {'jax': [], 'onnx': []}
    outputs = run.begin()
    while not run.done:
        commands = {}
        for output in outputs:
            for backend, controller in c.items():
                if isinstance(output, EpisodeEvent):
                    controller.on_event(output)
                elif isinstance(output, Reward):
                    controller.on_reward(output.value)
                elif isinstance(output, State):
                    s = output.state
                    command = controller.on_state(sim_task.joint_names, s.position, s.velocity,
                                                  0, s.odometry, output.stamp_ns)
                    if command is not None:
                        commands[backend] = command
                        sent[backend].append(command)
                        inputs[backend].append(np.array(controller.episode_input()))
        if run.done:
            break
        outputs = run.command(commands['jax'])
    for controller in c.values():
        controller.close()
    return (np.array(sent['jax']), np.array(sent['onnx']), np.array(inputs['jax']),
            np.array(inputs['onnx']))


def test_onnx_commands_what_jax_commands_on_a_point_mass_with_its_codes(
        tiny_goal1d_cospa: Path) -> None:
    c = controllers(tiny_goal1d_cospa, code_wait=10.0)
    assert isinstance(c['onnx'].policy.actor, OnnxActor)
    assert not isinstance(c['jax'].policy.actor, OnnxActor)
    sim_task = dataclasses.replace(get_task('goal1d'), horizon=20, episodes_per_deployment=5)
    jax_commands, onnx_commands, jax_inputs, onnx_inputs = drive_both(c, sim_task)
    assert jax_commands.shape == onnx_commands.shape == (5 * 20, 1)
    difference = float(np.abs(jax_commands - onnx_commands).max())
    print(f'goal1d cospa: largest command difference {difference:.3g}')
    assert difference <= 1e-5
    # The codes took part: each episode's input is the one predicted after the one before.
    np.testing.assert_allclose(jax_inputs, onnx_inputs, atol=1e-5)
    assert len({tuple(np.round(x, 6)) for x in jax_inputs[::20]}) == 5
    # Episodes 0..3 were coded before the next one's first state (the last one's after it).
    assert c['jax'].status(0).context_episodes == c['onnx'].status(0).context_episodes == 4


def test_onnx_commands_what_jax_commands_on_the_ant_with_noise() -> None:
    """The behaviour mode's exploration noise is added to ONNX Runtime's forward pass by the
    same `act`, from the same generator: the commands agree, noise and clip included."""
    c = controllers(ANT, noise_seed=3)
    sim_task = dataclasses.replace(get_task('ant_weight'), horizon=60, episodes_per_deployment=2)
    jax_commands, onnx_commands, _, _ = drive_both(c, sim_task)
    assert jax_commands.shape == onnx_commands.shape == (2 * 60, 8)
    assert np.abs(jax_commands).max() > 0.1           # the Ant moved
    difference = float(np.abs(jax_commands - onnx_commands).max())
    print(f'ant_weight behaviour: largest command difference {difference:.3g}')
    assert difference <= 1e-5


def test_an_unknown_backend_is_refused_naming_the_parameter_and_the_choices() -> None:
    with pytest.raises(ConfigureError, match=r"backend 'tensorrt': the backend parameter is "
                                             r'one of jax, onnx'):
        configure_controller(PolicySettings(checkpoint=str(ANT), backend='tensorrt'),
                             logging.getLogger('test'))


def test_a_state_to_its_command_calls_no_jax_with_the_onnx_backend() -> None:
    """The controller's whole per-state path (observation, forward pass, noise, command) under
    a profiler: no function of a jax module is called, Python or native."""
    import sys

    c = configure_controller(PolicySettings(checkpoint=str(ANT), backend='onnx'),
                             logging.getLogger('test'))
    c.activate(0)
    task, rng = c.task, np.random.default_rng(0)
    modules: set[str] = set()

    def profile(frame: object, event: str, arg: object) -> None:
        if event == 'call':
            modules.add(frame.f_globals.get('__name__') or '')
        elif event == 'c_call':
            modules.add(getattr(arg, '__module__', None) or '')
    commands = []
    sys.setprofile(profile)
    try:
        for k in range(20):
            odometry = np.concatenate([[0, 0, 0.55, 0, 0, 0, 1], rng.uniform(-0.5, 0.5, 6)])
            commands.append(c.on_state(task.joint_names, rng.uniform(-1, 1, 8),
                                       rng.uniform(-1, 1, 8), 0, odometry, k + 1))
    finally:
        sys.setprofile(None)
    c.close()
    assert all(command is not None for command in commands)
    assert 'cospa_core.policy.onnx_backend' in modules
    assert [m for m in modules if m == 'jax' or m.startswith(('jax.', 'jaxlib'))] == []
