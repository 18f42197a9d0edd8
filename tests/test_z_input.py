"""benchmarks/z_input.py's forms of z: the same information, with or without order and spacing."""
from __future__ import annotations

import sys

import numpy as np
import pytest
from helpers import REPO

sys.path.insert(0, str(REPO / 'benchmarks'))
from z_input import jittered, z_input  # noqa: E402

from cospa_core.tasks.registry import get_task  # noqa: E402


def test_each_form_carries_z_with_or_without_its_order_and_spacing() -> None:
    task = get_task('barkour_wear')
    support = np.sort(task.schedule.support())  # 0.35, 0.4, 0.5, 0.7, 1.0: unevenly spaced
    hidden = np.array([[support[4], support[0]], [support[1], support[4]]])
    scalar = z_input(task, hidden, 'scalar')[..., 0]
    np.testing.assert_allclose(np.diff(z_input(task, support, 'scalar')[:, 0]) / np.diff(support),
                               1 / support.std(), rtol=1e-3)  # spaced as z is
    np.testing.assert_allclose(z_input(task, hidden, 'repeated'),
                               scalar[..., None] * np.array([1, -1, 1, -1]))
    one_hot = z_input(task, hidden, 'one_hot')
    assert one_hot.shape == (2, 2, 5) and (one_hot.sum(-1) == 1).all()
    assert one_hot[0, 1].argmax() == 0 and one_hot[0, 0].argmax() == 4
    rank = z_input(task, support, 'rank')[:, 0]
    np.testing.assert_allclose(np.diff(rank), np.diff(rank)[0])  # ordered, evenly spaced
    assert np.diff(rank)[0] > 0 and rank.mean() == pytest.approx(0, abs=1e-6)
    assert rank.std() == pytest.approx(1, rel=1e-5)
    log = z_input(task, support, 'log')[:, 0]
    np.testing.assert_allclose(np.diff(log) / np.diff(np.log(support)), 1 / np.log(support).std(),
                               rtol=1e-4)  # spaced as z's ratios are
    pooled = z_input(task, support, 'pooled')[:, 0]  # 0.35 and 0.4 merged, the rest as z
    assert pooled[0] == pooled[1] and pooled.mean() == pytest.approx(0, abs=1e-6)
    scale = np.diff(pooled)[2:] / np.diff(support)[2:]
    np.testing.assert_allclose(scale, scale[0], rtol=1e-5)
    np.testing.assert_allclose(pooled[2] - pooled[1], (0.5 - 0.375) * scale[0], rtol=1e-5)
    pooled_rank = z_input(task, support, 'pooled_rank')[:, 0]
    assert pooled_rank[0] == pooled_rank[1]
    np.testing.assert_allclose(np.diff(pooled_rank)[1:], np.diff(pooled_rank)[1])
    assert pooled_rank.max() == -pooled_rank.min() and len(np.unique(pooled_rank)) == 4


def test_levels_map_each_z_to_its_given_value_in_zs_order() -> None:
    task = get_task('barkour_wear')
    support = task.schedule.support()  # the schedule's order: 1.0 first
    given = np.array([0.0, 0.4, 1.0, 1.8, 2.8])  # for 0.35, 0.4, 0.5, 0.7, 1.0
    levels = z_input(task, support, 'levels', given)[:, 0]
    expected = (given - given.mean()) / given.std()
    np.testing.assert_allclose(levels, expected[np.argsort(np.argsort(support))], rtol=1e-5)
    with pytest.raises(ValueError, match='levels needs --levels: 5 values'):
        z_input(task, support, 'levels', given[:4])


def test_a_z_off_the_schedule_is_refused_where_a_form_needs_its_level() -> None:
    task = get_task('barkour_wear')
    with pytest.raises(ValueError, match="not one of the schedule.s values.*rank needs"):
        z_input(task, np.array([0.6]), 'rank')


def test_jittered_shifts_each_training_episode_by_one_seeded_draw() -> None:
    """Form jittered is z as one number, each episode's shifted by one N(0, sigma^2) draw in
    training (as COSPA's code of an episode lies off its z's mean), the same for a seed."""
    task = get_task('ant_wear')
    hidden = np.tile(np.sort(task.schedule.support()), (400, 1))          # [N, M]
    exact = z_input(task, hidden, 'jittered')
    np.testing.assert_array_equal(exact, z_input(task, hidden, 'scalar'))  # played exact
    shifted = jittered(exact, 0.12, seed=0)
    assert shifted.shape == exact.shape == (400, 5, 1)
    assert np.std(shifted - exact) == pytest.approx(0.12, rel=0.05)
    assert abs(np.mean(shifted - exact)) < 0.01
    np.testing.assert_array_equal(shifted, jittered(exact, 0.12, seed=0))
    assert not np.array_equal(shifted, jittered(exact, 0.12, seed=1))
