"""The MuJoCo tasks: models under z, the documented numbers, and the pure functions of messages.

Fast (a few seconds): small batches, tens of control steps.
"""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from cospa_core.sim.batch import BatchedEnv
from cospa_core.tasks.interface import RobotState
from cospa_core.tasks.legged import (
    BARKOUR_HOME,
    BARKOUR_JOINTS,
    MUJOCO_TASKS,
    lowest_foot,
    odometry_of,
    quat_rotate,
)

ANT_WEIGHT, ANT_LEG, BARKOUR = (MUJOCO_TASKS[n] for n in ('ant_weight', 'ant_leg',
                                                          'barkour_weight'))


def body_id(model: mujoco.MjModel, name: str) -> int:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)


def test_schedules_are_the_papers():
    assert ANT_WEIGHT.schedule.table().tolist() == [0.5, 1.0, 1.5, 2.0, 2.5]
    assert ANT_LEG.schedule.table().tolist() == [0.75, 0.875, 1.0, 1.125, 1.25]
    assert BARKOUR.schedule.table().tolist() == [1.0, 1.75, 2.5, 3.25, 4.0]
    assert (ANT_WEIGHT.episodes_per_deployment, BARKOUR.episodes_per_deployment) == (20, 15)
    assert ANT_WEIGHT.horizon == ANT_LEG.horizon == BARKOUR.horizon == 1000
    assert ANT_WEIGHT.control_dt == pytest.approx(0.05)
    assert BARKOUR.control_dt == pytest.approx(0.02)


@pytest.mark.parametrize('z', ANT_WEIGHT.schedule.support().tolist())
def test_ant_torso_mass_scales_with_z(z):
    base, model = ANT_WEIGHT.model(1.0), ANT_WEIGHT.model(z)
    torso = body_id(model, 'torso')
    np.testing.assert_allclose(model.body_mass[torso], z * base.body_mass[torso], rtol=1e-12)
    np.testing.assert_allclose(model.body_inertia[torso], z * base.body_inertia[torso],
                               rtol=1e-12)
    others = np.arange(model.nbody) != torso
    np.testing.assert_array_equal(model.body_mass[others], base.body_mass[others])
    expected_total = base.body_subtreemass[torso] + (z - 1) * base.body_mass[torso]
    np.testing.assert_allclose(model.body_subtreemass[torso], expected_total, rtol=1e-12)


def capsule_mass(radius: float, length: float, density: float = 5.0) -> float:
    return density * (math.pi * radius ** 2 * length + 4 / 3 * math.pi * radius ** 3)


def test_ant_leg_lengths_and_masses_scale_exactly_with_z():
    base = ANT_LEG.model(1.0)
    capsules = np.flatnonzero(base.geom_type == mujoco.mjtGeom.mjGEOM_CAPSULE)
    feet = [mujoco.mj_name2id(base, mujoco.mjtObj.mjOBJ_GEOM, f'{leg}_foot_geom')
            for leg in ('left', 'right', 'third', 'fourth')]
    base_feet = foot_positions(base, feet)
    seen = set()
    for z in ANT_LEG.schedule.support().tolist():
        model = ANT_LEG.model(z)
        lengths = 2 * model.geom_size[capsules, 1]
        np.testing.assert_allclose(lengths, z * 2 * base.geom_size[capsules, 1], rtol=1e-12)
        # the thigh and aux segments are 0.2 sqrt(2) long at z = 1, the shins twice that
        assert sorted(set(np.round(lengths / (z * 0.2 * math.sqrt(2)), 9))) == [1.0, 2.0]
        np.testing.assert_allclose(model.body_pos[2:], z * base.body_pos[2:], rtol=1e-12)
        segment_mass = [model.body_mass[model.geom_bodyid[g]] for g in capsules]
        np.testing.assert_allclose(segment_mass, [capsule_mass(0.08, length)
                                                  for length in lengths], rtol=1e-9)
        np.testing.assert_allclose(foot_positions(model, feet), z * base_feet, atol=1e-12)
        seen.add(round(float(model.body_subtreemass[1]), 9))
    assert len(seen) == 5, 'each z is its own configuration (the reference rounds two together)'


def foot_positions(model: mujoco.MjModel, feet: list[int]) -> np.ndarray:
    """Feet relative to the torso by forward kinematics at qpos0, joints bent to (0.3, 0.6)."""
    data = mujoco.MjData(model)
    data.qpos[7:] = np.tile([0.3, 0.6], 4)
    mujoco.mj_kinematics(model, data)
    return data.geom_xpos[feet] - data.xpos[1]


def test_barkour_masses_and_ranges_are_vb():
    model = BARKOUR.model(1.0)
    torso = body_id(model, 'torso')
    assert model.body_subtreemass[torso] == pytest.approx(14.5, abs=0.01)
    assert model.body_mass[torso] == pytest.approx(6.04, abs=0.01)
    for z in BARKOUR.schedule.support().tolist():
        heavy = BARKOUR.model(z)
        np.testing.assert_allclose(heavy.body_mass[torso], z * model.body_mass[torso],
                                   rtol=1e-12)
        np.testing.assert_allclose(heavy.body_inertia[torso], z * model.body_inertia[torso],
                                   rtol=1e-9)
        np.testing.assert_allclose(heavy.body_subtreemass[torso],
                                   14.496472 + (z - 1) * 6.04352, rtol=1e-9)
    names = [model.joint(j).name for j in range(1, model.njnt)]
    assert tuple(names) == BARKOUR_JOINTS == BARKOUR.joint_names
    ranges = {'abduction': (-1.0472, 1.0472), 'hip': (-1.54706, 3.02902), 'knee': (0, 2.44346)}
    for j, name in enumerate(names, start=1):
        np.testing.assert_allclose(model.jnt_range[j], ranges[name.split('_')[0]])
    assert [model.joint(model.actuator_trnid[a, 0]).name for a in range(model.nu)] == names
    np.testing.assert_allclose(model.actuator_gainprm[:, 0], 140.0)  # 4 x the tutorial's
    np.testing.assert_allclose(model.actuator_biasprm[:, :3], [[0, -140.0, -0.5]] * 12)
    np.testing.assert_allclose(model.actuator_forcerange, [[-18.0, 18.0]] * 12)
    colliding = np.flatnonzero(model.geom_conaffinity | model.geom_contype)
    assert sorted(model.geom(g).name for g in colliding) == sorted(
        ['floor'] + [f'foot_{leg}' for leg in ('front_left', 'hind_left', 'front_right',
                                                'hind_right')])


def test_ant_is_braxs():
    model = ANT_WEIGHT.model(1.0)
    assert model.nu == 8 and np.all(model.actuator_gear[:, 0] == 150)
    assert [model.joint(model.actuator_trnid[a, 0]).name for a in range(8)] == list(
        ANT_WEIGHT.joint_names)
    np.testing.assert_allclose(np.degrees(model.jnt_range[1::2]), [[-30, 30]] * 4)
    np.testing.assert_allclose(np.sort(np.abs(np.degrees(model.jnt_range[2::2]))),
                               [[30, 70]] * 4)
    colliding = np.flatnonzero(model.geom_contype)
    assert all(model.geom(g).name.endswith('foot_geom') for g in colliding) and len(colliding) == 4
    assert model.body_subtreemass[1] == pytest.approx(0.91, abs=0.01)


def test_odometry_is_in_ros_conventions():
    yaw = math.pi / 2  # turned to face +y, moving forward at 1 m/s, yawing at 0.5 rad/s
    qpos = np.array([1.0, 2.0, 0.5, math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])
    qvel = np.array([0.0, 1.0, 0.0, 0.0, 0.0, 0.5])
    odom = odometry_of(qpos, qvel)
    np.testing.assert_allclose(odom[3:7], [0, 0, math.sin(yaw / 2), math.cos(yaw / 2)])
    np.testing.assert_allclose(odom[7:10], [1.0, 0.0, 0.0], atol=1e-12)  # base frame
    np.testing.assert_allclose(quat_rotate(odom[3:7], odom[7:10]), qvel[:3], atol=1e-12)


def rollout(task, n_envs: int, steps: int, scale: float, seed: int = 0):
    """States [n, T+1], commands [n, T], and the stepper's obs, rewards and terminations."""
    env = BatchedEnv(task, n_envs, nthread=1, seed=seed)
    obs = [env.reset(task.schedule.support()[np.arange(n_envs) % 5])]
    states, commands, rewards, done = [env.state()], [], [], []
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        action = scale * rng.uniform(-1, 1, (n_envs, task.act_dim))
        o, r, d = env.step(action)
        obs.append(o), rewards.append(r), done.append(d), states.append(env.state())
        commands.append(task.command(action))
    states = RobotState(*(np.stack(x, 1) for x in zip(*states, strict=True)))
    return states, np.stack(commands, 1), np.stack(obs, 1), np.stack(rewards, 1), np.stack(done, 1)


@pytest.mark.parametrize('task', [ANT_WEIGHT, ANT_LEG, BARKOUR], ids=lambda t: t.name)
def test_reward_and_observation_of_recorded_messages_equal_the_stepper(task):
    states, commands, obs, rewards, done = rollout(task, 5, 40, 0.5)
    # steps taken before the episode ended: the stepper's reward is from MuJoCo's quantities
    taken = np.concatenate([np.ones((5, 1), bool), ~done[:, :-1]], 1)
    assert taken.sum() > 40
    np.testing.assert_allclose(task.reward(states, commands)[taken], rewards[taken],
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(task.terminated(states)[:, 1:], done)
    np.testing.assert_allclose(task.observation(states, commands), obs, rtol=1e-6, atol=1e-6)
    assert obs.shape[-1] == task.obs_dim


def test_barkour_stacked_observation_layout():
    steps, joints = 4, 12
    rng = np.random.default_rng(1)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (steps, 1))
    angular = rng.normal(size=(steps, 3))
    odom = np.concatenate([np.zeros((steps, 3)), quat, np.zeros((steps, 3)), angular], -1)
    position = BARKOUR_HOME + 0.1 * rng.normal(size=(steps, joints))
    states = RobotState(position, np.zeros((steps, joints)), odom)
    actions = rng.uniform(-1, 1, (steps - 1, joints)) * 0.5
    obs = BARKOUR.observation(states, BARKOUR.command(actions))
    frame = np.concatenate([0.25 * angular[:, 2:], np.tile([0.0, 0.0, -1.0], (steps, 1)),
                            position - BARKOUR_HOME], -1)
    assert obs.shape == (steps, 72)
    zero = np.zeros(joints)
    for t in range(steps):
        o = [frame[max(t - lag, 0)] for lag in (2, 1, 0)]
        a = [actions[t - lag] if t - lag >= 0 else zero for lag in (2, 1)]
        expected = np.concatenate([o[0], a[0], o[1], a[1], o[2]])
        np.testing.assert_allclose(obs[t], expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize('task', [ANT_WEIGHT, ANT_LEG, BARKOUR], ids=lambda t: t.name)
def test_random_actions_stay_finite(task):
    states, _, obs, rewards, _ = rollout(task, 5, 60, 1.0, seed=3)
    assert np.isfinite(obs).all() and np.isfinite(rewards).all()
    assert all(np.isfinite(x).all() for x in states)


@pytest.mark.parametrize('task', [ANT_WEIGHT, ANT_LEG], ids=lambda t: t.name)
def test_ants_start_on_the_floor_and_stand_without_torque(task):
    """Brax's fixed drop height would sink long legs into the floor and launch light Ants."""
    support = task.schedule.support()
    rng = np.random.default_rng(0)
    for z in support:
        model = task.model(z)
        qpos, _ = task.initial_state(model, rng)
        assert lowest_foot(model, qpos) == pytest.approx(0.0, abs=1e-12)
    env = BatchedEnv(task, len(support), nthread=1)
    env.reset(support)
    for _ in range(20):
        _, _, done = env.step(np.zeros((len(support), task.act_dim)))
    assert not done.any()


def test_safe_commands():
    np.testing.assert_array_equal(ANT_WEIGHT.safe_command, np.zeros(8))
    np.testing.assert_allclose(BARKOUR.safe_command, BARKOUR_HOME)
    np.testing.assert_allclose(BARKOUR.action(BARKOUR.command(np.full(12, 0.2))), 0.2)


def test_barkour_stands_at_home_under_every_payload():
    """Why Kp is 140: holding the safe command for 2 s, the robot stays above its fall height
    under every payload, within the motors' 18 N m."""
    import mujoco
    for z in BARKOUR.schedule.support():
        model = BARKOUR.model(float(z))
        data = mujoco.MjData(model)
        data.qpos[:], data.qvel[:] = BARKOUR.initial_state(model, np.random.default_rng(0))
        data.ctrl[:] = BARKOUR.safe_command
        for _ in range(round(2.0 / model.opt.timestep)):
            mujoco.mj_step(model, data)
        assert data.qpos[2] > 0.24, z
        assert np.abs(data.actuator_force).max() < 17.0, z
