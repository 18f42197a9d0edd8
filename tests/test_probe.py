"""The linear probe: near-perfect on separable classes, chance on random labels."""
import numpy as np

from cospa_core.analysis.probe import class_ids, linear_probe_accuracy


def test_class_ids_maps_to_the_nearest_support_value():
    support = np.array([0.0, 1.0, 2.5])
    np.testing.assert_array_equal(class_ids(np.array([[0.1, 2.4], [1.2, -3.0]]), support),
                                  [[0, 2], [1, 0]])


def test_probe_separates_linearly_separable_classes():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(5, 4)) * 4 + 100.0  # far from the origin: needs standardising
    y = rng.integers(0, 5, 1000)
    x = centres[y] + rng.normal(size=(1000, 4))
    assert linear_probe_accuracy(x[:700], y[:700], x[700:], y[700:]) > 0.95


def test_probe_is_at_chance_on_random_labels():
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(1000, 4)), rng.integers(0, 2, 1000)
    assert abs(linear_probe_accuracy(x[:700], y[:700], x[700:], y[700:]) - 0.5) < 0.1
