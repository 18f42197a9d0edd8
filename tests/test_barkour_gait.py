"""Barkour-Weight's behaviour: the trotting gait keeps its own phase, walks, and fits a network."""
from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np

from cospa_core.behaviour.gait import DIAGONAL, GaitParameters, gait_action
from cospa_core.sim.rollout import per_z_figures, play_episodes
from cospa_core.tasks.legged import BARKOUR_ACTION_SCALE, BARKOUR_FRAME_DIM, BARKOUR_HOME
from cospa_core.tasks.registry import TASKS

TASK = TASKS['barkour_weight']
PARAMS = GaitParameters()


def stacked(a2: np.ndarray, a1: np.ndarray, pitch: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """An observation whose last two actions are a2, a1, standing at their targets."""
    frame = np.zeros(BARKOUR_FRAME_DIM)
    frame[0], frame[1] = yaw, pitch
    frame[4:] = BARKOUR_ACTION_SCALE * a1  # joints at the last targets: no load
    return np.concatenate([frame, a2, frame, a1, frame])


def test_the_phase_is_read_from_the_last_two_actions_whatever_the_feedback():
    dt = TASK.control_dt
    delta = 2 * np.pi * PARAMS.frequency * dt
    p = dataclasses.replace(PARAMS, pitch_gain=0.0, yaw_gain=0.0, load_gain=0.0)
    knee = lambda phase: p.knee_offset + DIAGONAL * p.knee_amplitude * np.cos(phase)  # noqa: E731
    for phase in (0.3, 2.0, -2.5):
        a = np.zeros((2, 4, 3))
        a[0, :, 2], a[1, :, 2] = knee(phase - delta), knee(phase)
        action = gait_action(stacked(a[0].ravel(), a[1].ravel()), p, dt).reshape(4, 3)
        np.testing.assert_allclose(action[:, 2], knee(phase + delta), atol=1e-9)
        np.testing.assert_allclose(action[:, 1], p.hip_offset + DIAGONAL * p.hip_amplitude
                                   * np.sin(phase + delta), atol=1e-9)
        # Posture feedback moves the hips, front against hind and left against right, and
        # leaves the phase as it was.
        leaning = gait_action(stacked(a[0].ravel(), a[1].ravel(), pitch=0.2, yaw=0.1),
                              PARAMS, dt).reshape(4, 3)
        np.testing.assert_allclose(leaning[:, 2], action[:, 2], atol=1e-9)
        assert not np.allclose(leaning[:, 1], action[:, 1])


def test_the_gait_walks_under_the_lightest_and_the_heaviest_payload():
    """5 s from standing: forward at >= 70% of the 0.5 m/s command, no fall (the full figures,
    per payload and with the noise, come from benchmarks/barkour_gait.py)."""
    task = dataclasses.replace(TASK, horizon=250)
    episodes = play_episodes(task, lambda obs, _: gait_action(obs, PARAMS, task.control_dt),
                             np.array([1.0, 4.0]))
    figures = per_z_figures(task, episodes)
    assert figures['no_fall_fraction'] == 1.0
    assert figures['min_velocity_fraction'] >= 0.7, figures
    home = np.abs(episodes.commands - BARKOUR_HOME).max()
    assert home > 0.1  # it walks, it does not stand


def test_cospa_behaviour_fits_the_gait_into_a_policy_the_node_loads(tmp_path):
    from cospa_core.policy.deployed import load_policy
    out = tmp_path / 'barkour'
    result = subprocess.run([sys.executable, '-m', 'cospa_ros.cli', 'behaviour', '--task',
                             'barkour_weight', '--budget', 'tiny', '--out', str(out), '--quiet'],
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    assert 'trotting gait' in result.stdout
    policy = load_policy(out)
    assert policy.method == 'behaviour' and policy.noise_std == 0.1
    obs = stacked(np.zeros(12), np.zeros(12))
    action = policy.act_batch(np.stack([obs, obs]), np.zeros((2, 0)))
    assert action.shape == (2, 12) and np.all(np.abs(action) <= 1)
