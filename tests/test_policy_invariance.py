"""COSPA's code is a function of the drift, not of the policy that played the episode (issue
28), at the tiny budget: the check of benchmarks/policy_invariance.py in one minute."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from cospa_core.analysis.probe import class_ids, linear_probe_accuracy
from cospa_core.policy.codes import episode_codes
from cospa_core.sim.point_mass import rollout
from cospa_core.tasks.registry import get_task
from cospa_core.training.configs import default_config
from cospa_core.training.cospa_fit import fit_cospa
from cospa_core.training.generate import generate_deployments

TASK = get_task('goal2d')


def goal_seeker(obs: jax.Array, z: jax.Array, key: jax.Array) -> jax.Array:
    """A policy that acts nothing like the blind behaviour policy: straight to the goal (its
    episode input is z), as a trained policy or the Oracle does."""
    goal = jnp.stack([jnp.sin(z[0]), jnp.cos(z[0])])
    action = jnp.clip(4 * (goal - obs) + 0.1 * jax.random.normal(key, obs.shape), -1, 1)
    return TASK.max_action * action


def test_a_probe_of_behaviour_codes_reads_z_from_another_policys_episodes():
    """The archive is recorded as `cospa bags generate` records it by default (the behaviour
    policy, blind to z, each episode at one of its noise levels); CPC trains on it. A linear
    probe of z fitted on the codes of behaviour episodes of half the held-out deployments
    reads z from the codes of the goal seeker's episodes under the other half's z.

    On an archive of one noise level (0.1, the default before this test: 5b52e5d) the six
    seeds scored 0.60 on average (0.35 to 0.98), and the test fails: the code keyed on how the
    behaviour policy acts. With the levels they score 0.86 (0.60 to 1.00); on behaviour
    episodes the probe scores 0.98 or more either way. Key 0 is an archive on which one level
    fails; on others it may pass (the levels score higher on every one measured: the note on
    issue 28)."""
    config = default_config(TASK, 'tiny', n_deployments=400, seeds=6)
    assert config.behaviour_noise_levels, 'the default archive plays several noise levels'
    config = dataclasses.replace(config, cpc=dataclasses.replace(config.cpc, train_steps=1000))
    key = jax.random.key(0)
    archive, _, _ = generate_deployments(TASK, config, jax.random.fold_in(key, 0),
                                         progress=False)
    train, held = (jax.tree.map(lambda x, s=s: x[s], archive)
                   for s in (slice(0, 300), slice(300, None)))
    _, arrays, report, _ = fit_cospa(TASK, train, held, config, jax.random.fold_in(key, 1),
                                     progress=False)
    hidden = jnp.asarray(held.hidden)
    sought = rollout(TASK, goal_seeker, jax.random.fold_in(key, 2), hidden,
                     hidden[..., None]).to_numpy()
    assert sought.reward.sum(-1).mean() > held.reward.sum(-1).mean() / 2  # it acts otherwise

    labels = class_ids(held.hidden, TASK.schedule.support())
    half = len(labels) // 2
    scores = {'behaviour': [], 'seeker': []}
    for seed in range(config.seeds):
        one = {k: jax.tree.map(lambda x, s=seed: x[s], arrays[k])
               for k in ('cpc', 'feature_norm', 'latent_norm')}
        codes = {'behaviour': np.asarray(episode_codes(config, one, held)),
                 'seeker': np.asarray(episode_codes(config, one, sought))}
        d = codes['behaviour'].shape[-1]
        for player, x in codes.items():
            scores[player].append(linear_probe_accuracy(
                codes['behaviour'][:half].reshape(-1, d), labels[:half].reshape(-1),
                x[half:].reshape(-1, d), labels[half:].reshape(-1)))
    assert np.mean(scores['behaviour']) >= 0.95, scores
    assert np.mean(scores['seeker']) >= 0.8, scores
