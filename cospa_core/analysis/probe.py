"""Linear probe: how linearly decodable the true hidden parameter is from learned codes.

A multinomial logistic regression on features standardised with the training statistics (rows
are not L2-normalised, unlike the reference code, which would erase a 1-d code's magnitude),
fitted full-batch with L-BFGS. The caller takes train and test rows from disjoint deployments.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax


def class_ids(values: np.ndarray, support: np.ndarray) -> np.ndarray:
    """The index of the nearest support value for every float z: int array of values' shape."""
    values, support = np.asarray(values), np.asarray(support)
    return np.abs(values[..., None] - support).argmin(-1)


@functools.partial(jax.jit, static_argnames=('n_classes', 'iterations'))
def _fit(x: jax.Array, y: jax.Array, n_classes: int, l2: float,
         iterations: int) -> tuple[jax.Array, jax.Array]:
    def objective(params: tuple[jax.Array, jax.Array]) -> jax.Array:
        w, b = params
        logits = x @ w + b
        return (optax.softmax_cross_entropy_with_integer_labels(logits, y).mean()
                + 0.5 * l2 * jnp.sum(w ** 2))

    optimizer = optax.lbfgs()
    value_and_grad = optax.value_and_grad_from_state(objective)

    def step(carry, _):
        params, state = carry
        value, grad = value_and_grad(params, state=state)
        updates, state = optimizer.update(grad, state, params, value=value, grad=grad,
                                          value_fn=objective)
        return (optax.apply_updates(params, updates), state), None

    params = (jnp.zeros((x.shape[1], n_classes)), jnp.zeros(n_classes))
    (params, _), _ = jax.lax.scan(step, (params, optimizer.init(params)), length=iterations)
    return params


def linear_probe_accuracy(train_x: np.ndarray, train_y: np.ndarray, test_x: np.ndarray,
                          test_y: np.ndarray, l2: float = 1e-4, iterations: int = 500) -> float:
    """Test accuracy of a linear softmax classifier of the integer labels y from features x."""
    train_x = np.asarray(train_x, np.float32).reshape(len(train_y), -1)
    test_x = np.asarray(test_x, np.float32).reshape(len(test_y), -1)
    mean, std = train_x.mean(0), train_x.std(0)
    std = np.where(std > 0, std, 1.0)
    n_classes = int(max(np.max(train_y), np.max(test_y))) + 1
    w, b = _fit(jnp.asarray((train_x - mean) / std), jnp.asarray(train_y, jnp.int32),
                n_classes, l2, iterations)
    predicted = np.asarray(jnp.argmax(((test_x - mean) / std) @ w + b, -1))
    return float(np.mean(predicted == np.asarray(test_y)))
