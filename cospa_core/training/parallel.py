"""The methods trained in two processes, one per core: `cospa train` and the paper's tables.

`worker_groups` splits the methods into two groups of about equal training cost, COSPA's
first; `fit_in_processes` trains each group in a process of its own (started with spawn, so
that no JAX state is forked) and ends each worker once the process that started it is gone.
Every method's random keys derive from its name (pipeline.fit), so the results are those of
one process, whichever group a method trains in and whether it trains alone or with others.

Imports nothing of ROS, and no JAX until a method trains: a worker sets its CPU and XLA's
threads before JAX loads there.
"""
from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cospa_core.config import PipelineConfig
    from cospa_core.deployments import Deployments
    from cospa_core.tasks.interface import Task
    from cospa_core.training.offline_rl import MethodResult

    # Called in the worker as each method is done: (method, its result, seconds it took).
    MethodDone = Callable[[str, MethodResult, float], None]

# A method's training cost relative to TD3+BC alone: COSPA adds CPC and the predictor, each
# baseline its representation learner.
TRAINING_COST = {'cospa': 3, 'vrnn': 2, 'borel': 2, 'contrabar': 2}

# XLA on one thread, for a worker that has one core to itself (pinned).
ONE_THREAD_XLA = '--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1'


def worker_groups(methods: tuple[str, ...]) -> list[tuple[str, ...]]:
    """The methods in two groups of about equal TRAINING_COST, COSPA's group first."""
    groups: tuple[list[str], list[str]] = ([], [])
    costs = [0, 0]
    for method in sorted(methods, key=lambda m: (m != 'cospa', -TRAINING_COST.get(m, 1))):
        lighter = int(costs[1] < costs[0])
        groups[lighter].append(method)
        costs[lighter] += TRAINING_COST.get(method, 1)
    return [tuple(g) for g in groups if g]


def fit_group(task: Task, deployments: Deployments | Sequence[Deployments],
              config: PipelineConfig, methods: tuple[str, ...], seed: int, progress: bool,
              done: MethodDone | None = None) -> dict[str, MethodResult]:
    """One worker's share of the methods (a separate process: picklable in and out), fitted
    and evaluated as pipeline.fit_and_evaluate does. With `done`, the methods train one at a
    time and `done` is called as each finishes (a caller that keeps each result at once loses
    only the method in progress when it stops)."""
    import jax

    from cospa_core.training.pipeline import fit_and_evaluate
    if done is None:
        return fit_and_evaluate(task, deployments, config, methods, jax.random.key(seed),
                                progress=progress)[0]
    results = {}
    for method in methods:
        start = time.perf_counter()
        results.update(fit_and_evaluate(task, deployments, config, (method,),
                                        jax.random.key(seed), progress=progress)[0])
        done(method, results[method], time.perf_counter() - start)
    return results


def start_worker(parent: int, cpu: int | None = None) -> None:
    """A worker's initializer: end the worker once the process that started it is gone (a
    kill -9 or a timeout would otherwise leave it training for nobody); with `cpu`, keep it on
    that CPU with XLA on one thread (set before JAX loads in the worker)."""
    import threading
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
        os.environ['XLA_FLAGS'] = ONE_THREAD_XLA

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)
    threading.Thread(target=watch, daemon=True).start()


def fit_in_processes(task: Task, deployments: Deployments | Sequence[Deployments],
                     config: PipelineConfig, groups: Sequence[tuple[str, ...]], seed: int,
                     progress: bool = False, pin: bool = False,
                     done: MethodDone | None = None) -> dict[str, MethodResult]:
    """Each group of methods in a worker process of its own, all at once (`fit_group`; an
    empty group starts none); the results of every method once all are done.

    Progress bars come from the first group's process only. `pin` keeps group i's worker on
    CPU i (modulo the CPUs) with XLA on one thread. A worker's error is raised here once every
    other worker has finished, so that what they were training is not lost.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from contextlib import ExitStack
    context = multiprocessing.get_context('spawn')
    with ExitStack() as pools:
        futures = []
        for i, group in enumerate(groups):
            if not group:
                continue
            cpu = i % (os.cpu_count() or 1) if pin else None
            pool = pools.enter_context(ProcessPoolExecutor(
                1, mp_context=context, initializer=start_worker, initargs=(os.getpid(), cpu)))
            futures.append(pool.submit(fit_group, task, deployments, config, group, seed,
                                       progress and i == 0, done))
        return {name: r for future in futures for name, r in future.result().items()}


def fit_in_parallel(task: Task, deployments: Deployments | Sequence[Deployments],
                    config: PipelineConfig, methods: tuple[str, ...], seed: int,
                    progress: bool, workers: int) -> dict[str, MethodResult]:
    """The methods in two processes, one per core on a 2-core machine (`worker_groups`), or
    in this one where `workers` is 1 or one group holds them all; keyed in `methods`' order.
    """
    groups = worker_groups(methods)
    if workers < 2 or len(groups) < 2:
        return fit_group(task, deployments, config, methods, seed, progress)
    print(f'training {", ".join(groups[1])} in a second process beside {", ".join(groups[0])}',
          file=sys.stderr)
    done = fit_in_processes(task, deployments, config, groups, seed, progress)
    return {m: done[m] for m in methods}
