import numpy as np
import pytest
import torch as th

from crowdpilot.learning.reinforce import SEED_HIDDEN, Reinforce


def test_seed_architecture_and_hyperparameters():
    m = Reinforce()
    widths = [layer.out_features for layer in m.policy.trunk if isinstance(layer, th.nn.Linear)]
    assert tuple(widths) == SEED_HIDDEN == (132, 100, 64, 32)
    assert all(isinstance(layer, th.nn.Tanh) for layer in m.policy.trunk[1::2])
    assert m.policy.mean.in_features == 32 and m.policy.std.out_features == 2
    assert m.lr == 1e-4 and m.gamma == 0.99
    assert isinstance(m.optimizer, th.optim.AdamW)


def test_returns_to_go():
    m = Reinforce(gamma=0.5)
    np.testing.assert_allclose(m.returns_to_go(np.array([1.0, 0.0, 2.0])), [1.5, 1.0, 2.0])


def test_update_moves_mean_towards_rewarded_actions():
    m = Reinforce(obs_dim=3, act_dim=2, lr=3e-2, seed=0)
    obs = np.zeros((1, 3), np.float32)
    before = m.act(obs, deterministic=True)[0, 0]
    for _ in range(60):
        a = m.act(np.zeros((8, 3)))
        for i in range(8):  # one-step episodes rewarded by the first action component
            m.update(np.zeros((1, 3)), a[i : i + 1], np.array([a[i, 0]]))
    assert m.act(obs, deterministic=True)[0, 0] > before + 0.5


def test_save_load_roundtrip_and_corrupt_file(tmp_path):
    m = Reinforce(seed=1)
    m.num_timesteps = 123
    m.save(tmp_path / "m.pt")
    m2 = Reinforce.load(tmp_path / "m.pt")
    x = np.random.default_rng(0).normal(size=(4, 108))
    np.testing.assert_array_equal(m.predict(x), m2.predict(x))
    assert m2.num_timesteps == 123
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="not a readable REINFORCE model"):
        Reinforce.load(tmp_path / "bad.pt")
