"""COSPA and its baselines on deployment arrays: fit, then evaluate in simulation.

The data comes either from bags (the trainer) or from `generate_deployments` (the fast
in-process path); both give `Deployments`, and everything below only sees those.

`fit` needs no z: COSPA and Blind train on what a robot records; only the Oracle reads the
true z. It reports diagnostics that need no z (held-out CPC accuracy and predictor error, the
TD3+BC losses, how well the codes cluster) and flags seeds whose policy collapsed.

`evaluate` replays held-out deployments in simulation and never selects episodes by their true
z. Deployments are split by index: the first `train_fraction` train every learned part, the
rest are held out. Each evaluated episode i of a held-out deployment gets as its context the
N_c episodes before it *in that deployment*, played by the behaviour policy (the paper's
problem formulation); the policy then plays episode i under that episode's z. `closed_loop`
instead feeds back the policy's own previous episodes, as on a robot.
"""
from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from cospa_core import baselines, cpc, diagnostics, predictor, td3, td3bc, vrnn
from cospa_core.baselines import BASELINES, WITHIN_EPISODE
from cospa_core.configs import PipelineConfig
from cospa_core.deployments import (
    Deployments,
    Normalizer,
    belief_rollout,
    rollout,
    split,
    split_archive_ids,
    transition_features,
)
from cospa_core.mujoco_tasks import MujocoTask
from cospa_core.point_mass import PointMassTask
from cospa_core.predictor import deployment_windows, padded_window
from cospa_core.probe import class_ids, linear_probe_accuracy
from cospa_core.schedules import sample_hidden_parameters
from cospa_core.seed_training import train_seeds
from cospa_core.stats import summarize
from cospa_core.task_interface import Task

METHODS = ('cospa', 'blind', 'oracle', 'noisy_oracle', *BASELINES)
NEEDS_Z = ('oracle', 'noisy_oracle')
CLOSED_LOOP = ('cospa', *BASELINES)  # the methods whose input comes from their own episodes
CPC_EVAL_BATCHES = 8  # held-out CPC accuracy: the mean over this many sampled batches


@dataclass
class MethodResult:
    """One method's trained seeds: their policies, diagnostics and (once evaluated) scores."""

    method: str
    policy: dict[str, Any]                  # arrays, leading axis = seed
    diagnostics: dict[str, Any]             # z-free training diagnostics
    health: list[dict[str, Any]]            # per seed: diagnostics.seed_health
    curve_steps: np.ndarray                 # [evals] TD3+BC updates at each evaluation
    curve_returns: np.ndarray               # [evals, seeds]; empty without z
    open_loop: np.ndarray | None = None     # [seeds] mean return per seed
    closed_loop: np.ndarray | None = None   # [seeds]: the methods with a context (evaluate)
    extras: dict[str, Any] = field(default_factory=dict)

    @property
    def healthy_seeds(self) -> list[int]:
        return [s for s, h in enumerate(self.health) if h['healthy']]


def has_jax_dynamics(task: Task) -> bool:
    """True when the pipeline can train a behaviour policy and record deployments of the task
    inside one JAX program (the point masses); a legged robot's archive is recorded first."""
    return isinstance(task, PointMassTask)


def require_jax_dynamics(task: Task, what: str) -> None:
    """Raise ValueError, saying what to do instead, unless the task `has_jax_dynamics`."""
    if not has_jax_dynamics(task):
        raise ValueError(f'{what} plays the task in JAX, as the point-mass tasks are; '
                         f'{task.name!r} is not: record its deployments with '
                         '`cospa bags generate --task TASK --out DIR` (or over ROS, with the '
                         'simulator node and the logger), then `cospa train --bags DIR`')


def can_evaluate(task: Task) -> bool:
    """True when trained policies can be scored on the task in process: the point masses in
    JAX, the legged robots in MuJoCo (cospa_core.mujoco_evaluation)."""
    return has_jax_dynamics(task) or isinstance(task, MujocoTask)


def require_evaluator(task: Task, what: str) -> None:
    """Raise ValueError, saying what to do instead, unless the task `can_evaluate`."""
    if not can_evaluate(task):
        raise ValueError(f'{what} replays held-out deployments in simulation, which task '
                         f'{task.name!r} has none of: deploy the policy with the policy node '
                         'and record its deployments with the logger')


def generate_deployments(task: PointMassTask, config: PipelineConfig, key: jax.Array,
                         progress: bool = True) -> tuple[Deployments, dict, dict]:
    """Train the behaviour policy (blind to z) and record `config.n_deployments` with noise."""
    require_jax_dynamics(task, 'generating deployments')
    train_key, z_key, record_key = jax.random.split(key, 3)
    params, metrics = td3.train_behaviour(task, config.behaviour, train_key, progress=progress)
    deployments = record_deployments(task, config, params, z_key, record_key)
    return deployments, params, metrics


def record_deployments(task: PointMassTask, config: PipelineConfig, behaviour: dict,
                       z_key: jax.Array, record_key: jax.Array) -> Deployments:
    """`config.n_deployments` played by the behaviour policy with its exploration noise."""
    hidden = sample_hidden_parameters(z_key, task.schedule, config.n_deployments,
                                      task.episodes_per_deployment, config.random_phase)
    act_fn = td3.behaviour_act_fn(config.behaviour, behaviour, task.max_action,
                                  config.behaviour.expl_noise)
    return jax.jit(lambda k, z: rollout(task, act_fn, k, z))(record_key, hidden).to_numpy()


# ----------------------------------------------------------------------------- episode inputs
# Each method augments the state with a per-episode vector: COSPA's code, the true z, or none.

def hidden_feature(task: Task, hidden: np.ndarray) -> np.ndarray:
    """z standardised over the schedule's support, [..., 1]."""
    support = task.schedule.support()
    return ((np.asarray(hidden)[..., None] - support.mean()) / (support.std() + 1e-6)
            ).astype(np.float32)


def noisy_hidden(task: Task, hidden: np.ndarray, p: float, seeds: int,
                 key: jax.Array) -> np.ndarray:
    """[seeds, *hidden.shape]: z replaced per episode by a uniform draw from the support, with
    the probability that makes P(z~ = z) = p."""
    support = task.schedule.support()
    k = support.size
    sigma = min(1.0, (1.0 - p) * k / (k - 1))   # P(z~ = z) = 1 - sigma (k - 1) / k
    swap_key, pick_key = jax.random.split(key)
    swap = jax.random.bernoulli(swap_key, sigma, (seeds, *hidden.shape))
    pick = jax.random.choice(pick_key, jnp.asarray(support), (seeds, *hidden.shape))
    return np.asarray(jnp.where(swap, pick, jnp.asarray(hidden)[None]))


def context_windows(latents: jax.Array, n_context: int) -> jax.Array:
    """[N, M, d] -> [N, M - N_c, N_c, d]: for each episode i >= N_c, the codes of i-N_c..i-1."""
    return deployment_windows(latents, n_context)[:, n_context:]


def episode_codes(config: PipelineConfig, arrays: dict, deployments: Deployments) -> jax.Array:
    """One seed's standardised CPC code of every episode, [N, M, d]."""
    features = Normalizer(**arrays['feature_norm'])(transition_features(deployments))
    latents = cpc.encode_episodes(config.cpc, arrays['cpc'], features, deployments.mask)
    return Normalizer(**arrays['latent_norm'])(latents)


def predicted_codes(config: PipelineConfig, arrays: dict, codes: jax.Array) -> jax.Array:
    """One seed's predicted code of each episode i >= N_c from the codes before it."""
    windows = context_windows(codes, config.predictor.context)
    return predictor.predict(config.predictor, arrays['predictor'], windows)


def _held_out_cpc_accuracy(config: PipelineConfig, params: dict, features: jax.Array,
                           mask: jax.Array, archive: jax.Array, key: jax.Array) -> jax.Array:
    """One seed's CPC accuracy on batches drawn from held-out deployments."""
    def one(k: jax.Array) -> jax.Array:
        batch = cpc.sample_batch(config.cpc, k, features, mask, archive)
        return cpc.loss_fn(params, config.cpc, batch)[1]['accuracy']
    return jax.vmap(one)(jax.random.split(key, CPC_EVAL_BATCHES)).mean()


# Every seed's, as one program (compiled once per configuration and shape, not op by op).
_held_out_cpc_accuracy_seeds = jax.jit(jax.vmap(_held_out_cpc_accuracy,
                                                in_axes=(None, 0, None, None, None, 0)),
                                       static_argnums=0)


def fit_cospa(task: Task, train: Deployments, held: Deployments,
              config: PipelineConfig, key: jax.Array, progress: bool,
              archives: tuple[np.ndarray, np.ndarray] | None = None
              ) -> tuple[np.ndarray, dict[str, Any], dict[str, Any], dict[str, Any]]:
    """CPC and the predictor for all seeds at once, on the training deployments.

    `archives`: the archive of each (training, held-out) deployment, for CPC's negatives
    (default: one archive). Returns (the training episodes' codes for TD3+BC [S, N, M, d], as
    `config.policy_code` says; arrays with a seed axis; diagnostics; plot extras).
    """
    if archives is None:
        archives = (np.zeros(train.shape[0], int), np.zeros(held.shape[0], int))
    archive_train, archive_held = (jnp.asarray(a) for a in archives)
    feature_norm = Normalizer.fit(transition_features(train), train.mask)
    features_train = feature_norm(transition_features(train))
    features_held = feature_norm(transition_features(held))
    seeds = config.seeds
    cpc_keys, pred_keys = jax.random.split(key, (2, seeds))
    held_out_keys = jax.random.split(jax.random.fold_in(key, 1), seeds)  # not CPC's own draws
    mask_train = jnp.asarray(train.mask)

    cpc_state = jax.vmap(lambda k: cpc.init(config.cpc, k, features_train.shape[-1]))(cpc_keys)
    cpc_state, cpc_history = train_seeds(
        cpc.make_update(config.cpc), cpc_state, (features_train, mask_train, archive_train),
        (None, None, None),
        config.cpc.train_steps // config.cpc.updates_per_call, 'CPC', progress)

    def encode(params: dict, features: jax.Array, mask: jax.Array) -> jax.Array:
        return cpc.encode_episodes(config.cpc, params, features, mask)

    encode_seeds = jax.vmap(encode, in_axes=(0, None, None))
    latents_train = encode_seeds(cpc_state.params, features_train, mask_train)  # [S, N, M, d]
    latents_held = encode_seeds(cpc_state.params, features_held, held.mask)
    latent_norm = jax.vmap(Normalizer.fit)(latents_train)
    codes_train = jax.vmap(lambda n, x: n(x))(latent_norm, latents_train)
    codes_held = jax.vmap(lambda n, x: n(x))(latent_norm, latents_held)

    pred_state = jax.vmap(lambda k: predictor.init(config.predictor, k, config.cpc.latent_dim))(
        pred_keys)
    pred_state, pred_history = train_seeds(
        predictor.make_update(config.predictor), pred_state, (codes_train,), (0,),
        config.predictor.train_steps // config.predictor.updates_per_call, 'predictor', progress)
    n_context = config.predictor.context
    prediction = jax.vmap(lambda p, c: predictor.predict(
        config.predictor, p, context_windows(c, n_context)))(pred_state.params, codes_held)
    target = codes_held[:, :, n_context:]
    held_accuracy = _held_out_cpc_accuracy_seeds(
        config, cpc_state.params, features_held, jnp.asarray(held.mask), archive_held,
        held_out_keys)

    references = [diagnostics.drift_reference(np.asarray(codes_train[s]),
                                              np.asarray(codes_held[s]), seed=s)
                  for s in range(seeds)]
    arrays = {'cpc': cpc_state.params, 'predictor': pred_state.params,
              'feature_norm': {k: jnp.broadcast_to(v, (seeds, *v.shape))
                               for k, v in feature_norm._asdict().items()},
              'latent_norm': latent_norm._asdict(),
              'drift': {'codes': np.stack([r[0] for r in references]),
                        'threshold': np.array([r[1] for r in references], np.float32)}}
    arrays = jax.tree.map(np.asarray, arrays)
    policy_codes = codes_train
    if config.policy_code == 'predicted':
        policy_codes = jax.vmap(lambda p, c: predictor.predict(
            config.predictor, p, deployment_windows(c, n_context)))(pred_state.params, codes_train)
    report = {
        'cpc_accuracy_train': summarize(np.asarray(cpc_history[-1]['accuracy']).mean(-1)),
        'cpc_accuracy_held_out': summarize(np.asarray(held_accuracy)),
        'predictor_mse_train': summarize(np.asarray(pred_history[-1]['loss']).mean(-1)),
        'predictor_mse_held_out': summarize(np.asarray(((prediction - target) ** 2)
                                                       .mean((1, 2, 3)))),
        'code_separation': [diagnostics.code_separation(np.asarray(codes_held[s]), seed=s)
                            for s in range(seeds)]}
    if np.isfinite(train.hidden).all() and np.isfinite(held.hidden).all():
        support = task.schedule.support()
        d = config.cpc.latent_dim
        report['probe_accuracy'] = summarize(np.array([linear_probe_accuracy(
            np.asarray(latents_train[s]).reshape(-1, d),
            class_ids(train.hidden.reshape(-1), support),
            np.asarray(latents_held[s]).reshape(-1, d),
            class_ids(held.hidden.reshape(-1), support)) for s in range(seeds)]))
    extras = {'inferred': np.asarray(target[0]), 'predicted': np.asarray(prediction[0]),
              'held_full_hidden': held.hidden, 'held_latents': np.asarray(latents_held[0])}
    return np.asarray(policy_codes), arrays, report, extras


# ----------------------------------------------------------------------------- offline RL

def _states(obs: np.ndarray, augmentation: np.ndarray) -> np.ndarray:
    """concat(s, augmentation): per step [N, M, H, k], or per episode [N, M, k], tiled over its
    steps."""
    if augmentation.ndim < obs.ndim:
        augmentation = augmentation[..., None, :]
    tiled = np.broadcast_to(augmentation, (*obs.shape[:-1], augmentation.shape[-1]))
    return np.concatenate([obs, tiled], -1)


def build_buffers(task: Task, train: Deployments, augmentation: np.ndarray,
                  next_augmentation: np.ndarray | None = None
                  ) -> tuple[td3bc.Buffer, Normalizer, bool]:
    """TD3+BC buffers of standardised states and actions in [-1, 1], and the state normalisers.

    `augmentation` [S, N, M, k] per episode or [S, N, M, H, k] per step; `next_augmentation`
    that of s' where it differs (a belief that moved within the episode). With the same
    augmentation for every seed (Blind, Oracle) one buffer [T, ...] is shared by all seeds;
    otherwise each seed has its own, [S, T, ...]. Normalisers are per seed.
    """
    seeds = augmentation.shape[0]
    shared = next_augmentation is None and bool(np.array_equal(
        augmentation, np.broadcast_to(augmentation[:1], augmentation.shape)))
    per_buffer = augmentation[:1] if shared else augmentation
    per_next = per_buffer if next_augmentation is None else next_augmentation
    valid = np.asarray(train.mask).reshape(-1)

    def flat_states(x: np.ndarray, inputs: np.ndarray) -> np.ndarray:
        states = np.stack([_states(x, a) for a in inputs])
        return states.reshape(states.shape[0], -1, states.shape[-1])[:, valid]

    obs, next_obs = flat_states(train.obs, per_buffer), flat_states(train.next_obs, per_next)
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


def make_policy(task: Task, config: td3bc.TD3BCConfig, actor: dict,
                norm: Normalizer) -> Callable:
    """act_fn for `rollout`: standardise (s, augmentation), act, scale to the task's units."""
    def act_fn(obs: jax.Array, episode_input: jax.Array, key: jax.Array) -> jax.Array:
        del key
        state = norm(jnp.concatenate([obs, episode_input]))
        return task.max_action * td3bc.act(config, actor, state)
    return act_fn


def train_policies(config: PipelineConfig, buffer: td3bc.Buffer, shared: bool,
                   evaluate: Callable | None, key: jax.Array, desc: str, progress: bool
                   ) -> tuple[td3bc.TD3BCState, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """TD3+BC for all seeds at once (vmap); with `evaluate`, a learning curve every
    `eval_every` calls. Returns (state, curve steps, curve [evals, S], losses [calls, S])."""
    cfg = config.td3bc
    obs_dim, act_dim = buffer.obs.shape[-1], buffer.action.shape[-1]
    state = jax.jit(jax.vmap(lambda k: td3bc.init(cfg, k, obs_dim, act_dim)))(
        jax.random.split(key, config.seeds))
    update = jax.jit(jax.vmap(td3bc.make_update(cfg), in_axes=(0, None if shared else 0)),
                     donate_argnums=0)
    n_calls = cfg.train_steps // cfg.updates_per_call
    steps, curve, losses = [], [], []
    for call in tqdm(range(1, n_calls + 1), desc=f'TD3+BC {desc}', disable=not progress):
        state, metrics = update(state, buffer)
        losses.append(metrics)
        if evaluate is not None and (call % config.eval_every == 0 or call == n_calls):
            steps.append(call * cfg.updates_per_call)
            curve.append(np.asarray(evaluate(state.actor)))
    losses = jax.device_get(losses)
    losses = {name: np.stack([m[name] for m in losses]) for name in losses[0]}
    curve = np.stack(curve) if curve else np.zeros((0, config.seeds), np.float32)
    return state, np.array(steps, int), curve, losses


def _policy_health(config: PipelineConfig, state: td3bc.TD3BCState,
                   buffer: td3bc.Buffer, shared: bool, max_rows: int = 20_000
                   ) -> list[dict[str, Any]]:
    """diagnostics.seed_health of every seed on (up to max_rows of) its training buffer."""
    rows = np.linspace(0, buffer.reward.shape[-1] - 1, min(max_rows, buffer.reward.shape[-1]),
                       dtype=int)
    sample = jax.tree.map(lambda x: x[rows] if shared else x[:, rows], buffer)

    def one(actor: dict, critic: dict, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        pi = td3bc.act(config.td3bc, actor, obs)
        return pi, td3bc.q_value(config.td3bc, critic, obs, pi)

    pi, q = jax.jit(jax.vmap(one, in_axes=(0, 0, None if shared else 0)))(
        state.actor, state.critic, sample.obs)
    data_actions = np.broadcast_to(np.asarray(sample.action), pi.shape)
    reward = np.asarray(buffer.reward)
    return [diagnostics.seed_health(np.asarray(pi[s]), data_actions[s], np.asarray(q[s]),
                                    (float(reward.min()), float(reward.max())),
                                    config.td3bc.gamma)
            for s in range(config.seeds)]


# ----------------------------------------------------------------------------- evaluation

def episode_inputs(task: Task, config: PipelineConfig, result: MethodResult,
                   held: Deployments, key: jax.Array) -> np.ndarray:
    """Each seed's input for every held-out episode i >= N_c: [S, N, M - N_c, k].

    COSPA: the code predicted from the (behaviour policy's) episodes before i; VRNN: its prior's
    forecast from them; Oracle: the episode's z; Blind: nothing. BOReL-- and ContraBAR-- have
    none: their input is a belief over the episode being played (`belief_open_loop`).
    """
    n_context = config.predictor.context
    seeds = result.policy['state_norm']['mean'].shape[0]
    hidden = np.asarray(held.hidden)[:, n_context:]
    if result.method in WITHIN_EPISODE:
        raise ValueError(f'{result.method} has no per-episode input: its belief moves within '
                         'the episode it plays')
    if result.method == 'vrnn':
        return baselines.forecast_inputs(config, result.policy, held)
    if result.method == 'cospa':
        def one(arrays: dict) -> jax.Array:
            return predicted_codes(config, arrays, episode_codes(config, arrays, held))
        arrays = {k: result.policy[k] for k in ('cpc', 'predictor', 'feature_norm',
                                                'latent_norm')}
        return np.asarray(jax.vmap(one)(arrays))
    if result.method == 'oracle':
        return np.repeat(hidden_feature(task, hidden)[None], seeds, 0)
    if result.method == 'noisy_oracle':
        return hidden_feature(task, noisy_hidden(task, hidden, config.noisy_oracle_p, seeds,
                                                  key))
    return np.zeros((seeds, *hidden.shape, 0), np.float32)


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


def belief_open_loop(task: PointMassTask, config: PipelineConfig, method: str, actors: dict,
                     norms: Normalizer, policy: dict, held: Deployments, key: jax.Array
                     ) -> jax.Array:
    """`evaluate_open_loop` for BOReL-- and ContraBAR--: each seed's policy on its own belief
    over the episode it plays. Mean return per seed over every held-out episode i >= N_c: [S]."""
    hidden = jnp.asarray(held.hidden[:, config.predictor.context:])
    steps = baselines.learner_config(config, method).inference_steps
    learned = {k: policy[k] for k in (method, 'feature_norm')}

    def one_seed(actor: dict, norm: Normalizer, learned: dict) -> jax.Array:
        played = belief_rollout(task, make_policy(task, config.td3bc, actor, norm),
                                baselines.belief_function(method, config, learned), key,
                                hidden, steps)
        return played.reward.sum(-1).mean()

    return jax.vmap(one_seed)(actors, norms, learned)


def open_loop_scorer(task: PointMassTask, config: PipelineConfig, result: MethodResult,
                     held: Deployments, input_key: jax.Array, key: jax.Array
                     ) -> Callable[[dict], jax.Array]:
    """score(actors) -> [S]: the method's open-loop return on the held-out deployments, jitted;
    the inputs that need no actor are computed once."""
    norms = Normalizer(**result.policy['state_norm'])
    if result.method in WITHIN_EPISODE:
        return jax.jit(lambda actors: belief_open_loop(task, config, result.method, actors,
                                                       norms, result.policy, held, key))
    inputs = episode_inputs(task, config, result, held, input_key)
    return jax.jit(lambda actors: evaluate_open_loop(task, config.td3bc, actors, norms, held,
                                                     inputs, config.predictor.context, key))


def play_closed_loop(task: PointMassTask, config: PipelineConfig, policy: dict,
                     hidden: np.ndarray, key: jax.Array, context: Deployments | None = None
                     ) -> Deployments:
    """Every seed of a COSPA policy on its own episodes, as on a robot: [S, N, M', H, ...].

    Episode i's code is predicted from the codes of the policy's own episodes before it. With
    `context` (the behaviour policy's first N_c episodes of each deployment, the evaluation
    protocol) the policy plays episodes N_c.. of `hidden` [N, M]; without, it plays them all,
    the first N_c from padded windows (`predictor.padded_window`), as the policy node does.
    """
    n_context = config.predictor.context
    norms = Normalizer(**policy['state_norm'])

    def episode(actor: dict, norm: Normalizer, arrays: dict, window: jax.Array,
                hidden: jax.Array, key: jax.Array) -> tuple[Deployments, jax.Array]:
        code = predictor.predict(config.predictor, arrays['predictor'], window)
        played = rollout(task, make_policy(task, config.td3bc, actor, norm), key,
                         hidden[:, None], code[:, None])
        return played, episode_codes(config, arrays, played)[:, 0]

    step = jax.jit(jax.vmap(episode, in_axes=(0, 0, 0, 0, None, None)))
    seeds = norms.mean.shape[0]
    if context is None:
        first, codes = 0, np.zeros((seeds, hidden.shape[0], 0, config.cpc.latent_dim))
    else:
        context = Deployments(*(np.asarray(x)[:, :n_context] for x in context))
        first = n_context
        codes = np.asarray(jax.vmap(lambda a: episode_codes(config, a, context))(policy))
    played = []
    for i in range(first, hidden.shape[1]):
        window = jnp.asarray(padded_window(codes, n_context))
        episode_played, code = step(policy['actor'], norms, policy, window,
                                    jnp.asarray(hidden[:, i]), jax.random.fold_in(key, i))
        played.append(jax.tree.map(np.asarray, episode_played))
        codes = np.concatenate([codes, np.asarray(code)[:, :, None]], 2)[:, :, -n_context:]
    return Deployments(*(np.concatenate(xs, 2) for xs in zip(*played, strict=True)))


def closed_loop_returns(task: PointMassTask, config: PipelineConfig, policy: dict,
                        held: Deployments, key: jax.Array) -> np.ndarray:
    """COSPA on its own episodes: the context of episode i is the policy's episodes before it.

    The first N_c episodes of each held-out deployment are the behaviour policy's (there is
    nothing to predict from yet); from then on the policy plays, its episodes are encoded and
    fed back to the predictor. Mean return per seed over episodes N_c..M-1.
    """
    played = play_closed_loop(task, config, policy, np.asarray(held.hidden), key, held)
    return np.asarray(played.reward.sum(-1).mean((1, 2)))


def vrnn_closed_loop_returns(task: PointMassTask, config: PipelineConfig, policy: dict,
                             held: Deployments, key: jax.Array) -> np.ndarray:
    """VRNN on its own episodes: `closed_loop_returns`, with the prior's forecast after every
    episode before (the first N_c are the behaviour policy's, the rest the policy's own). [S]."""
    n_context, m = config.predictor.context, held.shape[1]
    norms = Normalizer(**policy['state_norm'])

    def episode(actor: dict, norm: Normalizer, learned: dict, played: Deployments,
                hidden: jax.Array, key: jax.Array) -> Deployments:
        features = Normalizer(**learned['feature_norm'])(transition_features(played))
        forecast = vrnn.forecasts(config.vrnn, learned['vrnn'], features, played.mask)[:, -1]
        return rollout(task, make_policy(task, config.td3bc, actor, norm), key,
                       hidden[:, None], forecast[:, None])

    step = jax.jit(jax.vmap(episode, in_axes=(0, 0, 0, 0, None, None)))
    learned = {k: policy[k] for k in ('vrnn', 'feature_norm')}
    seeds = norms.mean.shape[0]
    # Every seed's deployments so far, all M episodes long (one compile): episodes not yet
    # played are masked out, and the filter carries its state over them.
    history = Deployments(*(np.repeat(np.asarray(x)[None], seeds, 0) for x in held))
    history = history._replace(mask=history.mask & (np.arange(m) < n_context)[:, None])
    hidden, returns = np.asarray(held.hidden), []
    for i in range(n_context, m):
        played = jax.tree.map(np.asarray, step(policy['actor'], norms, learned, history,
                                               jnp.asarray(hidden[:, i]),
                                               jax.random.fold_in(key, i)))
        returns.append(played.reward.sum(-1)[:, :, 0])
        history = Deployments(*(np.concatenate([h[:, :, :i], p, h[:, :, i + 1:]], 2)
                                for h, p in zip(history, played, strict=True)))
    return np.stack(returns, -1).mean((1, 2))


def evaluate(task: Task, config: PipelineConfig, result: MethodResult,
             held: Deployments, key: jax.Array, closed_loop: bool = True) -> MethodResult:
    """Score every seed on the held-out deployments in simulation (needs their z)."""
    require_evaluator(task, 'evaluation')
    if not np.isfinite(held.hidden).all():
        raise ValueError('evaluation replays held-out deployments in simulation under their '
                         'z, which these deployments do not record; take z from the task\'s '
                         'schedule instead (cospa evaluate --z schedule)')
    n_context = config.predictor.context
    if held.shape[1] <= n_context:
        raise ValueError(f'deployments of {held.shape[1]} episodes leave none to evaluate after '
                         f'a context of {n_context}')
    input_key, eval_key, loop_key = jax.random.split(key, 3)
    config = with_task_action_units(task, config)
    loop = closed_loop and result.method in CLOSED_LOOP
    if not has_jax_dynamics(task):  # a legged robot, in MuJoCo
        from cospa_core import mujoco_evaluation
        seed = int(jax.random.randint(eval_key, (), 0, 2**31 - 1))
        if result.method in WITHIN_EPISODE:
            open_loop = mujoco_evaluation.belief_open_loop_returns(
                task, config, result.method, result.policy, held, seed)
            return dataclasses.replace(result, open_loop=open_loop,
                                       closed_loop=open_loop.copy() if loop else None)
        inputs = episode_inputs(task, config, result, held, input_key)
        open_loop = mujoco_evaluation.open_loop_returns(task, config, result.policy, held,
                                                        inputs, seed)
        closed = (mujoco_evaluation.closed_loop_returns(task, config, result.policy, held, seed)
                  if loop and result.method == 'cospa' else None)
        return dataclasses.replace(result, open_loop=open_loop, closed_loop=closed)
    score = open_loop_scorer(task, config, result, held, input_key, eval_key)
    open_loop = np.asarray(score(result.policy['actor']))
    closed = None
    if loop and result.method == 'cospa':
        closed = closed_loop_returns(task, config, result.policy, held, loop_key)
    elif loop and result.method == 'vrnn':
        closed = vrnn_closed_loop_returns(task, config, result.policy, held, loop_key)
    elif loop:  # a belief within the episode: its own episodes are all it ever sees
        closed = open_loop.copy()
    return dataclasses.replace(result, open_loop=open_loop, closed_loop=closed)


# ----------------------------------------------------------------------------- fit

def with_task_action_units(task: Task, config: PipelineConfig) -> PipelineConfig:
    """The actor acts in [-1, 1]; its BC penalty and critic input are in the task's units."""
    return dataclasses.replace(config, td3bc=dataclasses.replace(
        config.td3bc, max_action=task.max_action))


def records_z(deployments: Deployments | Sequence[Deployments]) -> bool:
    """True when every episode played records its true z (simulated data); the padding of a
    short or salvaged deployment, with no steps, records none and does not count."""
    parts = [deployments] if isinstance(deployments, Deployments) else deployments
    return all(np.isfinite(np.asarray(p.hidden)[np.asarray(p.mask).any(-1)]).all()
               for p in parts)


def check_methods(methods: tuple[str, ...],
                  deployments: Deployments | Sequence[Deployments]) -> None:
    """Raise ValueError for an unknown method, or one that needs z the data lacks."""
    unknown = [m for m in methods if m not in METHODS]
    if unknown or not methods:
        raise ValueError(f'unknown methods {unknown}; choose from {", ".join(METHODS)}')
    needs_z = [m for m in methods if m in NEEDS_Z]
    if needs_z and not records_z(deployments):
        raise ValueError(f'{",".join(needs_z)} needs the true hidden parameter z, which this '
                         'data does not record (a robot never does; only simulated bags have '
                         'it); train cospa,blind')


def fit(task: Task, deployments: Deployments | Sequence[Deployments],
        config: PipelineConfig,
        methods: tuple[str, ...] = ('cospa', 'blind', 'oracle'), key: jax.Array | None = None,
        progress: bool = True, curves: bool | None = None,
        policy_from: Sequence[int] | None = None
        ) -> tuple[dict[str, MethodResult], Deployments]:
    """Train each method for `config.seeds` seeds on the same data; (results, held out).

    Several datasets (a behaviour archive and the policy's own deployments) train together,
    each split by `config.train_fraction`. `policy_from` (default: all) names the datasets
    whose deployments also train TD3+BC; the others train only the representation (CPC and
    the predictor, the baselines' beliefs), so that the policy imitates the behaviour policy
    while the encoder learns the policy's own episodes. `curves` (default: when every held-out
    episode records z) evaluates the policies in simulation during training, for learning
    curves; it never changes what is trained.
    """
    check_methods(methods, deployments)
    key = jax.random.key(0) if key is None else key
    config = with_task_action_units(task, config)
    train, held = split(deployments, config.train_fraction)
    archives = split_archive_ids(deployments, config.train_fraction)
    rows = slice(None) if policy_from is None else np.isin(archives[0], policy_from)
    if curves is None:
        curves = bool(np.isfinite(held.hidden).all()) and has_jax_dynamics(task)
    results = {}
    for method in methods:
        start = time.perf_counter()
        method_key, rl_key, eval_key, _ = jax.random.split(jax.random.fold_in(
            key, METHODS.index(method)), 4)
        report, extras, arrays, next_augmentation = {}, {}, {}, None
        if method == 'cospa':
            augmentation, arrays, report, extras = fit_cospa(task, train, held, config,
                                                             method_key, progress, archives)
        elif method in BASELINES:
            augmentation, next_augmentation, arrays, report, extras = baselines.fit(
                task, method, train, held, config, method_key, progress)
        elif method == 'blind':
            augmentation = np.zeros((config.seeds, *train.hidden.shape, 0), np.float32)
        elif method == 'oracle':
            augmentation = np.repeat(hidden_feature(task, train.hidden)[None], config.seeds, 0)
        else:
            noise_key, _ = jax.random.split(method_key)
            augmentation = hidden_feature(task, noisy_hidden(
                task, train.hidden, config.noisy_oracle_p, config.seeds, noise_key))
            extras['noisy_oracle_p'] = config.noisy_oracle_p
        buffer, norms, shared = build_buffers(
            task, train.select(rows), augmentation[:, rows],
            None if next_augmentation is None else next_augmentation[:, rows])
        partial = MethodResult(method, {**arrays, 'state_norm': norms._asdict()}, {}, [],
                               np.zeros(0, int), np.zeros((0, config.seeds)))
        evaluate_curve = None
        if curves:
            evaluate_curve = open_loop_scorer(task, config, partial, held,
                                              *jax.random.split(eval_key))
        state, steps, curve, losses = train_policies(config, buffer, shared, evaluate_curve,
                                                     rl_key, method, progress)
        report['td3bc_losses'] = {name: value[-1].tolist() for name, value in losses.items()}
        report['td3bc_loss_curves'] = {name: value.tolist() for name, value in losses.items()}
        report['seconds'] = time.perf_counter() - start
        results[method] = dataclasses.replace(
            partial, policy=jax.tree.map(np.asarray, {**partial.policy, 'actor': state.actor}),
            diagnostics=report, health=_policy_health(config, state, buffer, shared),
            curve_steps=steps, curve_returns=curve, extras=extras)
    return results, held


def evaluation_key(key: jax.Array, method: str) -> jax.Array:
    """The key `fit_and_evaluate` scores `method` with, after fitting with `key`."""
    return jax.random.fold_in(key, 1000 + METHODS.index(method))


def fit_and_evaluate(task: Task, deployments: Deployments | Sequence[Deployments],
                     config: PipelineConfig,
                     methods: tuple[str, ...] = ('cospa', 'blind', 'oracle'),
                     key: jax.Array | None = None, progress: bool = True
                     ) -> tuple[dict[str, MethodResult], Deployments]:
    """`fit`, then, where the data records z and the task `can_evaluate`, `evaluate` every method
    on the held-out deployments in simulation; (results, held out)."""
    key = jax.random.key(0) if key is None else key
    results, held = fit(task, deployments, config, methods, key, progress)
    if not np.isfinite(held.hidden).all() or not can_evaluate(task):
        return results, held
    return {method: evaluate(task, config, result, held, evaluation_key(key, method))
            for method, result in results.items()}, held
