"""How z enters the policy: the Oracle's TD3+BC trained on the same z in other forms.

    .venv/bin/python benchmarks/z_input.py [--task barkour_wear] [--seeds 3]
        [--inputs scalar,repeated,one_hot] [--work runs/paper_table_mujoco]
        [--levels V,V,...] [--keys oracle] [--jitter 0.12]

COSPA's code is a function of z on Barkour-Wear (code_gap.py: the means per z explain 99.7% of
its variance), yet its policy ends below the Oracle's, and so does a policy trained on the mean
code of each z (`policy_code: z_mean`). So the form in which the same information enters the
networks matters. On the legged table's archive (`paper_table_mujoco.py`'s --work), each seed
trains the Oracle as the table does (the same keys: its `scalar` returns equal the table's
Oracle seeds) with z given as:
- `scalar`: z standardised over the schedule's support, the Oracle's input (one number);
- `repeated`: that number in four inputs, two of them negated, as many as COSPA's code, with
  no more information than one;
- `one_hot`: which of the schedule's values z is, without its order or spacing;
- `rank`: z's rank among the schedule's values, standardised: its order without its spacing;
- `log`: log z, standardised over the schedule's support: its order, spaced by ratios;
- `pooled`: z with the schedule's two nearest values merged at their mean, standardised: z's
  spacing, where the Oracle cannot tell those two levels apart;
- `pooled_rank`: the rank among those merged levels, standardised: their order, evenly spaced;
- `levels`: z mapped to the values of --levels (one per schedule value, in z's order),
  standardised: for instance the mean codes of a code of one number, with the Oracle's keys;
- `jittered`: `scalar` plus, in training only, a number drawn once per episode from
  N(0, --jitter^2), as COSPA's code of an episode lies off its z's mean (on Ant-Wear z explains
  98.5% of the code's variance, code_gap.py: a spread of about 0.12 of the input's); played
  with z exact, as COSPA's forecast is near its z's mean.
Each is scored open loop on the held-out deployments with the same episodes and noise.

Writes results/z_input.json: {"tasks": {task: {input: {"mean", "ci95", ...}, "per_seed",
"scale"}}, "command"}.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from paper_table_mujoco import diagnostic_arguments, table_archive
from robustness import record_task

INPUTS = ('scalar', 'repeated', 'one_hot', 'rank', 'log', 'pooled', 'pooled_rank', 'levels',
          'jittered')
JITTER_SEED = 1   # the jitter's draws, apart from the seed's training keys


def pooled_levels(support: np.ndarray) -> np.ndarray:
    """The schedule's values, with its two nearest given their mean."""
    order = np.argsort(support)
    nearest = order[np.diff(support[order]).argmin():][:2]
    levels = np.asarray(support, np.float64).copy()
    levels[nearest] = levels[nearest].mean()
    return levels


def standardised_rank(levels: np.ndarray) -> np.ndarray:
    """Each level's rank among the distinct levels, standardised."""
    distinct = np.unique(levels)
    return (np.searchsorted(distinct, levels) - (len(distinct) - 1) / 2) / np.arange(
        len(distinct)).std()


def standardised(values: np.ndarray) -> np.ndarray:
    """`values` with mean 0 and standard deviation 1."""
    return (values - values.mean()) / values.std()


def z_input(task, hidden: np.ndarray, form: str, levels: np.ndarray | None = None
            ) -> np.ndarray:
    """z [...] in `form`, [..., k]; `levels`: the values of form `levels`, in z's order."""
    from cospa_core.policy.codes import hidden_feature
    scalar = hidden_feature(task, hidden)
    if form in ('scalar', 'jittered'):   # jittered: the jitter is added in training only
        return scalar
    if form == 'repeated':
        return scalar * np.array([1, -1, 1, -1], np.float32)
    support = np.asarray(task.schedule.support())
    if form == 'log':
        if (support <= 0).any():
            raise ValueError(f'{task.name}: log needs a positive z; the schedule has '
                             f'{support.tolist()}')
        logs = np.log(support)
        return ((np.log(np.asarray(hidden)) - logs.mean()) / logs.std())[..., None].astype(
            np.float32)
    one_hot = np.abs(np.asarray(hidden)[..., None] - support) < 1e-6
    if (one_hot.sum(-1) != 1).any():
        raise ValueError(f'{task.name}: a recorded z is not one of the schedule\'s values '
                         f'{support.tolist()}; {form} needs each to be one')
    if form == 'one_hot':
        return one_hot.astype(np.float32)
    level = one_hot.argmax(-1)
    if form == 'rank':
        return standardised_rank(support)[level][..., None].astype(np.float32)
    if form == 'levels':
        if levels is None or len(levels) != len(support):
            raise ValueError(f'levels needs --levels: {len(support)} values, one for each of '
                             f'{sorted(support.tolist())}')
        mapped = np.empty(len(support))
        mapped[np.argsort(support)] = levels
        return standardised(mapped)[level][..., None].astype(np.float32)
    pooled = pooled_levels(support)
    if form == 'pooled':
        return standardised(pooled)[level][..., None].astype(np.float32)
    return standardised_rank(pooled)[level][..., None].astype(np.float32)


def jittered(inputs: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    """`inputs` [..., k] of each episode, each shifted by one draw of N(0, sigma^2)."""
    rng = np.random.default_rng([JITTER_SEED, seed])
    return (inputs + sigma * rng.standard_normal(inputs.shape)).astype(np.float32)


def seed_returns(task, data, config, seed: int, forms: list[str], progress: bool,
                 levels: np.ndarray | None = None, keys: str = 'oracle',
                 jitter: float = 0.0) -> dict:
    """One seed: the Oracle's TD3+BC on each form of z, scored open loop, with the table's
    keys of method `keys` for its policy learner and its play."""
    import jax

    from cospa_core.config import with_task_action_units
    from cospa_core.deployments import split
    from cospa_core.training.evaluate import evaluation_key
    from cospa_core.training.evaluate_legged import open_loop_returns
    from cospa_core.training.offline_rl import build_buffers, train_policies
    from cospa_core.training.pipeline import method_keys
    key = jax.random.key(seed)
    config = with_task_action_units(task, config)
    train, held = split(data, config.train_fraction)
    _, rl_key, _ = method_keys(key, keys)
    _, eval_key, _ = jax.random.split(evaluation_key(key, keys), 3)
    play_seed = int(jax.random.randint(eval_key, (), 0, 2**31 - 1))
    held_hidden = np.asarray(held.hidden)[:, config.predictor.context:]
    returns = {}
    for form in forms:
        augmentation = z_input(task, np.asarray(train.hidden), form, levels)
        if form == 'jittered':
            augmentation = jittered(augmentation, jitter, seed)
        augmentation = augmentation[None]
        buffer, norms, shared = build_buffers(task, train, augmentation)
        state, *_ = train_policies(config, buffer, shared, None, rl_key, f'oracle {form}',
                                   progress)
        policy = jax.tree.map(np.asarray, {'actor': state.actor, 'state_norm': norms._asdict()})
        inputs = z_input(task, held_hidden, form, levels)[None]
        returns[form] = float(open_loop_returns(task, config, policy, held, inputs,
                                                play_seed)[0])
    return returns


def level_values(text: str) -> np.ndarray:
    """--levels: comma-separated numbers."""
    try:
        return np.array([float(v) for v in text.split(',')])
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r}: give numbers separated by commas, one '
                                         "for each schedule value in z's order") from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    diagnostic_arguments(parser, 'z_input.json')
    parser.add_argument('--inputs', default=','.join(f for f in INPUTS if f != 'levels'),
                        help=f'forms of z to train on, comma-separated, of {",".join(INPUTS)} '
                        '(default: all but levels, which needs --levels)')
    parser.add_argument('--levels', type=level_values, metavar='V,V,...',
                        help="form levels: the input for each schedule value, in z's order "
                        "(say, a code's mean at each z)")
    parser.add_argument('--jitter', type=float, default=0.12, metavar='SIGMA',
                        help='form jittered: the std of the per-episode shift of the '
                        'standardised z in training (default 0.12, the spread of COSPA\'s '
                        'code about its z\'s mean on Ant-Wear)')
    parser.add_argument('--keys', choices=('oracle', 'cospa', 'blind'), default='oracle',
                        help="whose keys of the table train and play the policy (default: the "
                        "Oracle's, so that form scalar is the table's Oracle)")
    args = parser.parse_args()
    forms = args.inputs.split(',')
    if unknown := [f for f in forms if f not in INPUTS]:
        parser.error(f'--inputs: unknown {",".join(unknown)}; choose from {",".join(INPUTS)}')
    if ('levels' in forms) != (args.levels is not None):
        parser.error('--levels gives the values of form levels: name both, or neither')
    if args.levels is not None:
        from cospa_core.tasks.registry import get_task
        support = sorted(round(float(z), 6) for z in get_task(args.task).schedule.support())
        if len(args.levels) != len(support):
            parser.error(f'--levels: {len(args.levels)} values, where {args.task} has '
                         f'{len(support)}, one for each of {support}')

    from cospa_core.analysis.stats import summarize
    task, data, config = table_archive(parser, args)
    start = time.perf_counter()
    per_seed = []
    for seed in range(args.seeds):
        per_seed.append(seed_returns(task, data, config, seed, forms, not args.quiet,
                                     args.levels, args.keys, args.jitter))
        print(f'{args.task} seed {seed}: ' + ', '.join(
            f'{k} {v:.3f}' for k, v in per_seed[-1].items()), flush=True)
        # written after every seed, so that a stopped run keeps the seeds it finished
        row = {form: summarize(np.array([s[form] for s in per_seed])) for form in forms}
        row.update(per_seed=per_seed, seconds=time.perf_counter() - start,
                   scale={'deployments': int(data.shape[0]), 'seeds': len(per_seed),
                          'td3bc_steps': config.td3bc.train_steps,
                          'td3bc_alpha': config.td3bc.alpha, 'settings': args.set,
                          'levels': None if args.levels is None else args.levels.tolist(),
                          'keys': args.keys,
                          'jitter': args.jitter if 'jittered' in forms else None})
        record_task(args.out, args.task, row, 'benchmarks/z_input.py', sys.argv[1:])
    print(f'{args.task}: the Oracle with z as ' + ', '.join(
        f"{form} {row[form]['mean']:.2f} ± {row[form]['ci95']:.2f}" for form in forms))
    print(f'wrote {args.out}')


if __name__ == '__main__':
    main()
