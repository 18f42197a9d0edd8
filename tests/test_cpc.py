"""CPC: the loss on known answers, cheap == naive scoring, masks, and a toy it must solve."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cospa_core.analysis.probe import linear_probe_accuracy
from cospa_core.learners import cpc
from cospa_core.learners.seed_training import train_seeds
from cospa_core.policy.codes import encode_episodes

TINY = cpc.CPCConfig(hidden=32, gru_size=8, batch=16, steps_per_episode=4, train_steps=20,
                     updates_per_call=10)


def toy_deployments(key, n=256, m=8, h=16):
    """Deployment n alternates two hidden 2-d codes (a cluster centre + a jitter) over episodes;
    each step shows the code with noise next to 3 noise dimensions. Labels: the cluster."""
    k_cls, k_jit, k_noise, k_distract = jax.random.split(key, 4)
    centres = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]])
    cluster = jax.random.randint(k_cls, (n, 2), 0, 4)
    codes = centres[cluster] + jax.random.uniform(k_jit, (n, 2, 2), minval=-0.5, maxval=0.5)
    phase = jnp.arange(m) % 2
    visible = codes[:, phase][:, :, None] + 0.02 * jax.random.normal(k_noise, (n, m, h, 2))
    features = jnp.concatenate([visible, jax.random.normal(k_distract, (n, m, h, 3))], -1)
    features = (features - features.mean((0, 1, 2))) / features.std((0, 1, 2))
    return features, jnp.ones((n, m, h), bool), np.asarray(cluster[:, phase])


def test_infonce_with_constant_logits_is_log_k():
    b, k = 6, 10
    logits, labels = jnp.zeros((b, k)), jnp.arange(b) % k
    loss, metrics = cpc.contrastive_loss(logits, jnp.ones((b, k), bool), labels, jnp.ones(b, bool))
    assert loss == pytest.approx(math.log(k), rel=1e-6)
    # Masked candidates drop out of the softmax (the positive always counts) ...
    valid = jnp.arange(k)[None] < 4
    loss, _ = cpc.contrastive_loss(logits, valid, jnp.zeros(b, int), jnp.ones(b, bool))
    assert loss == pytest.approx(math.log(4), rel=1e-6)
    # ... and masked rows drop out of the mean, whatever their logits.
    logits = logits.at[0].set(jnp.arange(k) * 100.0)
    row_valid = jnp.arange(b) > 0
    loss, metrics = cpc.contrastive_loss(logits, jnp.ones((b, k), bool), labels, row_valid)
    assert loss == pytest.approx(math.log(k), rel=1e-6) and np.isfinite(metrics['accuracy'])


def test_sigmoid_loss_with_zero_logits_is_log_2():
    loss, _ = cpc.contrastive_loss(jnp.zeros((4, 5)), jnp.ones((4, 5), bool), jnp.zeros(4, int),
                                   jnp.ones(4, bool), kind='sigmoid')
    assert loss == pytest.approx(math.log(2), rel=1e-6)


@pytest.mark.parametrize('n_negatives', [None, 5])
def test_cheap_pair_scoring_equals_concat_scoring(n_negatives):
    config = cpc.CPCConfig(hidden=32, batch=24, n_negatives=n_negatives)
    params = cpc.init(config, jax.random.key(0), 5).params['classifier']
    kc, kx = jax.random.split(jax.random.key(1))
    c = jax.random.normal(kc, (config.batch, config.gru_size))
    x = jax.random.normal(kx, (config.batch, config.latent_dim))
    candidates = (jnp.broadcast_to(jnp.arange(24), (24, 24)) if n_negatives is None else
                  jax.random.randint(kx, (24, n_negatives + 1), 0, 24))
    cheap = cpc.score_pairs(params, c, x, None if n_negatives is None else candidates)
    pairs = jnp.concatenate([jnp.broadcast_to(c[:, None], candidates.shape + c.shape[-1:]),
                             x[candidates]], -1)
    naive = cpc.MLP(config.hidden, 1).apply({'params': params}, pairs)[..., 0]
    np.testing.assert_allclose(cheap, naive, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize('archive', [None, (0, 0, 1, 1, 1)])
def test_masks_exclude_invalid_steps_episodes_and_same_deployment_negatives(archive):
    """Negatives come from other deployments of the row's own archive (one by default)."""
    n, m, h = 5, 6, 8  # few deployments: rows often share one, which must not be a negative
    k_f, k_mask, k_batch = jax.random.split(jax.random.key(0), 3)
    mask = jax.random.bernoulli(k_mask, 0.5, (n, m, h)).at[:2, 4].set(False)  # empty episodes
    features = jnp.where(mask[..., None], jax.random.normal(k_f, (n, m, h, 3)), jnp.nan)
    config = TINY
    batch = jax.jit(cpc.sample_batch, static_argnums=0)(
        config, k_batch, features, mask, None if archive is None else jnp.array(archive))
    assert np.isfinite(batch.features).all()  # only valid steps were drawn; empty episodes zeroed
    assert not batch.valid.all() and batch.valid.any()
    params = cpc.init(config, jax.random.key(1), 3).params
    loss, _ = jax.jit(cpc.loss_fn, static_argnums=1)(params, config, batch)

    encoder, context = cpc.MLP(config.hidden, config.latent_dim), cpc.Context(config.gru_size)
    codes = encoder.apply({'params': params['encoder']}, batch.features).mean(-2)
    c = context.apply({'params': params['context']}, codes[:, :-1])
    b = config.batch
    pairs = jnp.concatenate([jnp.repeat(c[:, None], b, 1), jnp.tile(codes[None, :, -1], (b, 1, 1))],
                            -1)
    logits = np.asarray(cpc.MLP(config.hidden, 1).apply({'params': params['classifier']}, pairs))
    valid, deployment = np.asarray(batch.valid), np.asarray(batch.deployment)
    of = np.zeros(n, int) if archive is None else np.array(archive)
    losses = []
    for row in range(b):
        if valid[row].all():
            kept = [j for j in range(b) if j == row or (
                valid[j, -1] and deployment[j] != deployment[row]
                and of[deployment[j]] == of[deployment[row]])]
            row_logits = logits[row, kept, 0]
            losses.append(np.log(np.exp(row_logits).sum()) - logits[row, row, 0])
    assert losses and float(loss) == pytest.approx(float(np.mean(losses)), rel=1e-5)


def test_encode_episodes_ignores_invalid_steps_and_chunking():
    n, m, h = 9, 4, 6
    features = jax.random.normal(jax.random.key(0), (n, m, h, 3))
    mask = jnp.arange(h) < jnp.arange(1, n * m + 1).reshape(n, m, 1) % (h + 1)  # some empty
    params = cpc.init(TINY, jax.random.key(1), 3).params
    codes = encode_episodes(TINY, params, jnp.where(mask[..., None], features, jnp.nan), mask)
    np.testing.assert_allclose(codes, encode_episodes(TINY, params, features, mask, chunk=4),
                               rtol=1e-5, atol=1e-6)
    encoder = cpc.MLP(TINY.hidden, TINY.latent_dim)
    per_step = encoder.apply({'params': params['encoder']}, features)
    for i, j in [(0, 0), (2, 3), (8, 1)]:
        k = int(mask[i, j].sum())
        expected = per_step[i, j, :k].mean(0) if k else jnp.zeros(TINY.latent_dim)
        np.testing.assert_allclose(codes[i, j], expected, rtol=1e-5, atol=1e-6)


def test_update_vmaps_over_seeds_with_sigmoid_and_few_negatives():
    config = cpc.CPCConfig(hidden=16, gru_size=4, batch=8, steps_per_episode=2, train_steps=4,
                           updates_per_call=4, loss='sigmoid', n_negatives=3)
    features, mask, _ = toy_deployments(jax.random.key(0), n=16, m=5, h=4)
    states = jax.vmap(lambda k: cpc.init(config, k, features.shape[-1]))(
        jax.random.split(jax.random.key(1), 2))
    states, metrics = jax.jit(jax.vmap(cpc.make_update(config), in_axes=(0, None, None)))(
        states, features, mask)
    assert metrics['loss'].shape == (2, 4) and np.isfinite(metrics['loss']).all()


@pytest.fixture(scope='module')
def trained_toy():
    features, mask, labels = toy_deployments(jax.random.key(0))
    config = cpc.CPCConfig(hidden=64, batch=32, steps_per_episode=8, lr=3e-3, train_steps=1500,
                           updates_per_call=100)
    state, metrics = train_one_seed(config, jax.random.key(1), features, mask)
    return config, state, metrics, features, mask, labels


def train_one_seed(config, key, features, mask):
    """One seed through the loop that trains COSPA's five (seed_training.train_seeds)."""
    state = jax.vmap(lambda k: cpc.init(config, k, features.shape[-1]))(jax.random.split(key, 1))
    state, history = train_seeds(cpc.make_update(config), state, (features, mask), (None, None),
                                 config.train_steps // config.updates_per_call, 'cpc', False)
    metrics = {name: np.concatenate([m[name][0] for m in history]) for name in history[0]}
    return jax.tree.map(lambda x: x[0], state), metrics


def test_cpc_identifies_the_deployment_on_a_toy_problem(trained_toy):
    _, _, metrics, *_ = trained_toy
    assert metrics['loss'].shape == (1500,)
    assert metrics['loss'][-200:].mean() < 0.2 * math.log(32)
    assert metrics['accuracy'][-200:].mean() > 0.8  # chance: 1/32


def test_linear_probe_reads_the_toy_code_from_episode_codes(trained_toy):
    config, state, _, features, mask, labels = trained_toy
    codes = np.asarray(encode_episodes(config, state.params, features, mask))
    d = config.latent_dim
    accuracy = linear_probe_accuracy(codes[:192].reshape(-1, d), labels[:192].ravel(),
                                     codes[192:].reshape(-1, d), labels[192:].ravel())
    assert accuracy > 0.95


def linear_dynamics(key, n=64, m=6, h=16):
    """s' = s + z a with z of each episode one of five strengths, r = 0: standardised
    concat(s, a, r, s') [n, m, h, 4], all steps valid, and z [n, m]."""
    k_z, k_s, k_a = jax.random.split(key, 3)
    z = jnp.array([0.2, 0.4, 0.6, 0.8, 1.0])[jax.random.randint(k_z, (n, m), 0, 5)]
    s, a = jax.random.normal(k_s, (n, m, h)), jax.random.normal(k_a, (n, m, h))
    raw = jnp.stack([s, a, jnp.zeros_like(s), s + z[..., None] * a], -1)
    features = (raw - raw.mean((0, 1, 2))) / (raw.std((0, 1, 2)) + 1e-6)
    return features, jnp.ones((n, m, h), bool), z


def test_dynamics_loss_predicts_the_unseen_half_from_the_seen_half():
    """The forward model's error by hand: each valid episode's code from its first half of
    steps, (r, s' - s) of its second half predicted; invalid episodes do not count."""
    config = cpc.CPCConfig(hidden=16, gru_size=4, batch=6, steps_per_episode=4,
                           dynamics_weight=2.0, train_steps=10, updates_per_call=10)
    features, _, _ = linear_dynamics(jax.random.key(0), n=6, m=4, h=4)
    batch = cpc.Batch(features, jnp.ones((6, 4), bool).at[0, 1].set(False), jnp.arange(6),
                      jnp.zeros(6, int), jnp.broadcast_to(jnp.arange(6), (6, 6)), jnp.arange(6))
    params = cpc.init(config, jax.random.key(1), 4, obs_dim=1).params
    encoder, forward = cpc.MLP(16, config.latent_dim), cpc.MLP(16, 2)
    errors = []
    for b, e in zip(*np.nonzero(np.asarray(batch.valid)), strict=True):
        x = np.asarray(features[b, e])
        code = encoder.apply({'params': params['encoder']}, x[:2]).mean(0)
        inputs = np.concatenate([x[2:, :2], np.tile(code, (2, 1))], 1)
        target = np.stack([x[2:, 2], x[2:, 3] - x[2:, 0]], 1)
        forecast = forward.apply({'params': params['dynamics']}, inputs)
        errors.append(((forecast - target) ** 2).mean())
    expected = np.mean(errors)
    assert float(cpc.dynamics_loss(params, config, batch)) == pytest.approx(expected, rel=1e-5)
    total, metrics = cpc.loss_fn(params, config, batch)
    assert float(total) == pytest.approx(float(metrics['loss'] + 2.0 * metrics['dynamics']),
                                         rel=1e-5)


def test_dynamics_term_makes_the_code_carry_what_the_forward_model_needs():
    """On s' = s + z a the forward model beats the best code-free predictor, a least-squares
    fit of s' - s on (1, s, a), only through the code; trained with InfoNCE beside it."""
    features, mask, z = linear_dynamics(jax.random.key(0))
    config = cpc.CPCConfig(hidden=64, batch=32, steps_per_episode=8, lr=3e-3, train_steps=600,
                           updates_per_call=100, dynamics_weight=1.0)
    state = jax.vmap(lambda k: cpc.init(config, k, 4, obs_dim=1))(jax.random.split(
        jax.random.key(1), 1))
    _, history = train_seeds(cpc.make_update(config), state, (features, mask), (None, None),
                             config.train_steps // config.updates_per_call, 'cpc', False)
    x = np.asarray(features).reshape(-1, 4)
    design = np.stack([np.ones(len(x)), x[:, 0], x[:, 1]], 1)
    target = x[:, 3] - x[:, 0]
    residual = target - design @ np.linalg.lstsq(design, target, rcond=None)[0]
    code_free = (residual ** 2).mean() / 2  # the reward's error is 0 for both
    assert np.asarray(history[-1]['dynamics']).mean() < 0.5 * code_free  # 0.18 x measured


def test_dynamics_weight_needs_the_observation_size_and_is_not_negative():
    with pytest.raises(ValueError, match='obs_dim'):
        cpc.init(cpc.CPCConfig(dynamics_weight=1.0), jax.random.key(0), 7)
    with pytest.raises(ValueError, match='dynamics_weight'):
        cpc.CPCConfig(dynamics_weight=-1.0)
    with pytest.raises(ValueError, match='at least 2'):
        cpc.CPCConfig(dynamics_weight=1.0, steps_per_episode=1)
