"""Throughput of the learners against the machine's f32 matmul peak, measured in one run.

    .venv/bin/python benchmarks/throughput.py [--seconds 10]

TD3+BC's FLOPs per update are XLA's own count for the compiled update (cost_analysis). CPC's
are counted analytically: its pair scoring runs in a lax.map, whose body XLA counts once, and
the count is of the plain computation of the same loss (every (row, candidate) pair through
the classifier f, concat input included), so that a cheaper way to score the pairs shows as a
higher effective rate. Training counts as 3x the forward pass. GFLOP/s is comparable with the
matmul peak measured in the same process. Writes results/throughput.json and prints a table.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cospa_core.learners import cpc, td3bc
from cospa_core.training.configs import default_config


def flops_of(compiled) -> float:
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list):
        analysis = analysis[0]
    return float(analysis['flops'])


def timed(fn, args, seconds: float) -> float:
    """Calls per second of a jitted fn, after compilation and a warm-up."""
    compiled = jax.jit(fn).lower(*args).compile()
    out = compiled(*args)
    jax.block_until_ready(out)
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        out = compiled(*args)
        jax.block_until_ready(out)
        calls += 1
    return calls / (time.perf_counter() - start)


def flops_per_update(make_update, config, updates: int, args) -> float:
    """XLA's FLOP count of `updates` updates compiled without a loop around them.

    XLA's cost analysis counts a while loop's body once, whatever its trip count, so the count
    comes from a program whose scan has a single iteration of `updates` updates.
    """
    import dataclasses
    single = dataclasses.replace(config, updates_per_call=updates)
    return flops_of(jax.jit(make_update(single)).lower(*args).compile()) / updates


def matmul_peak(seconds: float, n: int = 2048) -> float:
    a = jax.random.normal(jax.random.key(0), (n, n), jnp.float32)
    b = jax.random.normal(jax.random.key(1), (n, n), jnp.float32)
    rate = timed(lambda x, y: x @ y, (a, b), seconds)
    return rate * 2 * n ** 3 / 1e9


def td3bc_rate(seconds: float, obs_dim: int = 6, act_dim: int = 2, size: int = 200_000):
    """The paper's 2D-Goal TD3+BC: 2x256, batch 512, state = 2 obs + 4 latent dims."""
    config = default_config('goal2d', 'paper').td3bc
    key = jax.random.key(0)
    buffer = td3bc.Buffer(jax.random.normal(key, (size, obs_dim)),
                          jax.random.uniform(key, (size, act_dim), minval=-1, maxval=1),
                          jax.random.normal(key, (size,)), jax.random.normal(key, (size, obs_dim)),
                          jnp.zeros(size, bool))
    state = td3bc.init(config, key, obs_dim, act_dim)
    rate = timed(td3bc.make_update(config), (state, buffer), seconds)
    flops = flops_per_update(td3bc.make_update, config, config.policy_freq, (state, buffer))
    return config, rate * config.updates_per_call, flops


def dense_flops(sizes: list[int]) -> int:
    """Forward FLOPs of one input through an MLP of layer widths `sizes` (input first)."""
    return sum(2 * a * b for a, b in zip(sizes[:-1], sizes[1:], strict=False))


def cpc_flops_per_update(config: cpc.CPCConfig, feature_dim: int) -> float:
    """3x the forward FLOPs of the plain CPC loss on one batch (see the module docstring)."""
    b, d, g = config.batch, config.latent_dim, config.gru_size
    candidates = b if config.n_negatives is None else config.n_negatives + 1
    steps = b * (config.context + 1) * config.steps_per_episode
    encoder = steps * dense_flops([feature_dim, config.hidden, config.hidden, d])
    gru = b * config.context * 3 * (dense_flops([d, g]) + dense_flops([g, g]))
    classifier = b * candidates * dense_flops([g + d, config.hidden, config.hidden, 1])
    return 3.0 * (encoder + gru + classifier)


def cpc_rate(seconds: float, batch: int = 1024, n: int = 800, m: int = 20, h: int = 50):
    """The paper's low-dimensional CPC: 2x128 MLPs, GRU 16, d = 4, batch 1024 (reference)."""
    config = default_config('goal2d', 'paper').cpc
    import dataclasses
    config = dataclasses.replace(config, batch=batch)
    features = jax.random.normal(jax.random.key(0), (n, m, h, 7))
    mask = jnp.ones((n, m, h), bool)
    state = cpc.init(config, jax.random.key(1), 7)
    rate = timed(cpc.make_update(config), (state, features, mask), seconds)
    return config, rate * config.updates_per_call, cpc_flops_per_update(config, 7)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--seconds', type=float, default=10.0, help='timing per measurement')
    parser.add_argument('--out', type=Path, default=Path('results/throughput.json'))
    args = parser.parse_args()
    peak = matmul_peak(args.seconds)
    td3bc_config, td3bc_ups, td3bc_flops = td3bc_rate(args.seconds)
    cpc_config, cpc_ups, cpc_flops = cpc_rate(args.seconds)
    peak_after = matmul_peak(args.seconds)       # the machine is noisy: bracket the learners
    peak = max(peak, peak_after)
    result = {
        'matmul_peak_gflops': peak,
        'td3bc': {'updates_per_s': td3bc_ups, 'gflops': td3bc_ups * td3bc_flops / 1e9,
                  'flops_per_update': td3bc_flops, 'batch': td3bc_config.batch_size,
                  'hidden': list(td3bc_config.hidden)},
        'cpc': {'updates_per_s': cpc_ups, 'gflops': cpc_ups * cpc_flops / 1e9,
                'flops_per_update': cpc_flops, 'batch': cpc_config.batch,
                'steps_per_episode': cpc_config.steps_per_episode},
        'devices': [str(d) for d in jax.devices()],
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))
    print(f'matmul peak (2048^2 f32): {peak:8.1f} GFLOP/s')
    for name in ('td3bc', 'cpc'):
        r = result[name]
        print(f'{name:6s} {r["updates_per_s"]:9.1f} updates/s  {r["gflops"]:7.1f} GFLOP/s  '
              f'{100 * r["gflops"] / peak:5.1f}% of peak  '
              f'({r["flops_per_update"] / 1e6:.1f} MFLOP/update)')
    print(f'wrote {args.out}')
    np.testing.assert_array_less(0, [result['td3bc']['gflops'], result['cpc']['gflops']])


if __name__ == '__main__':
    main()
