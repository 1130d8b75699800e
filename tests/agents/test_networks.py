"""Actor/critic networks (GCN, MLP, CNN) and the masked Dirichlet policy distribution."""

from __future__ import annotations

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from amodjax.agents.distributions import MaskedDirichlet
from amodjax.agents.networks import (
    GCNConv,
    init_params,
    make_actor_critic,
    normalized_adjacency,
)
from amodjax.core.scenario import grid_adjacency

FEATURES = 21  # 1 + 2L with look-ahead L = 10


def _obs(key, n: int, f: int = FEATURES) -> jax.Array:
    """(n, f) positive node features of the env's scale."""
    return jax.random.uniform(key, (n, f), minval=0.0, maxval=2.0)


def _random_graph(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, n) symmetric 0/1 graph without self-loops."""
    a = (rng.random((n, n)) < 0.3).astype(np.float32)
    a = np.triu(a, 1)
    return a + a.T


def _pad(obs, adjacency, mask, k: int):
    """Append k padded regions: zero obs rows, zero adjacency rows/cols, mask False."""
    return (
        jnp.pad(obs, ((0, k), (0, 0))),
        jnp.pad(adjacency, ((0, k), (0, k))),
        jnp.pad(mask, (0, k)),
    )


class _Jitted:
    """A module whose ``apply`` is jitted (eager op-by-op dispatch is slow on a busy CPU)."""

    def __init__(self, module):
        self.module = module
        self.apply = jax.jit(module.apply)


# -- GCNConv ------------------------------------------------------------------------------


@pytest.mark.parametrize("graph", ["grid", "random"])
def test_gcnconv_matches_dense_numpy(graph):
    rng = np.random.default_rng(0)
    n = 16 if graph == "grid" else 11
    if graph == "grid":
        a_loops = grid_adjacency(4, 4)
        a_plain = a_loops - np.eye(n, dtype=np.float32)
    else:
        a_plain = _random_graph(rng, n)
        a_loops = a_plain + np.eye(n, dtype=np.float32)
    x = rng.normal(size=(n, 5)).astype(np.float32)
    mask = jnp.ones(n, bool)
    conv = GCNConv(7)
    params = conv.init(jax.random.key(0), x, a_loops, mask)
    # a non-zero bias so that "+ b" is exercised
    params["params"]["bias"] = jnp.asarray(rng.normal(size=7), jnp.float32)
    w = np.asarray(params["params"]["lin"]["kernel"])
    b = np.asarray(params["params"]["bias"])

    a_tilde = a_plain + np.eye(n)
    d = a_tilde.sum(1) ** -0.5
    expected = (d[:, None] * a_tilde * d[None, :]) @ (x @ w) + b
    # with or without self-loops in the input: diagonal weight 1 (add_remaining_self_loops)
    for a in (a_loops, a_plain):
        out = conv.apply(params, x, jnp.asarray(a), mask)
        np.testing.assert_allclose(np.asarray(out), expected, rtol=1e-5, atol=1e-5)


def test_normalized_adjacency_zero_on_padding():
    a = jnp.asarray(grid_adjacency(3, 3))
    mask = jnp.array([True] * 6 + [False] * 3)
    a_hat = np.asarray(normalized_adjacency(a, mask))
    assert np.all(a_hat[6:] == 0) and np.all(a_hat[:, 6:] == 0)
    np.testing.assert_allclose(a_hat, a_hat.T)


# -- GNN actor / critic -------------------------------------------------------------------


@pytest.fixture(scope="module")
def gnn():
    """(actor, critic, params) of the A2C-GNN initialised on a 3x3 grid."""
    actor, critic = make_actor_critic("gcn", num_regions=9)
    obs = _obs(jax.random.key(1), 9)
    params = init_params(jax.random.key(2), actor, critic, obs, jnp.asarray(grid_adjacency(3, 3)), jnp.ones(9, bool))
    return _Jitted(actor), _Jitted(critic), params


def test_gnn_permutation_equivariance(gnn):
    actor, critic, params = gnn
    rng = np.random.default_rng(3)
    n = 12
    adjacency = jnp.asarray(_random_graph(rng, n) + np.eye(n, dtype=np.float32))
    obs = _obs(jax.random.key(4), n)
    mask = jnp.asarray(np.arange(n) < 10)  # two padded regions at the end
    obs = jnp.where(mask[:, None], obs, 0.0)
    adjacency = adjacency * mask[:, None] * mask[None, :]
    perm = rng.permutation(n)

    conc = actor.apply(params["actor"], obs, adjacency, mask)
    conc_p = actor.apply(params["actor"], obs[perm], adjacency[perm][:, perm], mask[perm])
    np.testing.assert_allclose(np.asarray(conc_p), np.asarray(conc)[perm], rtol=1e-5, atol=1e-6)

    value = critic.apply(params["critic"], obs, adjacency, mask)
    value_p = critic.apply(params["critic"], obs[perm], adjacency[perm][:, perm], mask[perm])
    assert value.shape == ()
    np.testing.assert_allclose(float(value_p), float(value), rtol=1e-5, atol=1e-5)


def test_gnn_padding_changes_nothing(gnn):
    actor, critic, params = gnn
    obs = _obs(jax.random.key(5), 9)
    adjacency = jnp.asarray(grid_adjacency(3, 3))
    mask = jnp.ones(9, bool)
    obs_p, adj_p, mask_p = _pad(obs, adjacency, mask, 4)

    conc = actor.apply(params["actor"], obs, adjacency, mask)
    conc_p = actor.apply(params["actor"], obs_p, adj_p, mask_p)
    assert conc_p.shape == (13,)
    np.testing.assert_allclose(np.asarray(conc_p[:9]), np.asarray(conc), rtol=1e-6)
    assert np.all(np.isfinite(np.asarray(conc_p))) and np.all(np.asarray(conc) > 0)
    np.testing.assert_allclose(
        float(critic.apply(params["critic"], obs_p, adj_p, mask_p)),
        float(critic.apply(params["critic"], obs, adjacency, mask)),
        rtol=1e-6,
    )

    # garbage in padded obs rows is ignored too
    obs_g = obs_p.at[9:].set(1e3)
    np.testing.assert_allclose(np.asarray(actor.apply(params["actor"], obs_g, adj_p, mask_p)), np.asarray(conc_p))

    # the policy puts no mass on padded regions, and its log-prob equals the unpadded one
    @jax.jit
    def policy(key):
        """(samples (64, 13), padded log_prob (64,), distrax log_prob on the 9 real regions (64,))."""
        x = MaskedDirichlet(conc_p, mask_p).sample(seed=key, sample_shape=(64,))
        return x, MaskedDirichlet(conc_p, mask_p).log_prob(x), distrax.Dirichlet(conc).log_prob(x[:, :9])

    x, log_prob, ref_log_prob = policy(jax.random.key(6))
    assert np.all(np.asarray(x[:, 9:]) == 0.0)
    np.testing.assert_allclose(np.asarray(x.sum(-1)), 1.0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(log_prob), np.asarray(ref_log_prob), rtol=1e-4, atol=1e-3)


def test_gnn_same_params_on_9_and_16_regions(gnn):
    actor, critic, params = gnn
    for side in (3, 4):
        n = side * side
        obs = _obs(jax.random.key(n), n)
        adjacency = jnp.asarray(grid_adjacency(side, side))
        mask = jnp.ones(n, bool)
        conc = actor.apply(params["actor"], obs, adjacency, mask)
        value = critic.apply(params["critic"], obs, adjacency, mask)
        assert conc.shape == (n,) and value.shape == ()
        assert np.all(np.asarray(conc) > 0) and np.isfinite(float(value))


def test_gnn_vmap_jit_and_grad(gnn):
    actor, critic, params = gnn
    obs = jax.vmap(lambda k: _obs(k, 9))(jax.random.split(jax.random.key(7), 3))  # (3, 9, F)
    adjacency = jnp.asarray(grid_adjacency(3, 3))
    mask = jnp.array([True] * 7 + [False] * 2)

    def loss(p, o, action):
        """-log pi(action | o): the A2C actor loss for one scenario (action (9,))."""
        return -MaskedDirichlet(actor.module.apply(p, o, adjacency, mask), mask).log_prob(action)

    actions = jnp.where(mask, 1.0 / 7.0, 0.0) * jnp.ones((3, 1))  # (3, 9) uniform on real regions
    batched = jax.jit(jax.vmap(jax.value_and_grad(loss), in_axes=(None, 0, 0)))
    values, grads = batched(params["actor"], obs, actions)
    assert values.shape == (3,) and np.all(np.isfinite(np.asarray(values)))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grads))


# -- MLP and CNN baselines ----------------------------------------------------------------


@pytest.mark.parametrize("kind", ["mlp", "cnn"])
def test_baseline_shapes(kind):
    n = 16
    actor, critic = make_actor_critic(kind, num_regions=n, grid_shape=(4, 4))
    obs = _obs(jax.random.key(9), n)
    adjacency = jnp.asarray(grid_adjacency(4, 4))
    mask = jnp.ones(n, bool)
    params = init_params(jax.random.key(10), actor, critic, obs, adjacency, mask)

    @jax.jit
    def forward(params):
        return actor.apply(params["actor"], obs, adjacency, mask), critic.apply(params["critic"], obs, adjacency, mask)

    conc, value = forward(params)
    assert conc.shape == (n,) and value.shape == ()
    assert np.all(np.asarray(conc) > 0) and np.isfinite(float(value))


def test_cnn_errors():
    with pytest.raises(ValueError, match="grid"):
        make_actor_critic("cnn", num_regions=10, grid_shape=(3, 3))
    with pytest.raises(ValueError, match="grid_shape"):
        make_actor_critic("cnn", num_regions=9)
    actor, _ = make_actor_critic("cnn", num_regions=9, grid_shape=(3, 3))
    with pytest.raises(ValueError, match="grid"):
        actor.init(jax.random.key(0), _obs(jax.random.key(0), 10), jnp.eye(10), jnp.ones(10, bool))
    with pytest.raises(ValueError, match="unknown network kind"):
        make_actor_critic("transformer", num_regions=9)


# -- MaskedDirichlet ----------------------------------------------------------------------


def test_masked_dirichlet_matches_distrax_when_unmasked():
    alpha = jnp.array([0.7, 1.5, 3.0, 2.2, 0.9])
    mask = jnp.ones(5, bool)

    @jax.jit
    def both(key):
        """(ours, distrax) pairs of (log_prob (32,), mean (5,), entropy ())."""
        ours = MaskedDirichlet(alpha, mask)
        ref = distrax.Dirichlet(alpha)
        x = ref.sample(seed=key, sample_shape=(32,))
        return (ours.log_prob(x), ours.mean(), ours.entropy()), (ref.log_prob(x), ref.mean(), ref.entropy())

    ours, ref = both(jax.random.key(11))
    for got, want in zip(ours, ref, strict=True):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


def test_masked_dirichlet_equals_distrax_on_real_subvector():
    real = jnp.array([0.7, 1.5, 3.0, 2.2])
    alpha = jnp.array([0.7, 123.0, 1.5, 3.0, jnp.nan, 2.2])  # garbage on padded regions
    mask = jnp.array([True, False, True, True, False, True])

    @jax.jit
    def run(key):
        ours = MaskedDirichlet(alpha, mask)
        ref = distrax.Dirichlet(real)
        x = ours.sample(seed=key, sample_shape=(256,))
        # padded concentrations must get exactly zero gradient, the rest finite ones
        grad = jax.grad(lambda a: MaskedDirichlet(a, mask).log_prob(x[0]) + MaskedDirichlet(a, mask).entropy())(alpha)
        ours_stats = (ours.log_prob(x), ours.mean(), ours.entropy())
        return x, ours_stats, (ref.log_prob(x[:, mask]), ref.mean(), ref.entropy()), grad

    x, (log_prob, mean, entropy), (ref_log_prob, ref_mean, ref_entropy), grad = run(jax.random.key(12))
    m = np.asarray(mask)
    xs = np.asarray(x)
    assert np.all(xs[:, ~m] == 0.0) and np.all(xs >= 0)
    np.testing.assert_allclose(xs.sum(-1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(log_prob), np.asarray(ref_log_prob), rtol=1e-5, atol=1e-4)
    mean = np.asarray(mean)
    np.testing.assert_allclose(mean[m], np.asarray(ref_mean), rtol=1e-6)
    assert np.all(mean[~m] == 0.0)
    np.testing.assert_allclose(xs.mean(0)[m], np.asarray(ref_mean), atol=0.05)
    np.testing.assert_allclose(float(entropy), float(ref_entropy), rtol=1e-5, atol=1e-5)
    g = np.asarray(grad)
    assert np.all(g[~np.asarray(mask)] == 0.0) and np.all(np.isfinite(g))


def test_masked_dirichlet_log_prob_of_own_samples_is_finite():
    n = 16
    scales = jnp.array([1e-3, 1e-6, 1e-10, 1e-15, 1e-20])
    mask = jnp.asarray(np.arange(n) < 13)
    alphas = scales[:, None] * jnp.linspace(0.5, 2.0, n)  # (5, n)

    @jax.jit
    def check(alpha, key):
        """(samples (500, n), log_prob (500,), grad of the summed log_prob (n,)) for one alpha (n,)."""
        x = MaskedDirichlet(alpha, mask).sample(seed=key, sample_shape=(500,))
        grad = jax.grad(lambda a: MaskedDirichlet(a, mask).log_prob(x).sum())(alpha)
        return x, MaskedDirichlet(alpha, mask).log_prob(x), grad

    x, log_prob, grad = jax.vmap(check)(alphas, jax.random.split(jax.random.key(13), len(scales)))
    xs = np.asarray(x)
    assert np.all(np.isfinite(xs)) and np.all(xs[..., 13:] == 0.0)
    np.testing.assert_allclose(xs.sum(-1), 1.0, rtol=1e-5)
    assert np.all(np.isfinite(np.asarray(log_prob)))
    assert np.all(np.isfinite(np.asarray(grad)))
