"""The shipped MJCF models, compiled once per hidden parameter z.

z is applied by editing the model's specification and recompiling (0.5 ms), not by patching a
compiled MjModel: masses, inertias and every constant MuJoCo derives from them (subtree masses,
the solver's inverse weights) then follow the edit exactly as they would a hand-written file.
"""
from __future__ import annotations

import functools
from pathlib import Path

import mujoco

MODELS = Path(__file__).parent / 'models'


def spec(robot: str) -> mujoco.MjSpec:
    """A fresh specification of a shipped model: 'ant' or 'barkour'."""
    return mujoco.MjSpec.from_file(str(MODELS / f'{robot}.xml'))


def scale_torso_density(model_spec: mujoco.MjSpec, z: float) -> None:
    """Ant-Weight: the torso sphere's density x z, so its mass and inertia scale by z."""
    model_spec.geom('torso_geom').density *= z


def scale_leg_length(model_spec: mujoco.MjSpec, z: float) -> None:
    """Ant-Leg: every leg segment, joint position and foot x z; radii are kept.

    The capsules keep their density, so each segment's mass follows its new volume.
    """
    torso = model_spec.body('torso')
    for body in torso.find_all(mujoco.mjtObj.mjOBJ_BODY):
        body.pos = body.pos * z
    for geom in torso.find_all(mujoco.mjtObj.mjOBJ_GEOM):
        if geom.name == 'torso_geom':
            continue
        if geom.type == mujoco.mjtGeom.mjGEOM_CAPSULE:
            geom.fromto = geom.fromto * z
        else:
            geom.pos = geom.pos * z


def scale_chassis_mass(model_spec: mujoco.MjSpec, z: float) -> None:
    """Barkour-Weight: the torso's mass and inertia x z (a payload spread like the chassis)."""
    torso = model_spec.body('torso')
    torso.mass *= z
    torso.fullinertia = torso.fullinertia * z


def scale_actuator_strength(model_spec: mujoco.MjSpec, z: float) -> None:
    """Ant-Wear and Barkour-Wear: every actuator's force x z, for every command and state.

    MuJoCo's actuator force is gain * ctrl + bias, clipped to the force range. Scaling the gain,
    the bias and the range together makes it exactly z times the nominal force: a worn motor
    (a smaller torque constant) whose driver, current limit and commands are unchanged. On the
    Ant's motors (gain 1, no bias, no range) that is the torque 150 z ctrl, what scaling the
    gear gives; on Barkour's position actuators the whole PD law, z (Kp (target - q) - Kd
    qdot), and its torque limit, 18 z N m, so that the same target gives less torque. Scaling
    the gear instead would not do for Barkour: a joint's actuator length is gear * q, so its
    Kp would act on a wrong angle. Joint damping and armature are the joint's, not the motor's,
    and are kept.
    """
    for actuator in model_spec.actuators:
        actuator.gainprm = actuator.gainprm * z
        actuator.biasprm = actuator.biasprm * z
        actuator.forcerange = actuator.forcerange * z


EDITS = {'torso_mass': scale_torso_density, 'leg_length': scale_leg_length,
         'chassis_mass': scale_chassis_mass, 'actuator_strength': scale_actuator_strength}


@functools.lru_cache(maxsize=64)
def compiled(robot: str, hidden: str, z: float) -> mujoco.MjModel:
    """The model of `robot` with hidden parameter `hidden` set to z (1.0: the file as shipped).

    Cached: every simulation of one z shares one MjModel, which must then not be edited.
    """
    if hidden not in EDITS:
        raise ValueError(f'unknown hidden parameter {hidden!r}; choose one of {tuple(EDITS)}')
    model_spec = spec(robot)
    EDITS[hidden](model_spec, float(z))
    return model_spec.compile()
