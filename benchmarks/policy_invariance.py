"""Is an episode's code a function of the drift, or of the policy that played it? (issue 28)

    .venv/bin/python benchmarks/policy_invariance.py [--tasks goal1d,goal2d] [--seeds 5]
        [--methods cospa,vrnn] [--budget fast] [--seed 0]
        [--set 'behaviour_noise_levels=(0.1,)']  (the default: 0.1, 0.5, 1.0)

Per task, in one run: the behaviour policy records the archive (as `cospa bags generate`),
and each method trains on it beside the Oracle (`pipeline.fit`). On the held-out deployments,
under their own z, three policies play:
* `behaviour`: the archive's own episodes, played by the behaviour policy;
* `own`: the method's policy in the closed loop, as on a robot's first deployment (the first
  N_c episodes of each deployment are the behaviour policy's, as in `benchmarks/closed_loop.py`;
  the later ones are the policy's, each on the code of the policy's own episodes before it);
* `oracle`: the Oracle's policy (given z), which acts nothing like the behaviour policy and
  does not depend on the method's code.
Each seed's linear probe (`cospa_core.analysis.probe`) is fitted on the method's codes of the
behaviour policy's episodes N_c.. of the first half of the held-out deployments, and scored on
the codes of the other half's episodes N_c.. as each policy played them. A code of the drift
scores alike on all three; a code of the policy falls on `own` and `oracle`.

Writes results/policy_invariance.json: {"tasks": {task: {method: {"behaviour", "own",
"oracle": {"mean", "ci95", "per_seed", ...}}}}, "command", "settings"}.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from robustness import check_settings, overridden, record_task

if TYPE_CHECKING:
    import jax

    from cospa_core.config import PipelineConfig
    from cospa_core.deployments import Deployments
    from cospa_core.tasks.point_mass import PointMassTask

ROOT = Path(__file__).resolve().parent.parent
PLAYERS = ('behaviour', 'own', 'oracle')


def method_codes(config: PipelineConfig, method: str, policy: dict,
                 played: Deployments) -> np.ndarray:
    """Each seed's code of every episode of played [S, N, M, H, ...] (or one archive [N, M, H]
    shared by every seed): [S, N, M, d]."""
    import jax

    from cospa_core.deployments import Normalizer, transition_features
    from cospa_core.policy.codes import episode_codes
    per_seed = played.reward.ndim == 4
    if method == 'cospa':
        arrays = {k: policy[k] for k in ('cpc', 'feature_norm', 'latent_norm')}
        encode = jax.vmap(lambda a, d: episode_codes(config, a, d),
                          in_axes=(0, 0 if per_seed else None))
        return np.asarray(encode(arrays, played))
    from cospa_core.baselines import vrnn

    def encode_vrnn(params: dict, norm: dict, d) -> jax.Array:
        features = Normalizer(**norm)(transition_features(d))
        return vrnn.encode_episodes(config.vrnn, params, features, d.mask)
    return np.asarray(jax.vmap(encode_vrnn, in_axes=(0, 0, 0 if per_seed else None))(
        policy['vrnn'], policy['feature_norm'], played))


def oracle_play(task: PointMassTask, policy: dict, held: Deployments,
                key: jax.Array) -> Deployments:
    """The Oracle's every seed on the held-out deployments' z: [S, N, M, H, ...]."""
    import jax
    import jax.numpy as jnp

    from cospa_core.deployments import Normalizer
    from cospa_core.policy.codes import hidden_feature
    from cospa_core.sim.point_mass import rollout
    from cospa_core.training.evaluate import make_policy
    hidden = jnp.asarray(held.hidden)
    feature = jnp.asarray(hidden_feature(task, np.asarray(held.hidden)))
    play = jax.vmap(lambda actor, norm: rollout(task, make_policy(task, actor, norm), key,
                                                hidden, feature))
    return jax.tree.map(np.asarray, play(policy['actor'], Normalizer(**policy['state_norm'])))


def probe_scores(codes: dict[str, np.ndarray], labels: np.ndarray, n_context: int
                 ) -> dict[str, list[float]]:
    """Per seed: the probe fitted on behaviour codes of the first half of the deployments,
    scored on each player's codes of the second half (episodes N_c.. only)."""
    from cospa_core.analysis.probe import linear_probe_accuracy
    half = labels.shape[0] // 2
    train_y = labels[:half, n_context:].reshape(-1)
    test_y = labels[half:, n_context:].reshape(-1)
    scores = {player: [] for player in codes}
    for s in range(codes['behaviour'].shape[0]):
        train_x = codes['behaviour'][s, :half, n_context:]
        for player, x in codes.items():
            scores[player].append(linear_probe_accuracy(train_x, train_y,
                                                        x[s, half:, n_context:], test_y))
    return scores


def run_task(task_name: str, methods: tuple[str, ...], seeds: int, budget: str, seed: int,
             settings: list[str]) -> dict:
    import jax

    from cospa_core.analysis.probe import class_ids
    from cospa_core.analysis.stats import summarize
    from cospa_core.tasks.registry import get_task
    from cospa_core.training.configs import default_config
    from cospa_core.training.evaluate import play_closed_loop, play_vrnn_closed_loop
    from cospa_core.training.generate import generate_deployments
    from cospa_core.training.pipeline import fit
    task = get_task(task_name)
    config = overridden(default_config(task, budget, seeds=seeds), settings)
    key = jax.random.key(seed)
    start = time.perf_counter()
    deployments, _, _ = generate_deployments(task, config, jax.random.fold_in(key, 0),
                                             progress=False)
    results, held = fit(task, deployments, config, (*methods, 'oracle'),
                        jax.random.fold_in(key, 1), progress=False, curves=False)
    n_context = config.predictor.context
    labels = class_ids(np.asarray(held.hidden), task.schedule.support())
    oracle = oracle_play(task, results['oracle'].policy, held, jax.random.fold_in(key, 2))
    out = {}
    for method in methods:
        policy = results[method].policy
        if method == 'cospa':  # the closed loop's episodes N_c.., after the behaviour's
            played = play_closed_loop(task, config, policy, np.asarray(held.hidden),
                                      jax.random.fold_in(key, 3), held)
            own = jax.tree.map(lambda x, h: np.concatenate(
                [np.repeat(np.asarray(h)[None, :, :n_context], x.shape[0], 0), x], 2),
                played, held)
        else:
            own = play_vrnn_closed_loop(task, config, policy, held, jax.random.fold_in(key, 3))
        codes = {player: method_codes(config, method, policy, played)
                 for player, played in zip(PLAYERS, (held, own, oracle), strict=True)}
        scores = probe_scores(codes, labels, n_context)
        out[method] = {player: {**summarize(np.array(v)), 'per_seed': v}
                       for player, v in scores.items()}
        out[method]['return_own'] = float(own.reward[:, :, n_context:].sum(-1).mean())
        print(f'{task_name} {method}: ' + ', '.join(
            f'{p} {out[method][p]["mean"]:.3f}' for p in PLAYERS), flush=True)
    out['oracle_return'] = float(oracle.reward[:, :, n_context:].sum(-1).mean())
    out['behaviour_return'] = float(held.reward[:, n_context:].sum(-1).mean())
    out['seconds'] = time.perf_counter() - start
    out['settings'] = settings
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--tasks', default='goal1d,goal2d')
    parser.add_argument('--methods', default='cospa,vrnn')
    parser.add_argument('--seeds', type=int, default=5)
    parser.add_argument('--budget', default='fast')
    parser.add_argument('--seed', type=int, default=0, help='the archive and training key')
    parser.add_argument('--set', action='append', default=[], metavar='SECTION.FIELD=VALUE',
                        help="a config override, e.g. 'behaviour_noise_levels=(0.1,)', an "
                             'archive of one noise level (the default plays three)')
    parser.add_argument('--out', type=Path, default=ROOT / 'results' / 'policy_invariance.json')
    args = parser.parse_args()
    check_settings(parser, args.set)
    methods = tuple(args.methods.split(','))
    if set(methods) - {'cospa', 'vrnn'}:
        parser.error(f'--methods takes cospa and vrnn, got {args.methods}')
    for task in args.tasks.split(','):
        record_task(args.out, task, run_task(task, methods, args.seeds, args.budget, args.seed,
                                             args.set),
                    'benchmarks/policy_invariance.py', sys.argv[1:])
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
