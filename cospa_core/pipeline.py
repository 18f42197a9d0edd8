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

import dataclasses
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
    params, metrics = td3.train_behaviour(task, config.behaviour, train_key, progress=progress)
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


def train_seeds(make_update: Callable, state: Any, data: tuple, data_axes: tuple, n_calls: int,
                desc: str, progress: bool) -> tuple[Any, list[dict]]:
    """Run a learner's `make_update` for all seeds at once: one vmapped program, compiled once."""
    update = jax.jit(jax.vmap(make_update, in_axes=(0, *data_axes)), donate_argnums=0)
    history = []
    for _ in tqdm(range(n_calls), desc=desc, disable=not progress):
        state, metrics = update(state, *data)
        history.append(metrics)
    return state, jax.device_get(history)


def augment_cospa(task: PointMassTask, train: Deployments, held: Deployments,
                  config: PipelineConfig, key: jax.Array, progress: bool) -> Augmentation:
    """All seeds at once: CPC on the training deployments, every episode's code, the predictor."""
    feature_norm = Normalizer.fit(transition_features(train), train.mask)
    features_train = feature_norm(transition_features(train))
    features_held = feature_norm(transition_features(held))
    n_context, seeds = config.predictor.context, config.seeds
    cpc_keys, pred_keys = jax.random.split(key, (2, seeds))

    cpc_state = jax.vmap(lambda k: cpc.init(config.cpc, k, features_train.shape[-1]))(cpc_keys)
    cpc_state, cpc_history = train_seeds(
        cpc.make_update(config.cpc), cpc_state, (features_train, train.mask), (None, None),
        config.cpc.train_steps // config.cpc.updates_per_call, 'CPC', progress)

    def encode(params: dict, features: jax.Array, mask: jax.Array) -> jax.Array:
        return cpc.encode_episodes(config.cpc, params, features, mask)

    encode_seeds = jax.vmap(encode, in_axes=(0, None, None))
    latents_train = encode_seeds(cpc_state.params, features_train, train.mask)  # [S, N, M, d]
    latents_held = encode_seeds(cpc_state.params, features_held, held.mask)
    latent_norm = jax.vmap(Normalizer.fit)(latents_train)
    codes_train = jax.vmap(lambda n, x: n(x))(latent_norm, latents_train)
    codes_held = jax.vmap(lambda n, x: n(x))(latent_norm, latents_held)

    pred_state = jax.vmap(lambda k: predictor.init(config.predictor, k, config.cpc.latent_dim))(
        pred_keys)
    pred_state, _ = train_seeds(
        predictor.make_update(config.predictor), pred_state, (codes_train,), (0,),
        config.predictor.train_steps // config.predictor.updates_per_call, 'predictor', progress)
    prediction = jax.vmap(lambda p, c: predictor.predict(
        config.predictor, p, context_windows(c, n_context)))(pred_state.params, codes_held)
    target = codes_held[:, :, n_context:]

    extras = {
        'predictor_mse': summarize(np.asarray(((prediction - target) ** 2).mean((1, 2, 3)))),
        'cpc_accuracy': summarize(np.array([h['accuracy'] for h in cpc_history[-1:]])[0]
                                  .mean(-1)),
        'inferred': np.asarray(target[0]), 'predicted': np.asarray(prediction[0]),
        'held_full_hidden': held.hidden, 'held_latents': np.asarray(latents_held[0]),
        'held_codes': np.asarray(codes_held)}
    if np.isfinite(train.hidden).all():
        support = task.schedule.support()
        d = config.cpc.latent_dim
        extras['probe_accuracy'] = summarize(np.array([linear_probe_accuracy(
            np.asarray(latents_train[s]).reshape(-1, d), class_ids(train.hidden.reshape(-1),
                                                                   support),
            np.asarray(latents_held[s]).reshape(-1, d), class_ids(held.hidden.reshape(-1),
                                                                  support))
            for s in range(seeds)]))
    arrays = [{'cpc': jax.tree.map(lambda x, s=s: np.asarray(x[s]), cpc_state.params),
               'predictor': jax.tree.map(lambda x, s=s: np.asarray(x[s]), pred_state.params),
               'feature_norm': {k: np.asarray(v) for k, v in feature_norm._asdict().items()},
               'latent_norm': {k: np.asarray(v[s]) for k, v in latent_norm._asdict().items()}}
              for s in range(seeds)]
    return Augmentation(np.asarray(codes_train), np.asarray(prediction), extras, arrays)


# ----------------------------------------------------------------------------- offline RL

def _states(obs: np.ndarray, augmentation: np.ndarray) -> np.ndarray:
    """concat(s, per-episode augmentation tiled over the episode's steps)."""
    tiled = np.broadcast_to(augmentation[..., None, :], (*obs.shape[:-1], augmentation.shape[-1]))
    return np.concatenate([obs, tiled], -1)


def build_buffers(task: PointMassTask, train: Deployments, augmentation: np.ndarray
                  ) -> tuple[td3bc.Buffer, Normalizer, bool]:
    """TD3+BC buffers of standardised states and actions in [-1, 1], and the state normalisers.

    With the same augmentation for every seed (Blind, Oracle) one buffer [T, ...] is shared
    by all seeds; otherwise each seed has its own, [S, T, ...]. Normalisers are per seed.
    """
    seeds = augmentation.shape[0]
    shared = bool(np.array_equal(augmentation, np.broadcast_to(augmentation[:1],
                                                               augmentation.shape)))
    per_buffer = augmentation[:1] if shared else augmentation
    valid = np.asarray(train.mask).reshape(-1)

    def flat_states(x: np.ndarray) -> np.ndarray:
        states = np.stack([_states(x, a) for a in per_buffer])
        return states.reshape(states.shape[0], -1, states.shape[-1])[:, valid]

    obs, next_obs = flat_states(train.obs), flat_states(train.next_obs)
    mean, std = obs.mean(1), obs.std(1) + 1e-6

    def flat(x: np.ndarray) -> np.ndarray:
        return np.asarray(x).reshape(-1, *x.shape[3:])[valid]

    buffer = td3bc.Buffer(
        obs=jnp.asarray((obs - mean[:, None]) / std[:, None], jnp.float32),
        action=jnp.asarray(np.broadcast_to(flat(train.action) / task.max_action,
                                           (len(per_buffer), valid.sum(), task.act_dim))),
        reward=jnp.asarray(np.broadcast_to(flat(train.reward), (len(per_buffer), valid.sum()))),
        next_obs=jnp.asarray((next_obs - mean[:, None]) / std[:, None], jnp.float32),
        terminal=jnp.asarray(np.broadcast_to(flat(train.terminal),
                                             (len(per_buffer), valid.sum()))))
    if shared:
        buffer = jax.tree.map(lambda x: x[0], buffer)
    norm = Normalizer(jnp.asarray(np.broadcast_to(mean, (seeds, mean.shape[-1]))),
                      jnp.asarray(np.broadcast_to(std, (seeds, std.shape[-1]))))
    return buffer, norm, shared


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


def train_policies(config: PipelineConfig, buffer: td3bc.Buffer, shared: bool,
                   evaluate: Callable, key: jax.Array, desc: str, progress: bool
                   ) -> tuple[td3bc.TD3BCState, np.ndarray, np.ndarray]:
    """TD3+BC for all seeds at once (vmap), evaluated every `eval_every` calls."""
    cfg = config.td3bc
    obs_dim, act_dim = buffer.obs.shape[-1], buffer.action.shape[-1]
    state = jax.vmap(lambda k: td3bc.init(cfg, k, obs_dim, act_dim))(
        jax.random.split(key, config.seeds))
    update = jax.jit(jax.vmap(td3bc.make_update(cfg), in_axes=(0, None if shared else 0)),
                     donate_argnums=0)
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
    arrays = jax.tree.map(lambda *xs: jnp.stack(xs), *augmentation.arrays)

    def episode(actor: dict, norm: Normalizer, arrays: dict, history: jax.Array,
                hidden: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        code = predictor.predict(config.predictor, arrays['predictor'], history)
        played = rollout(task, make_policy(task, config.td3bc, actor, norm), key,
                         hidden[:, None], code[:, None])
        features = Normalizer(**arrays['feature_norm'])(transition_features(played))
        new = Normalizer(**arrays['latent_norm'])(
            cpc.encode_episodes(config.cpc, arrays['cpc'], features, played.mask))
        return jnp.concatenate([history[:, 1:], new], 1), played.reward.sum(-1).mean()

    step = jax.jit(jax.vmap(episode, in_axes=(0, 0, 0, 0, None, None)))
    history = jnp.asarray(augmentation.extras['held_codes'])[:, :, :n_context]  # [S, N, N_c, d]
    returns = []
    for i in range(n_context, held.shape[1]):
        history, mean_return = step(state.actor, norms, arrays, history,
                                    jnp.asarray(held.hidden[:, i]), jax.random.fold_in(key, i))
        returns.append(mean_return)
    return np.asarray(jnp.stack(returns).mean(0))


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
    # The actor acts in [-1, 1]; its BC penalty is measured in this task's action units.
    config = dataclasses.replace(config, td3bc=dataclasses.replace(
        config.td3bc, max_action=task.max_action))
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
        buffer, norms, shared = build_buffers(task, train, aug.train)
        evaluate = jax.jit(lambda actors, norms=norms, aug=aug, k=eval_key: evaluate_open_loop(
            task, config.td3bc, actors, norms, held, aug.evaluate, n_context, k))
        state, steps, curve = train_policies(config, buffer, shared, evaluate, rl_key, method,
                                             progress)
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
