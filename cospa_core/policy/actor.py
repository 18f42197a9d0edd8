"""The actor's forward pass: the one definition that every user of a trained actor runs.

`networks.Actor` is what TD3+BC trains; once trained, its parameters are a list of (kernel,
bias) layers, and this forward pass over them is what acts: in NumPy on the robot (tens of
microseconds a state, where a jitted call's dispatch costs half a millisecond), and in JAX for
batches of simulations and inside the jitted rollouts of evaluation. The arithmetic is
`networks.Actor`'s, operation for operation.
"""
from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np

Layers = list[tuple[Any, Any]]


def actor_layers(actor: dict[str, Any]) -> Layers:
    """(kernel, bias) of each Dense layer of `networks.Actor`'s parameters, in order."""
    params = actor['params']
    hidden = sorted((k for k in params if k.startswith('Dense_')), key=lambda k: int(k[6:]))
    return [(params[k]['kernel'], params[k]['bias']) for k in (*hidden, 'out')]


def actor_forward(layers: Layers, state: Any, xp: ModuleType = np) -> Any:
    """ReLU hidden layers and a tanh output in [-1, 1]; `xp` is numpy or jax.numpy."""
    x = state
    for kernel, bias in layers[:-1]:
        x = xp.maximum(x @ kernel + bias, 0.0)
    kernel, bias = layers[-1]
    return xp.tanh(x @ kernel + bias)


def actor_command(layers: Layers, mean: Any, std: Any, state: Any, max_action: float,
                  xp: ModuleType = np) -> Any:
    """The command in the task's units for an unstandardised state concat(s, episode input)."""
    return max_action * actor_forward(layers, (state - mean) / std, xp)
