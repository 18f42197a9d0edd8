"""Ant-Wear and Barkour-Wear: the motors' strength is z, the scheduled one, and it changes only
between episodes, in the simulator node's stepper and in the one that records bags; the shipped
behaviour policies are their robot's, walk slower on worn motors and record the tasks' bags
(a few seconds each)."""
from __future__ import annotations

import copy
import dataclasses
import subprocess
import sys

import jax
import mujoco
import numpy as np
import pytest

from cospa_core.sim.batch import BatchedEnv
from cospa_core.tasks.legged import ANT_WEAR, BARKOUR_WEAR, MUJOCO_TASKS, MujocoTask
from sim_nodes.lockstep import LockstepRun

WEAR_TASKS = [MUJOCO_TASKS['ant_wear'], MUJOCO_TASKS['barkour_wear']]
SIBLING = {'ant_wear': 'ant_weight', 'barkour_wear': 'barkour_weight'}
STRENGTHS = {'ant_wear': [1.0, 0.85, 0.7, 0.55, 0.4], 'barkour_wear': [1.0, 0.7, 0.5, 0.4, 0.35]}
ACTUATOR_FIELDS = ('actuator_gainprm', 'actuator_biasprm', 'actuator_forcerange')
by_name = pytest.mark.parametrize('task', WEAR_TASKS, ids=lambda t: t.name)


def random_states(task: MujocoTask, rng: np.random.Generator, n: int):
    """n (qpos, qvel, command) near the home pose, the commands over the whole action range."""
    model = task.model(1.0)
    for _ in range(n):
        qpos = model.key('home').qpos + rng.uniform(-0.2, 0.2, model.nq)
        qpos[3:7] /= np.linalg.norm(qpos[3:7])
        yield qpos, rng.normal(size=model.nv), task.command(rng.uniform(-1, 1, task.act_dim))


def forces(model: mujoco.MjModel, qpos, qvel, command) -> tuple[np.ndarray, np.ndarray]:
    """(actuator_force, qfrc_actuator) of `model` at a state under a command."""
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:], data.ctrl[:] = qpos, qvel, command
    mujoco.mj_forward(model, data)
    return data.actuator_force.copy(), data.qfrc_actuator.copy()


def applied_strength(task: MujocoTask, model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """The strength `model` applies at `data`'s state, against the new motors', under one
    probe command (the robot's own may be the Ant's zero torque)."""
    probe = task.command(np.full(task.act_dim, 0.5))
    worn = copy.copy(data)
    worn.ctrl[:] = probe
    mujoco.mj_forward(model, worn)
    nominal, _ = forces(task.model(1.0), data.qpos, data.qvel, probe)
    moving = np.abs(nominal) > 1e-3
    ratios = worn.actuator_force[moving] / nominal[moving]
    np.testing.assert_allclose(ratios, ratios[0], rtol=1e-6)  # one strength for every motor
    return float(ratios[0])


@by_name
def test_wear_sits_beside_the_papers_task_of_its_robot(task):
    sibling = MUJOCO_TASKS[SIBLING[task.name]]
    assert task.hidden == 'actuator_strength' and task.dynamics == task.name
    assert task.schedule.table().tolist() == pytest.approx(STRENGTHS[task.name])
    for wear in (ANT_WEAR, BARKOUR_WEAR):                                # worn, then renewed
        assert wear[0] == 1.0 and list(wear) == sorted(wear, reverse=True)
    assert (task.robot, task.horizon, task.episodes_per_deployment) == (
        sibling.robot, sibling.horizon, sibling.episodes_per_deployment)
    assert sibling.hidden in ('torso_mass', 'chassis_mass')   # the paper's own, unchanged


@by_name
def test_z_scales_the_actuators_force_law_and_nothing_else(task):
    new = task.model(1.0)
    arrays = [name for name in dir(new) if not name.startswith('_')
              and isinstance(getattr(new, name), np.ndarray)]
    assert set(ACTUATOR_FIELDS) <= set(arrays) and 'body_mass' in arrays
    for z in task.schedule.support().tolist()[:-1]:   # every worn z
        worn = task.model(z)
        for name in arrays:
            expected = getattr(new, name) * (z if name in ACTUATOR_FIELDS else 1)
            np.testing.assert_allclose(getattr(worn, name), expected, rtol=1e-6, err_msg=name)


@by_name
def test_the_same_command_gives_z_times_the_torque(task):
    """Every motor's force, and the joint torque it makes, is z times the new motor's at the
    same state and command; on Barkour also where the new motor saturates at 18 N m."""
    rng = np.random.default_rng(0)
    saturated = 0
    for qpos, qvel, command in random_states(task, rng, 20):
        new_force, new_torque = forces(task.model(1.0), qpos, qvel, command)
        saturated += int(np.sum(np.isclose(np.abs(new_force), 18.0)))
        for z in task.schedule.support():
            force, torque = forces(task.model(float(z)), qpos, qvel, command)
            np.testing.assert_allclose(force, z * new_force, rtol=1e-6, atol=1e-9)
            np.testing.assert_allclose(torque, z * new_torque, rtol=1e-6, atol=1e-9)
            if task.robot == 'ant':
                np.testing.assert_allclose(torque[6:], 150 * z * command, rtol=1e-6)
    assert (saturated > 10) == (task.robot == 'barkour')


@by_name
def test_the_sim_nodes_strength_is_the_scheduled_one_and_changes_only_between_episodes(task):
    """Read off the physics after every command: constant within an episode, the schedule's
    next z from the first state of the next one (six episodes: worn five times, renewed)."""
    task = dataclasses.replace(task, horizon=5, episodes_per_deployment=6)
    run = LockstepRun(task, deployments=1)
    run.begin()
    rng = np.random.default_rng(1)
    strengths = [[] for _ in range(task.episodes_per_deployment)]
    while not run.done:   # before each command: the physics that will step it
        simulator = run.simulator
        strengths[run.episode].append(applied_strength(task, simulator.model, simulator.data))
        run.command(task.command(rng.uniform(-1, 1, task.act_dim)))
    scheduled = run.hidden[0].tolist()
    assert scheduled == pytest.approx([*STRENGTHS[task.name], 1.0])
    for episode, z in zip(strengths, scheduled, strict=True):
        assert episode == pytest.approx([z] * task.horizon, rel=1e-6)


@by_name
def test_the_recording_stepper_plays_each_episode_under_its_strength(task):
    """BatchedEnv (`cospa bags generate`): every env's steps are, bit for bit, one simulation
    of its episode's worn model, and not the new one's; a reset takes the next z."""
    table = task.schedule.table()
    env = BatchedEnv(task, len(table), nthread=1)
    rng = np.random.default_rng(2)
    for episode in range(2):
        z = np.roll(table, -episode)   # each env's next episode: the schedule's next z
        env.reset(z)
        alone = [{strength: (model := task.model(strength), mujoco.MjData(model))
                  for strength in (float(z[i]), 1.0)} for i in range(env.n_envs)]
        for i, played in enumerate(alone):
            for _, data in played.values():
                data.qpos[:], data.qvel[:] = env.qpos[i], env.qvel[i]
        for _ in range(3):
            action = rng.uniform(-1, 1, (env.n_envs, task.act_dim))
            env.step(action)
            for i, played in enumerate(alone):
                for model, data in played.values():
                    data.ctrl[:] = task.command(action[i])
                    mujoco.mj_step(model, data, nstep=task.frame_skip)
                np.testing.assert_array_equal(env.qpos[i], played[float(z[i])][1].qpos)
                assert (z[i] == 1.0) == np.array_equal(env.qpos[i], played[1.0][1].qpos)


@by_name
def test_the_shipped_behaviour_policy_is_its_robots_and_walks_slower_on_worn_motors(task):
    """policies/<task> is the robot's shipped actor saved for the task (`cospa behaviour --from`);
    blind to z, it keeps its gait on worn motors and makes less progress: at 0.4 the Ant's SAC
    measured 1.3 m/s against 2.7 on new motors, Barkour's gait 0.17 against 0.5-0.7 m/s."""
    from cospa_core.policy.checkpoint import load_checkpoint
    from cospa_core.policy.deployed import load_policy
    from cospa_core.sim.rollout import per_z_figures, play_episodes
    from cospa_ros.shipped import behaviour_policy
    source = SIBLING[task.name]
    shipped, source_path = behaviour_policy(task.name), behaviour_policy(source)
    assert shipped is not None and shipped.name == task.name
    (arrays, meta), (source_arrays, _) = (load_checkpoint(p) for p in (shipped, source_path))
    assert meta['learner']['task'] == source
    jax.tree.map(np.testing.assert_array_equal, arrays, source_arrays)
    policy = load_policy(shipped, task)
    assert policy.method == 'behaviour'
    policy.noise_std = 0.0
    figures = per_z_figures(task, play_episodes(task, policy.act_batch,
                                                np.repeat([1.0, 0.4], 3), n_envs=6, seed=0))
    velocity = {z: entry['forward_velocity'] for z, entry in figures['per_z'].items()}
    assert velocity['0.4'] < 0.6 * velocity['1'], velocity


def test_barkour_wear_holds_its_home_pose_until_the_motors_are_at_0_4():
    """Holding the safe command for 2 s, the robot stands above its fall height down to 0.55
    (the knees within their worn limit), and at 0.4 it sinks below: there a policy must stand
    and walk otherwise than on new motors."""
    task = MUJOCO_TASKS['barkour_wear']
    heights = {}
    for z in (0.4, 0.55, 0.7, 0.85, 1.0):
        model = task.model(z)
        data = mujoco.MjData(model)
        data.qpos[:], data.qvel[:] = task.initial_state(model, np.random.default_rng(0))
        data.ctrl[:] = task.safe_command
        for _ in range(round(2.0 / model.opt.timestep)):
            mujoco.mj_step(model, data)
        heights[round(z, 2)] = data.qpos[2]
    assert min(heights[z] for z in (0.55, 0.7, 0.85, 1.0)) > 0.24, heights
    assert heights[0.4] < 0.18, heights


def test_bags_generate_records_barkour_wear_with_its_shipped_policy(tmp_path):
    """`cospa bags generate --task barkour_wear` finds policies/barkour_wear by itself, and its
    bags record each episode's scheduled strength."""
    from cospa_ros.bag_format import read_archive, validate_archive
    from cospa_ros.shipped import behaviour_policy
    archive = tmp_path / 'archive'
    result = subprocess.run([sys.executable, '-m', 'cospa_ros.cli', 'bags', 'generate', '--task',
                             'barkour_wear', '--out', str(archive), '--deployments', '1'],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    path = behaviour_policy('barkour_wear')
    assert f'recording with the shipped behaviour policy {path}' in result.stdout
    assert validate_archive(archive) == []
    data = read_archive(archive, cache=False, progress=False)
    assert data.task == MUJOCO_TASKS['barkour_wear']
    np.testing.assert_allclose(data.deployments.hidden[0], np.tile(BARKOUR_WEAR, 3), rtol=1e-6)
