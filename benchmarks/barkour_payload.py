"""Can the Barkour-like robot carry Barkour-Weight's payloads? Standing at home, per z and Kp.

Issue 8 fixes the actuators' ±18 N·m limit and the payloads z ∈ {1, 1.75, 2.5, 3.25, 4} (the
chassis mass × z), not the position gain. For each z and each gain (the model's Kp, and
multiples of it), the robot starts at home and holds the home targets for --seconds; the
figures are its torso height and the largest actuator torque at the end. A robot that needs
less than 18 N·m once it is stiff enough, but sinks at the model's Kp, is limited by its
gain, not by its motors: a behaviour policy must then command targets beyond home to carry
the heavier payloads. Prints a table and writes results/barkour_payload.json. Seconds to run.

    .venv/bin/python benchmarks/barkour_payload.py [--gains 1,2,4,8] [--seconds 2]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import mujoco
import numpy as np

from cospa_core.tasks.legged import BARKOUR_MIN_HEIGHT, MUJOCO_TASKS

ROOT = Path(__file__).resolve().parent.parent


def stand(z: float, gain: float, seconds: float) -> dict[str, float]:
    """Hold the home targets with Kp (and the matching bias) scaled by `gain`."""
    task = MUJOCO_TASKS['barkour_weight']
    model = task.model(z)
    gains, biases = model.actuator_gainprm.copy(), model.actuator_biasprm.copy()
    try:
        model.actuator_gainprm[:, 0] *= gain
        model.actuator_biasprm[:, 1] *= gain
        data = mujoco.MjData(model)
        data.qpos[:], data.qvel[:] = task.initial_state(model, np.random.default_rng(0))
        data.ctrl[:] = task.safe_command
        for _ in range(round(seconds / model.opt.timestep)):
            mujoco.mj_step(model, data)
        return {'torso_height_m': float(data.qpos[2]),
                'max_torque_nm': float(np.abs(data.actuator_force).max()),
                'total_mass_kg': float(model.body_mass.sum())}
    finally:  # the compiled model is shared (tasks.robot_models.compiled)
        model.actuator_gainprm[:], model.actuator_biasprm[:] = gains, biases


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--gains', default='1,2,4,8', help='multiples of the model\'s Kp')
    parser.add_argument('--seconds', type=float, default=2.0)
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'barkour_payload.json')
    args = parser.parse_args()
    task = MUJOCO_TASKS['barkour_weight']
    kp = float(task.model(1.0).actuator_gainprm[0, 0])
    limit = float(task.model(1.0).actuator_forcerange[0, 1])
    zs = [float(z) for z in task.schedule.support()]
    results = {'kp': kp, 'torque_limit_nm': limit, 'seconds': args.seconds, 'gains': {}}
    print(f'Barkour-Weight standing at home for {args.seconds:g} s (Kp {kp:g}, limit '
          f'±{limit:g} N·m): torso height m / largest torque N·m')
    print('Kp      ' + ''.join(f'z={z:<14g}' for z in zs))
    for gain in (float(g) for g in args.gains.split(',')):
        row = {f'{z:g}': stand(z, gain, args.seconds) for z in zs}
        results['gains'][f'{gain:g}'] = row
        print(f'{gain * kp:<8g}' + ''.join(
            f'{r["torso_height_m"]:6.3f} / {r["max_torque_nm"]:4.1f}'
            f'{"*" if r["torso_height_m"] < BARKOUR_MIN_HEIGHT else " "}  ' for r in row.values()))
    print(f'* below the {BARKOUR_MIN_HEIGHT} m fall height')
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=1))


if __name__ == '__main__':
    main()
