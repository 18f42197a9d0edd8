"""COSPA and its baselines end to end on deployment arrays: fit, evaluate, and report.

The data comes either from bags (the trainer) or from `generate_deployments` (the fast
in-process path); both give `Deployments`, and everything below only sees those.

Evaluation never selects episodes by their true z. Deployments are split by index: the first
`train_fraction` train every learned part, the rest are held out. Each evaluated episode i of
a held-out deployment gets as its context the N_c episodes before it *in that deployment*,
played by the behaviour policy (the paper's problem formulation); the policy then plays
episode i in the simulator under that episode's true z. `closed_loop` instead feeds back the
policy's own previous episodes, as on a robot.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from cospa_core import cpc, predictor, td3, td3bc
from cospa_core.configs import PipelineConfig
from cospa_core.deployments import Deployments, Normalizer, rollout, split, transition_features
from cospa_core.probe import class_ids, linear_probe_accuracy
from cospa_core.schedules import sample_hidden_parameters
from cospa_core.stats import summarize
from cospa_core.tasks import PointMassTask

METHODS = ('cospa', 'blind', 'oracle', 'noisy_oracle')


@dataclass
class MethodResult:
    """One method's trained seeds and their scores."""

    method: str
    open_loop: np.ndarray                   # [seeds] mean return per seed
    curve_steps: np.ndarray                 # [evals] TD3+BC updates at each evaluation
    curve_returns: np.ndarray               # [evals, seeds]
    closed_loop: np.ndarray | None = None   # [seeds], COSPA only
    extras: dict[str, Any] = field(default_factory=dict)
    policy: dict[str, Any] = field(default_factory=dict)  # seed 0's arrays, for the checkpoint


def generate_deployments(task: PointMassTask, config: PipelineConfig, key: jax.Array,
                         progress: bool = True) -> tuple[Deployments, dict, dict]:
    """Train the behaviour policy (blind to z) and record `config.n_deployments` with noise."""
    train_key, z_key, record_key = jax.random.split(key, 3)
    params, metrics = td3.train_behaviour(task, config.behaviour, train_key)
    hidden = sample_hidden_parameters(z_key, task.schedule, config.n_deployments,
                                      task.episodes_per_deployment, config.random_phase)
    act_fn = td3.behaviour_act_fn(config.behaviour, params, task.max_action,
                                  config.behaviour.expl_noise)
    deployments = jax.jit(lambda k, z: rollout(task, act_fn, k, z))(record_key, hidden)
    return deployments.to_numpy(), params, metrics


# ----------------------------------------------------------------------------- augmentations
# Each method augments the state with a per-episode vector: COSPA's code, the true z, or none.

@dataclass
class Augmentation:
    """Per-episode state augmentation for training ([S, N, M, k]) and evaluation contexts."""

    train: np.ndarray                        # [S, N_train, M, k]
    evaluate: np.ndarray                     # [S, N_eval, M - N_c, k], for episodes N_c..M-1
    extras: dict[str, Any] = field(default_factory=dict)
    arrays: list[dict[str, Any]] = field(default_factory=list)  # per seed, for checkpoints


def _hidden_feature(task: PointMassTask, hidden: np.ndarray) -> tuple[np.ndarray, Normalizer]:
    support = task.schedule.support()
    norm = Normalizer(jnp.asarray([support.mean()]), jnp.asarray([support.std() + 1e-6]))
    return np.asarray(norm(hidden[..., None])), norm


def augment_oracle(task: PointMassTask, train: Deployments, held: Deployments, n_context: int,
                   seeds: int, noise_p: float | None = None, key: jax.Array | None = None
                   ) -> Augmentation:
    """The true z, standardised; with `noise_p`, replaced per episode so that P(z~ = z) = p."""
    z_train, z_eval = train.hidden, held.hidden[:, n_context:]
    if noise_p is None:
        feature = _hidden_feature(task, z_train)[0]
        return Augmentation(np.repeat(feature[None], seeds, 0),
                            np.repeat(_hidden_feature(task, z_eval)[0][None], seeds, 0))
    support = task.schedule.support()
    k = support.size
    sigma = min(1.0, (1.0 - noise_p) * k / (k - 1))   # P(z~ = z) = 1 - sigma (k - 1) / k

    def noisy(key: jax.Array, z: np.ndarray) -> np.ndarray:
        swap_key, pick_key = jax.random.split(key)
        swap = jax.random.bernoulli(swap_key, sigma, (seeds, *z.shape))
        pick = jax.random.choice(pick_key, jnp.asarray(support), (seeds, *z.shape))
        return np.asarray(jnp.where(swap, pick, z[None]))

    train_key, eval_key = jax.random.split(key)
    return Augmentation(_hidden_feature(task, noisy(train_key, z_train))[0],
                        _hidden_feature(task, noisy(eval_key, z_eval))[0],
                        extras={'noisy_oracle_p': noise_p, 'sigma': sigma})


def context_windows(latents: jax.Array, n_context: int) -> jax.Array:
    """[N, M, d] -> [N, M - N_c, N_c, d]: for each episode i >= N_c, the codes of i-N_c..i-1."""
    m = latents.shape[1]
    index = jnp.arange(n_context, m)[:, None] + jnp.arange(-n_context, 0)[None]
    return latents[:, index]


def augment_cospa(task: PointMassTask, train: Deployments, held: Deployments,
                  config: PipelineConfig, key: jax.Array, progress: bool) -> Augmentation:
    """Per seed: CPC on the training deployments, codes of every episode, the predictor."""
    feature_norm = Normalizer.fit(transition_features(train), train.mask)
    features_train = feature_norm(transition_features(train))
    features_held = feature_norm(transition_features(held))
    n_context = config.predictor.context
    train_aug, eval_aug, arrays = [], [], []
    probe, predictor_mse, cpc_accuracy, inferred, predicted = [], [], [], [], []
    for seed_key in jax.random.split(key, config.seeds):
        cpc_key, pred_key = jax.random.split(seed_key)
        cpc_state, cpc_metrics = cpc.train(config.cpc, cpc_key, features_train, train.mask,
                                           progress=progress)
        latents_train = cpc.encode_episodes(config.cpc, cpc_state.params, features_train,
                                            train.mask)
        latents_held = cpc.encode_episodes(config.cpc, cpc_state.params, features_held, held.mask)
        latent_norm = Normalizer.fit(latents_train)
        pred_state, _ = predictor.train(config.predictor, pred_key, latent_norm(latents_train),
                                        progress=progress)
        held_codes = latent_norm(latents_held)
        prediction = predictor.predict(config.predictor, pred_state.params,
                                       context_windows(held_codes, n_context))
        target = held_codes[:, n_context:]
        predictor_mse.append(float(((prediction - target) ** 2).mean()))
        cpc_accuracy.append(float(cpc_metrics['accuracy'][-100:].mean()))
        train_aug.append(np.asarray(latent_norm(latents_train)))
        eval_aug.append(np.asarray(prediction))
        inferred.append(np.asarray(target))
        predicted.append(np.asarray(prediction))
        if np.isfinite(train.hidden).all():
            support = task.schedule.support()
            probe.append(linear_probe_accuracy(
                np.asarray(latents_train).reshape(-1, latents_train.shape[-1]),
                class_ids(train.hidden.reshape(-1), support),
                np.asarray(latents_held).reshape(-1, latents_held.shape[-1]),
                class_ids(held.hidden.reshape(-1), support)))
        arrays.append({'cpc': cpc_state.params, 'predictor': pred_state.params,
                       'feature_norm': feature_norm._asdict(),
                       'latent_norm': latent_norm._asdict()})
    extras = {'predictor_mse': summarize(np.array(predictor_mse)),
              'cpc_accuracy': summarize(np.array(cpc_accuracy)),
              'inferred': inferred[0], 'predicted': predicted[0],
              'held_full_hidden': held.hidden, 'held_latents': np.asarray(latents_held)}
    if probe:
        extras['probe_accuracy'] = summarize(np.array(probe))
    return Augmentation(np.stack(train_aug), np.stack(eval_aug), extras, arrays)


# ----------------------------------------------------------------------------- offline RL

def _states(obs: np.ndarray, augmentation: np.ndarray) -> np.ndarray:
    """concat(s, per-episode augmentation tiled over the episode's steps)."""
    tiled = np.broadcast_to(augmentation[..., None, :], (*obs.shape[:-1], augmentation.shape[-1]))
    return np.concatenate([obs, tiled], -1)


def build_buffers(task: PointMassTask, train: Deployments, augmentation: np.ndarray
                  ) -> tuple[td3bc.Buffer, Normalizer]:
    """Per-seed TD3+BC buffers [S, T, ...] of standardised states and actions in [-1, 1]."""
    valid = np.asarray(train.mask).reshape(-1)
    obs = np.stack([_states(train.obs, a) for a in augmentation])
    next_obs = np.stack([_states(train.next_obs, a) for a in augmentation])
    obs = obs.reshape(obs.shape[0], -1, obs.shape[-1])[:, valid]
    next_obs = next_obs.reshape(next_obs.shape[0], -1, next_obs.shape[-1])[:, valid]
    mean, std = obs.mean(1), obs.std(1) + 1e-6
    norm = Normalizer(jnp.asarray(mean), jnp.asarray(std))        # per seed: [S, dim]
    seeds = obs.shape[0]

    def flat(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x).reshape(-1, *x.shape[3:])[valid]
        return np.broadcast_to(x[None], (seeds, *x.shape))

    buffer = td3bc.Buffer(
        obs=jnp.asarray((obs - mean[:, None]) / std[:, None], jnp.float32),
        action=jnp.asarray(flat(train.action) / task.max_action, jnp.float32),
        reward=jnp.asarray(flat(train.reward), jnp.float32),
        next_obs=jnp.asarray((next_obs - mean[:, None]) / std[:, None], jnp.float32),
        terminal=jnp.asarray(flat(train.terminal)))
    return buffer, norm


def make_policy(task: PointMassTask, config: td3bc.TD3BCConfig, actor: dict,
                norm: Normalizer) -> Callable:
    """act_fn for `rollout`: standardise (s, augmentation), act, scale to the task's units."""
    def act_fn(obs: jax.Array, episode_input: jax.Array, key: jax.Array) -> jax.Array:
        del key
        state = norm(jnp.concatenate([obs, episode_input]))
        return task.max_action * td3bc.act(config, actor, state)
    return act_fn


def evaluate_open_loop(task: PointMassTask, config: td3bc.TD3BCConfig, actors: dict,
                       norms: Normalizer, held: Deployments, inputs: np.ndarray, n_context: int,
                       key: jax.Array) -> jax.Array:
    """Mean return per seed over every held-out episode i >= N_c: [S]."""
    hidden = jnp.asarray(held.hidden[:, n_context:])

    def one_seed(actor: dict, norm: Normalizer, episode_inputs: jax.Array) -> jax.Array:
        played = rollout(task, make_policy(task, config, actor, norm), key, hidden,
                         episode_inputs)
        return played.reward.sum(-1).mean()

    return jax.vmap(one_seed)(actors, norms, jnp.asarray(inputs))


def train_policies(task: PointMassTask, config: PipelineConfig, buffer: td3bc.Buffer,
                   norms: Normalizer, evaluate: Callable, key: jax.Array, desc: str,
                   progress: bool) -> tuple[td3bc.TD3BCState, np.ndarray, np.ndarray]:
    """TD3+BC for all seeds at once (vmap), evaluated every `eval_every` calls."""
    cfg = config.td3bc
    obs_dim, act_dim = buffer.obs.shape[-1], buffer.action.shape[-1]
    seeds = buffer.obs.shape[0]
    state = jax.vmap(lambda k: td3bc.init(cfg, k, obs_dim, act_dim))(jax.random.split(key, seeds))
    update = jax.jit(jax.vmap(td3bc.make_update(cfg)), donate_argnums=0)
    n_calls = cfg.train_steps // cfg.updates_per_call
    steps, curve = [], []
    for call in tqdm(range(1, n_calls + 1), desc=f'TD3+BC {desc}', disable=not progress):
        state, _ = update(state, buffer)
        if call % config.eval_every == 0 or call == n_calls:
            steps.append(call * cfg.updates_per_call)
            curve.append(np.asarray(evaluate(state.actor)))
    return state, np.array(steps), np.stack(curve)


def closed_loop_returns(task: PointMassTask, config: PipelineConfig, state: td3bc.TD3BCState,
                        norms: Normalizer, augmentation: Augmentation, held: Deployments,
                        key: jax.Array) -> np.ndarray:
    """COSPA on its own episodes: the context of episode i is the policy's episodes before it.

    The first N_c episodes of each held-out deployment are the behaviour policy's (there is
    nothing to predict from yet); from then on the policy plays, its episodes are encoded and
    fed back to the predictor. Mean return per seed over episodes N_c..M-1.
    """
    n_context = config.predictor.context
    m = held.shape[1]
    returns = []
    for seed, arrays in enumerate(augmentation.arrays):
        actor = jax.tree.map(lambda x, s=seed: x[s], state.actor)
        norm = Normalizer(norms.mean[seed], norms.std[seed])
        policy = make_policy(task, config.td3bc, actor, norm)
        feature_norm = Normalizer(**arrays['feature_norm'])
        latent_norm = Normalizer(**arrays['latent_norm'])

        def codes(d: Deployments, arrays: dict = arrays, fn: Normalizer = feature_norm,
                  ln: Normalizer = latent_norm) -> jax.Array:
            return ln(cpc.encode_episodes(config.cpc, arrays['cpc'], fn(transition_features(d)),
                                          d.mask))

        history = codes(held.select(slice(None)))[:, :n_context]
        seed_returns = []
        for i in range(n_context, m):
            window = history[:, -n_context:][:, None]
            code = predictor.predict(config.predictor, arrays['predictor'], window)[:, 0]
            played = rollout(task, policy, jax.random.fold_in(key, seed * m + i),
                             jnp.asarray(held.hidden[:, i:i + 1]), code[:, None])
            seed_returns.append(played.reward.sum(-1).mean())
            history = jnp.concatenate([history, codes(played)], 1)
        returns.append(float(np.mean(seed_returns)))
    return np.array(returns)


def fit_and_evaluate(task: PointMassTask, deployments: Deployments, config: PipelineConfig,
                     methods: tuple[str, ...] = ('cospa', 'blind', 'oracle'),
                     key: jax.Array | None = None, progress: bool = True
                     ) -> dict[str, MethodResult]:
    """Train each method for `config.seeds` seeds on the same data and evaluate it."""
    unknown = set(methods) - set(METHODS)
    if unknown:
        raise ValueError(f'unknown methods {sorted(unknown)}; choose from {METHODS}')
    needs_z = {'oracle', 'noisy_oracle'} & set(methods)
    if needs_z and not np.isfinite(deployments.hidden).all():
        raise ValueError(f'{sorted(needs_z)} need the true hidden parameter, which these '
                         'deployments do not record (only simulated bags have it)')
    if not np.isfinite(deployments.hidden).all():
        raise ValueError('evaluation replays held-out deployments in simulation under their '
                         'true z, which these deployments do not record')
    key = jax.random.key(0) if key is None else key
    train, held = split(deployments, config.train_fraction)
    n_context = config.predictor.context
    if held.shape[1] <= n_context:
        raise ValueError(f'deployments of {held.shape[1]} episodes leave none to evaluate after '
                         f'a context of {n_context}')
    results = {}
    for method in methods:
        start = time.perf_counter()
        method_key, rl_key, eval_key, loop_key = jax.random.split(jax.random.fold_in(
            key, METHODS.index(method)), 4)
        if method == 'cospa':
            aug = augment_cospa(task, train, held, config, method_key, progress)
        elif method == 'blind':
            empty = np.zeros((config.seeds, *train.hidden.shape, 0), np.float32)
            aug = Augmentation(empty, np.zeros((config.seeds, held.shape[0],
                                                held.shape[1] - n_context, 0), np.float32))
        else:
            aug = augment_oracle(task, train, held, n_context, config.seeds,
                                 config.noisy_oracle_p if method == 'noisy_oracle' else None,
                                 method_key)
        buffer, norms = build_buffers(task, train, aug.train)
        evaluate = jax.jit(lambda actors, norms=norms, aug=aug, k=eval_key: evaluate_open_loop(
            task, config.td3bc, actors, norms, held, aug.evaluate, n_context, k))
        state, steps, curve = train_policies(task, config, buffer, norms, evaluate, rl_key,
                                             method, progress)
        result = MethodResult(method, curve[-1], steps, curve, extras=dict(aug.extras))
        if method == 'cospa':
            result.closed_loop = closed_loop_returns(task, config, state, norms, aug, held,
                                                     loop_key)
        result.extras['seconds'] = time.perf_counter() - start
        result.policy = {'actor': jax.tree.map(lambda x: np.asarray(x[0]), state.actor),
                         'state_norm': {'mean': np.asarray(norms.mean[0]),
                                        'std': np.asarray(norms.std[0])},
                         **(aug.arrays[0] if aug.arrays else {})}
        results[method] = result
    return results
