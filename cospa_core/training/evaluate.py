"""Trained policies scored in simulation on held-out deployments, open loop and closed loop.

Each evaluated episode i of a held-out deployment gets as its context the N_c episodes before
it *in that deployment*, played by the behaviour policy (the paper's problem formulation); the
policy then plays episode i under that episode's z. The closed loop instead feeds back the
policy's own previous episodes, as on a robot. Evaluation never selects episodes by their true
z. The point masses play in JAX here; the legged robots in MuJoCo (evaluate_legged).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from cospa_core.baselines import fitting as baselines
from cospa_core.baselines import vrnn
from cospa_core.config import PipelineConfig, with_task_action_units
from cospa_core.deployments import (
    Deployments,
    Normalizer,
    transition_features,
)
from cospa_core.methods import CLOSED_LOOP, METHODS, WITHIN_EPISODE
from cospa_core.policy.actor import actor_command, actor_layers
from cospa_core.policy.codes import (
    episode_codes,
    hidden_feature,
    padded_window,
    predict,
    predicted_codes,
)
from cospa_core.sim.point_mass import belief_rollout, rollout
from cospa_core.tasks.interface import Task
from cospa_core.tasks.point_mass import PointMassTask
from cospa_core.training.generate import has_jax_dynamics, require_evaluator
from cospa_core.training.offline_rl import MethodResult, noisy_hidden


def make_policy(task: Task, actor: dict, norm: Normalizer) -> Callable:
    """act_fn for `rollout`: standardise (s, augmentation), act, scale to the task's units."""
    def act_fn(obs: jax.Array, episode_input: jax.Array, key: jax.Array) -> jax.Array:
        del key
        return actor_command(actor_layers(actor), norm.mean, norm.std,
                             jnp.concatenate([obs, episode_input]), task.max_action, jnp)
    return act_fn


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


def evaluate_open_loop(task: PointMassTask, actors: dict, norms: Normalizer, held: Deployments,
                       inputs: np.ndarray, n_context: int, key: jax.Array) -> jax.Array:
    """Mean return per seed over every held-out episode i >= N_c: [S]."""
    hidden = jnp.asarray(held.hidden[:, n_context:])

    def one_seed(actor: dict, norm: Normalizer, episode_inputs: jax.Array) -> jax.Array:
        played = rollout(task, make_policy(task, actor, norm), key, hidden,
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
        played = belief_rollout(task, make_policy(task, actor, norm),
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
    return jax.jit(lambda actors: evaluate_open_loop(task, actors, norms, held,
                                                     inputs, config.predictor.context, key))


def play_closed_loop(task: PointMassTask, config: PipelineConfig, policy: dict,
                     hidden: np.ndarray, key: jax.Array, context: Deployments | None = None
                     ) -> Deployments:
    """Every seed of a COSPA policy on its own episodes, as on a robot: [S, N, M', H, ...].

    Episode i's code is predicted from the codes of the policy's own episodes before it. With
    `context` (the behaviour policy's first N_c episodes of each deployment, the evaluation
    protocol) the policy plays episodes N_c.. of `hidden` [N, M]; without, it plays them all,
    the first N_c from padded windows (`policy.codes.padded_window`), as the policy node does.
    """
    n_context = config.predictor.context
    norms = Normalizer(**policy['state_norm'])

    def episode(actor: dict, norm: Normalizer, arrays: dict, window: jax.Array,
                hidden: jax.Array, key: jax.Array) -> tuple[Deployments, jax.Array]:
        code = predict(config.predictor, arrays['predictor'], window)
        played = rollout(task, make_policy(task, actor, norm), key,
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


def play_vrnn_closed_loop(task: PointMassTask, config: PipelineConfig, policy: dict,
                          held: Deployments, key: jax.Array) -> Deployments:
    """Every seed of a VRNN policy on its own episodes, [S, N, M, H, ...]: the first N_c
    episodes are the behaviour policy's from `held`, and each later episode is played on the
    prior's forecast after every episode before it."""
    n_context, m = config.predictor.context, held.shape[1]
    norms = Normalizer(**policy['state_norm'])

    def episode(actor: dict, norm: Normalizer, learned: dict, played: Deployments,
                hidden: jax.Array, key: jax.Array) -> Deployments:
        features = Normalizer(**learned['feature_norm'])(transition_features(played))
        forecast = vrnn.forecasts(config.vrnn, learned['vrnn'], features, played.mask)[:, -1]
        return rollout(task, make_policy(task, actor, norm), key,
                       hidden[:, None], forecast[:, None])

    step = jax.jit(jax.vmap(episode, in_axes=(0, 0, 0, 0, None, None)))
    learned = {k: policy[k] for k in ('vrnn', 'feature_norm')}
    seeds = norms.mean.shape[0]
    # Every seed's deployments so far, all M episodes long (one compile): episodes not yet
    # played are masked out, and the filter carries its state over them.
    history = Deployments(*(np.repeat(np.asarray(x)[None], seeds, 0) for x in held))
    history = history._replace(mask=history.mask & (np.arange(m) < n_context)[:, None])
    hidden = np.asarray(held.hidden)
    for i in range(n_context, m):
        played = jax.tree.map(np.asarray, step(policy['actor'], norms, learned, history,
                                               jnp.asarray(hidden[:, i]),
                                               jax.random.fold_in(key, i)))
        history = Deployments(*(np.concatenate([h[:, :, :i], p, h[:, :, i + 1:]], 2)
                                for h, p in zip(history, played, strict=True)))
    return history


def vrnn_closed_loop_returns(task: PointMassTask, config: PipelineConfig, policy: dict,
                             held: Deployments, key: jax.Array) -> np.ndarray:
    """VRNN on its own episodes (`play_vrnn_closed_loop`): mean return per seed over episodes
    N_c..M-1, [S]."""
    played = play_vrnn_closed_loop(task, config, policy, held, key)
    return played.reward[:, :, config.predictor.context:].sum(-1).mean((1, 2))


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
        from cospa_core.training import evaluate_legged
        seed = int(jax.random.randint(eval_key, (), 0, 2**31 - 1))
        if result.method in WITHIN_EPISODE:
            open_loop = evaluate_legged.belief_open_loop_returns(
                task, config, result.method, result.policy, held, seed)
            return dataclasses.replace(result, open_loop=open_loop,
                                       closed_loop=open_loop.copy() if loop else None)
        inputs = episode_inputs(task, config, result, held, input_key)
        open_loop = evaluate_legged.open_loop_returns(task, config, result.policy, held,
                                                        inputs, seed)
        closed = (evaluate_legged.closed_loop_returns(task, config, result.policy, held, seed)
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


def evaluation_key(key: jax.Array, method: str) -> jax.Array:
    """The key `fit_and_evaluate` scores `method` with, after fitting with `key`."""
    return jax.random.fold_in(key, 1000 + METHODS.index(method))
