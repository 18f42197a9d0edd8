"""PCA and t-SNE, the report's two views of the latents."""
import numpy as np

from cospa_core.analysis.embedding import pca_2d, tsne_2d


def nearest_label_agreement(x: np.ndarray, labels: np.ndarray) -> float:
    d2 = np.square(x[:, None] - x[None]).sum(-1)
    np.fill_diagonal(d2, np.inf)
    return float((labels[d2.argmin(1)] == labels).mean())


def test_pca_keeps_the_distances_of_points_on_a_plane():
    rng = np.random.default_rng(0)
    plane = rng.normal(size=(200, 2)) * [3.0, 1.0]
    rotation, _ = np.linalg.qr(rng.normal(size=(5, 5)))
    x = np.c_[plane, np.zeros((200, 3))] @ rotation + 7.0
    xy = pca_2d(x)
    d_in = np.linalg.norm(x[:, None] - x[None], axis=-1)
    np.testing.assert_allclose(np.linalg.norm(xy[:, None] - xy[None], axis=-1), d_in,
                               atol=1e-9)
    assert pca_2d(x[:, :1]).shape == (200, 2)        # a one-dimensional latent (2D-Wind)


def test_tsne_keeps_clusters_apart_that_pca_mixes():
    rng = np.random.default_rng(0)
    labels = np.repeat(np.arange(5), 60)
    x = 3.0 * rng.normal(size=(5, 8))[labels] + rng.normal(size=(300, 8))
    assert nearest_label_agreement(x, labels) > 0.95
    assert nearest_label_agreement(pca_2d(x), labels) < 0.85
    y = tsne_2d(x, seed=0)
    assert y.shape == (300, 2) and np.isfinite(y).all()
    assert nearest_label_agreement(y, labels) > 0.9
    np.testing.assert_array_equal(tsne_2d(x, seed=0), y)         # seeded: the same picture
