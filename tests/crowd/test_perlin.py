import numpy as np
import pytest

from crowdpilot.crowd.perlin import PERIOD, noise_image, perlin2, permutation


@pytest.fixture
def perm() -> np.ndarray:
    return permutation(np.random.default_rng(42))


def test_permutation_table_shape_and_content(perm: np.ndarray) -> None:
    assert perm.shape == (512,)
    assert np.array_equal(np.sort(perm[:256]), np.arange(256))
    assert np.array_equal(perm[:256], perm[256:])
    batch = permutation(np.random.default_rng(1), (3,))
    assert batch.shape == (3, 512)
    assert not np.array_equal(batch[0], batch[1])


def test_zero_at_lattice_points(perm: np.ndarray) -> None:
    rng = np.random.default_rng(0)
    xi = rng.integers(-600, 600, 2000).astype(float)
    yi = rng.integers(-600, 600, 2000).astype(float)
    assert np.all(perlin2(xi, yi, perm) == 0.0)
    # ...but not inside the cells.
    assert np.mean(np.abs(perlin2(xi + 0.3, yi + 0.6, perm)) > 1e-6) > 0.95


def test_continuous_across_cell_borders(perm: np.ndarray) -> None:
    rng = np.random.default_rng(1)
    k = rng.integers(-300, 300, 1000).astype(float)
    y = rng.uniform(-50, 50, 1000)
    eps = 1e-9
    # Crossing a vertical border (x integer) and a horizontal one (y integer).
    jump_x = perlin2(k + eps, y, perm) - perlin2(k - eps, y, perm)
    jump_y = perlin2(y, k + eps, perm) - perlin2(y, k - eps, perm)
    assert np.max(np.abs(jump_x)) < 1e-7
    assert np.max(np.abs(jump_y)) < 1e-7
    # The first derivative is continuous too (gradient noise with a C2 fade).
    h = 1e-5
    left = (perlin2(k - eps, y, perm) - perlin2(k - eps - h, y, perm)) / h
    right = (perlin2(k + eps + h, y, perm) - perlin2(k + eps, y, perm)) / h
    assert np.max(np.abs(left - right)) < 1e-3


def test_statistics_of_a_2d_slice(perm: np.ndarray) -> None:
    rng = np.random.default_rng(2)
    x = rng.uniform(0, PERIOD, 200_000)
    y = rng.uniform(0, PERIOD, 200_000)
    n = perlin2(x, y, perm)
    assert abs(n.mean()) < 0.01
    assert 0.22 < n.std() < 0.28
    assert n.min() >= -1.0
    assert n.max() <= 1.0
    assert n.max() > 0.7
    assert n.min() < -0.7


def test_period_256(perm: np.ndarray) -> None:
    rng = np.random.default_rng(3)
    x, y = rng.uniform(0, 10, 500), rng.uniform(0, 10, 500)
    base = perlin2(x, y, perm)
    np.testing.assert_allclose(perlin2(x + PERIOD, y, perm), base, atol=1e-12)
    np.testing.assert_allclose(perlin2(x, y - PERIOD, perm), base, atol=1e-12)


def test_batched_permutation_matches_per_world() -> None:
    perms = permutation(np.random.default_rng(4), (3,))
    rng = np.random.default_rng(5)
    x, y = rng.uniform(0, 20, (3, 50)), rng.uniform(0, 20, (3, 50))
    both = perlin2(x, y, perms)
    for b in range(3):
        np.testing.assert_array_equal(both[b], perlin2(x[b], y[b], perms[b]))
    assert not np.allclose(both[0], both[1])


def test_noise_image_deterministic_by_seed() -> None:
    a = noise_image((40, 30), 0.07, np.random.default_rng(7), octaves=2, batch_shape=(2,))
    b = noise_image((40, 30), 0.07, np.random.default_rng(7), octaves=2, batch_shape=(2,))
    c = noise_image((40, 30), 0.07, np.random.default_rng(8), octaves=2, batch_shape=(2,))
    assert a.shape == (2, 40, 30)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    assert not np.allclose(a[0], a[1])  # each world has its own field


def test_noise_image_matches_numpy_reference() -> None:
    """The compiled image kernel computes the same values as :func:`perlin2`."""
    rows, cols, freq = 25, 33, 0.09
    img = noise_image((rows, cols), freq, np.random.default_rng(9), octaves=3, batch_shape=(2,))
    rng = np.random.default_rng(9)  # replay the draws: permutations, then offsets
    perms = permutation(rng, (2,))
    off = rng.random((2, 2)) / freq
    jj, ii = np.meshgrid(np.arange(cols, dtype=float), np.arange(rows, dtype=float))
    for b in range(2):
        ref = np.zeros((rows, cols))
        for k, amp in enumerate((1.0, 0.5, 0.25)):
            f = freq * 2**k
            ref += amp * perlin2(f * (jj + off[b, 0]), f * (ii + off[b, 1]), perms[b])
        np.testing.assert_allclose(img[b], ref / 1.75, atol=1e-12)


def test_noise_image_range_stats_and_no_lattice_zeros() -> None:
    img = noise_image((200, 200), 0.1, np.random.default_rng(10))
    assert img.min() >= -1.0
    assert img.max() <= 1.0
    assert abs(img.mean()) < 0.05
    assert 0.18 < img.std() < 0.32
    # The random sub-lattice offset keeps lattice points (value 0) off the matrix grid.
    assert np.count_nonzero(img == 0.0) == 0
    multi = noise_image((100, 100), 0.1, np.random.default_rng(10), octaves=4)
    assert multi.min() >= -1.0
    assert multi.max() <= 1.0
    f32 = noise_image((10, 10), 0.1, np.random.default_rng(10), dtype=np.float32)
    assert f32.dtype == np.float32


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"frequency": 1.0}, "frequency"),
        ({"frequency": -0.1}, "frequency"),
        ({"octaves": 0}, "octaves"),
        ({"shape": (0, 4)}, "shape"),
        ({"persistence": 1.5}, "persistence"),
    ],
)
def test_noise_image_validation(kwargs: dict, message: str) -> None:
    args = {"shape": (4, 4), "frequency": 0.1, "rng": np.random.default_rng(0)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=message):
        noise_image(**args)


def test_perlin2_rejects_bad_inputs(perm: np.ndarray) -> None:
    with pytest.raises(ValueError, match="perm"):
        perlin2(np.zeros(3), np.zeros(3), perm[:256])
    with pytest.raises(ValueError, match="NaN"):
        perlin2(np.array([np.nan]), np.zeros(1), perm)
