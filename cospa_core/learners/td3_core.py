"""The TD3 update (Fujimoto et al. 2018) that the behaviour TD3 and offline TD3+BC share.

One iteration = policy_freq critic steps towards the clipped double-Q target with target policy
smoothing, then one actor step and one Polyak update of both targets. The loops over critic
steps are unrolled statically: under jax.vmap a lax.cond would become a select and run both
branches. What differs between the two learners is passed in: the actor's loss (TD3: -Q;
TD3+BC: -lambda Q + BC), how a batch is sampled (a growing replay buffer or a fixed offline
one) and where the keys come from, so each keeps its own state and scan around `iteration`;
ReBRAC also passes a penalty on the critic's target.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple, Protocol

import jax
import jax.numpy as jnp
import optax

from cospa_core.networks import Actor, DoubleCritic


class Hyperparameters(Protocol):
    """The fields of TD3Config and TD3BCConfig that the shared update reads."""

    @property
    def gamma(self) -> float: ...
    @property
    def tau(self) -> float: ...
    @property
    def policy_freq(self) -> int: ...
    @property
    def policy_noise(self) -> float: ...   # target smoothing std, normalised action units
    @property
    def noise_clip(self) -> float: ...


class Transitions(Protocol):
    """A batch of (s, a, r, s', terminal): td3.Transition or td3bc.Buffer rows."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminal: jax.Array


class Learner(NamedTuple):
    """Networks, their Polyak targets and Adam states."""

    actor: dict
    critic: dict
    actor_target: dict
    critic_target: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState


# actor_loss(actor params, critic params, batch) -> the scalar the actor step minimises
ActorLoss = Callable[[dict, dict, Transitions], jax.Array]
# target_penalty(target actor's next action, batch) -> [B], taken off min Q'(s', a') (ReBRAC)
TargetPenalty = Callable[[jax.Array, Transitions], jax.Array]
# iteration(learner, sample, keys [2 policy_freq + 1]) -> (learner, (critic loss, actor loss, q))
Iteration = Callable[[Learner, Callable[[jax.Array], Transitions], Sequence[jax.Array]],
                     tuple[Learner, tuple[jax.Array, jax.Array, jax.Array]]]


def perturb(key: jax.Array, action: jax.Array, std: float, clip: float) -> jax.Array:
    """action + clip(N(0, std^2), -clip, clip), clipped to the box [-1, 1]."""
    noise = jnp.clip(std * jax.random.normal(key, action.shape), -clip, clip)
    return jnp.clip(action + noise, -1.0, 1.0)


def init_learner(actor: Actor, critic: DoubleCritic, actor_tx: optax.GradientTransformation,
                 critic_tx: optax.GradientTransformation, actor_key: jax.Array,
                 critic_key: jax.Array, obs_dim: int, act_dim: int) -> Learner:
    """Fresh networks, targets as copies (not aliases, so a state can be donated), Adam states."""
    obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, act_dim))
    actor_params = actor.init(actor_key, obs)
    critic_params = critic.init(critic_key, obs, action)
    actor_target, critic_target = jax.tree.map(jnp.copy, (actor_params, critic_params))
    return Learner(actor_params, critic_params, actor_target, critic_target,
                   actor_tx.init(actor_params), critic_tx.init(critic_params))


def make_iteration(config: Hyperparameters, actor: Actor, critic: DoubleCritic,
                   actor_tx: optax.GradientTransformation,
                   critic_tx: optax.GradientTransformation, actor_loss: ActorLoss,
                   target_penalty: TargetPenalty | None = None) -> Iteration:
    """iteration(learner, sample, keys): keys[2i] samples critic step i's batch and keys[2i+1]
    its smoothing noise; keys[-1] samples the actor's batch. Metrics: the mean critic loss and
    mean Q1 over the critic steps, and the actor loss."""

    def critic_step(learner: Learner, batch: Transitions,
                    key: jax.Array) -> tuple[Learner, jax.Array, jax.Array]:
        next_action = perturb(key, actor.apply(learner.actor_target, batch.next_obs),
                              config.policy_noise, config.noise_clip)
        next_q = jnp.minimum(*critic.apply(learner.critic_target, batch.next_obs, next_action))
        if target_penalty is not None:
            next_q = next_q - target_penalty(next_action, batch)
        target = batch.reward + config.gamma * jnp.where(batch.terminal, 0.0, next_q)

        def loss_fn(params: dict) -> tuple[jax.Array, jax.Array]:
            q1, q2 = critic.apply(params, batch.obs, batch.action)
            return ((q1 - target) ** 2).mean() + ((q2 - target) ** 2).mean(), q1.mean()

        (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(learner.critic)
        updates, critic_opt = critic_tx.update(grads, learner.critic_opt)
        return learner._replace(critic=optax.apply_updates(learner.critic, updates),
                                critic_opt=critic_opt), loss, q

    def actor_step(learner: Learner, batch: Transitions) -> tuple[Learner, jax.Array]:
        loss, grads = jax.value_and_grad(actor_loss)(learner.actor, learner.critic, batch)
        updates, actor_opt = actor_tx.update(grads, learner.actor_opt)
        actor_params = optax.apply_updates(learner.actor, updates)
        return learner._replace(
            actor=actor_params, actor_opt=actor_opt,
            actor_target=optax.incremental_update(actor_params, learner.actor_target, config.tau),
            critic_target=optax.incremental_update(learner.critic, learner.critic_target,
                                                   config.tau),
        ), loss

    def iteration(learner: Learner, sample: Callable[[jax.Array], Transitions],
                  keys: Sequence[jax.Array]):
        losses, qs = [], []
        for i in range(config.policy_freq):
            learner, loss, q = critic_step(learner, sample(keys[2 * i]), keys[2 * i + 1])
            losses.append(loss)
            qs.append(q)
        learner, loss = actor_step(learner, sample(keys[-1]))
        return learner, (jnp.stack(losses).mean(), loss, jnp.stack(qs).mean())

    return iteration
