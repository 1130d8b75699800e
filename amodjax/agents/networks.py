"""Flax (linen) actor and critic networks of A2C-GNN and its MLP / CNN baselines.

Every network is applied to one scenario at a time (batch with ``jax.vmap``)::

    actor.apply(params, obs (N, F), adjacency (N, N), mask (N,)) -> concentration (N,)
    critic.apply(params, obs (N, F), adjacency (N, N), mask (N,)) -> value ()

Actor concentrations are ``softplus(.) + 1e-20`` (> 0) on real regions and exactly 1.0
on padded regions (ignored by ``MaskedDirichlet``).  Padded regions' features are zeroed
on input, so their values never reach real regions' outputs.

* ``GNNActor`` / ``GNNCritic`` (the paper's A2C-GNN, Gammelli et al. 2021): one GCN
  layer with a skip connection, ``h = relu(GCNConv(X)) + X``; the actor applies a per-node
  MLP 32-32-1, the critic sums ``h`` over the real regions and applies an MLP 32-32-1.
  The parameters do not depend on N (transfer between cities).
* ``MLPActor`` / ``MLPCritic`` (A2C-MLP): flattened features, 128-64-32-32, N or 1 outputs.
* ``CNNActor`` / ``CNNCritic`` (A2C-CNN, grid cities): features as an (nlat, nlon, F)
  image, two 3x3 convolutions (33, 44 channels, zero padding), two 128-unit layers.

The MLP and CNN actors end in one dense layer with an output per region; with
``ed_start=True`` (the default) its kernel starts at zero and its bias at
``ED_START_LOGIT``, so the initial policy's mean action is exactly equal distribution (every
region the same concentration, 30 with the default floor: sampled actions stay near ED, and
so does the training reward) instead of a random per-region preference.  Why: each region has
its own output, so each region's logit takes its own noisy policy gradient (the GCN's
shared per-node head averages them), and a region that drifts down to the concentration
floor stays there (softplus is flat) and stops being served; from the default start
(concentration ~1.7, samples far from ED, training reward ~18,500 on the NYC stand-in vs
ED's ~44,000) the MLP had a region at the floor by update ~330 and served less and less
(``experiments/results/a2c/nyc4x4_mlp``; RESULTS.md §4).
The GCN keeps the paper's initialisation.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal, get_args

import flax.linen as nn
import jax
import jax.numpy as jnp

CONCENTRATION_EPS = 1e-20
ED_START_LOGIT = 29.0  # softplus(29) + 1 (the default floor) = 30 per region: samples near ED, its reward
NetworkKind = Literal["gcn", "mlp", "cnn"]  # A2C-GNN (the paper's) and its MLP / CNN baselines
KINDS: tuple[str, ...] = get_args(NetworkKind)


def normalized_adjacency(adjacency: jax.Array, mask: jax.Array) -> jax.Array:
    """(N, N) Kipf-Welling ``D^-1/2 (A + I) D^-1/2`` with self-loop weight 1.

    adjacency: (N, N) 0/1 graph (self-loops optional: like torch_geometric's
    ``add_remaining_self_loops`` the diagonal is set to 1, not 2); mask: (N,) bool real
    regions.  Rows and columns of padded regions are zero.
    """
    mask_f = jnp.asarray(mask, adjacency.dtype)  # (N,)
    n = adjacency.shape[-1]
    eye = jnp.eye(n, dtype=bool)
    a = jnp.where(eye, 1.0, adjacency) * mask_f[:, None] * mask_f[None, :]  # (N, N)
    degree = jnp.sum(a, axis=-1)  # (N,)
    inv_sqrt = jnp.where(degree > 0, jax.lax.rsqrt(jnp.maximum(degree, 1.0)), 0.0)  # (N,)
    return inv_sqrt[:, None] * a * inv_sqrt[None, :]


def _mask_features(obs: jax.Array, mask: jax.Array) -> jax.Array:
    """(N, F) features with padded regions' rows set to zero."""
    return jnp.where(mask[:, None], obs, 0.0)


def _concentration(logits: jax.Array, mask: jax.Array) -> jax.Array:
    """(N,) ``softplus(logits) + 1e-20`` on real regions, 1.0 on padded ones."""
    return jnp.where(mask, nn.softplus(logits) + CONCENTRATION_EPS, 1.0)


class GCNConv(nn.Module):
    """Graph convolution ``A_hat @ (X W) + b`` as torch_geometric's ``GCNConv`` (with bias).

    ``A_hat = normalized_adjacency(adjacency, mask)``; glorot weights, zero bias as PyG.
    """

    features: int

    @nn.compact
    def __call__(self, x: jax.Array, adjacency: jax.Array, mask: jax.Array) -> jax.Array:
        """x: (N, F_in) node features; adjacency: (N, N); mask: (N,) bool -> (N, features)."""
        xw = nn.Dense(self.features, use_bias=False, kernel_init=nn.initializers.glorot_uniform(), name="lin")(x)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return normalized_adjacency(adjacency, mask) @ xw + bias


def _head(outputs: int, ed_start: bool, name: str) -> nn.Dense:
    """A last dense layer; with ``ed_start`` zero kernel and bias ``ED_START_LOGIT`` (the ED start)."""
    if not ed_start:
        return nn.Dense(outputs, name=name)
    return nn.Dense(outputs, kernel_init=nn.initializers.zeros_init(),
                    bias_init=nn.initializers.constant(ED_START_LOGIT), name=name)


class _MLP(nn.Module):
    """Dense layers with relu between them (none after the last); ``ed_start``: see :func:`_head`."""

    sizes: Sequence[int]
    ed_start: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x: (..., D) -> (..., sizes[-1])."""
        for i, size in enumerate(self.sizes):
            last = i == len(self.sizes) - 1
            x = _head(size, self.ed_start and last, f"dense{i}")(x)
            if not last:
                x = nn.relu(x)
        return x


class _GNNEncoder(nn.Module):
    """``h = relu(GCNConv(F)(X)) + X`` with padded rows zeroed: (N, F) -> (N, F)."""

    @nn.compact
    def __call__(self, obs: jax.Array, adjacency: jax.Array, mask: jax.Array) -> jax.Array:
        """obs: (N, F); adjacency: (N, N); mask: (N,) bool -> (N, F)."""
        x = _mask_features(obs, mask)
        h = nn.relu(GCNConv(x.shape[-1], name="conv")(x, adjacency, mask)) + x
        return _mask_features(h, mask)


class GNNActor(nn.Module):
    """A2C-GNN actor: GCN + skip, per-node MLP 32-32-1 -> Dirichlet concentration (N,)."""

    hidden: int = 32

    @nn.compact
    def __call__(self, obs: jax.Array, adjacency: jax.Array, mask: jax.Array) -> jax.Array:
        """obs: (N, F); adjacency: (N, N); mask: (N,) bool -> concentration (N,)."""
        h = _GNNEncoder(name="encoder")(obs, adjacency, mask)
        logits = _MLP((self.hidden, self.hidden, 1), name="mlp")(h)[:, 0]
        return _concentration(logits, mask)


class GNNCritic(nn.Module):
    """A2C-GNN critic: GCN + skip, sum over real regions, MLP 32-32-1 -> value ()."""

    hidden: int = 32

    @nn.compact
    def __call__(self, obs: jax.Array, adjacency: jax.Array, mask: jax.Array) -> jax.Array:
        """obs: (N, F); adjacency: (N, N); mask: (N,) bool -> value ()."""
        h = _GNNEncoder(name="encoder")(obs, adjacency, mask)
        pooled = jnp.sum(h, axis=0)  # (F,); padded rows are zero
        return _MLP((self.hidden, self.hidden, 1), name="mlp")(pooled)[0]


def _check_regions(obs: jax.Array, num_regions: int, name: str) -> None:
    if obs.shape[0] != num_regions:
        raise ValueError(f"{name} was built for {num_regions} regions, got obs of shape {obs.shape}")


class MLPActor(nn.Module):
    """A2C-MLP actor: flattened (N*F) features, 128-64-32-32 relu -> N concentrations."""

    num_regions: int
    ed_start: bool = True

    @nn.compact
    def __call__(self, obs: jax.Array, adjacency: jax.Array, mask: jax.Array) -> jax.Array:
        """obs: (N, F); adjacency: (N, N) unused; mask: (N,) bool -> concentration (N,)."""
        del adjacency
        _check_regions(obs, self.num_regions, "MLPActor")
        x = _mask_features(obs, mask).reshape(-1)  # (N*F,)
        logits = _MLP((128, 64, 32, 32, self.num_regions), ed_start=self.ed_start, name="mlp")(x)
        return _concentration(logits, mask)


class MLPCritic(nn.Module):
    """A2C-MLP critic: flattened (N*F) features, 128-64-32-32 relu -> value ()."""

    num_regions: int

    @nn.compact
    def __call__(self, obs: jax.Array, adjacency: jax.Array, mask: jax.Array) -> jax.Array:
        """obs: (N, F); adjacency: (N, N) unused; mask: (N,) bool -> value ()."""
        del adjacency
        _check_regions(obs, self.num_regions, "MLPCritic")
        x = _mask_features(obs, mask).reshape(-1)  # (N*F,)
        return _MLP((128, 64, 32, 32, 1), name="mlp")(x)[0]


def _check_grid(grid_shape: tuple[int, int], num_regions: int) -> None:
    nlat, nlon = grid_shape
    if nlat * nlon != num_regions:
        raise ValueError(
            f"CNN grid_shape {tuple(grid_shape)} has {nlat * nlon} cells but the city has {num_regions} regions; "
            "the CNN baseline needs a grid city (region r = row * nlon + col)"
        )


class _CNNTrunk(nn.Module):
    """(N, F) features -> (nlat, nlon, F) image -> 2x conv3x3 (33, 44) -> 2x dense 128."""

    grid_shape: tuple[int, int]

    @nn.compact
    def __call__(self, obs: jax.Array, mask: jax.Array) -> jax.Array:
        """obs: (N, F); mask: (N,) bool -> (128,)."""
        _check_grid(self.grid_shape, obs.shape[0])
        nlat, nlon = self.grid_shape
        image = _mask_features(obs, mask).reshape(1, nlat, nlon, obs.shape[-1])  # (1, nlat, nlon, F)
        for i, channels in enumerate((33, 44)):
            image = nn.relu(nn.Conv(channels, (3, 3), padding="SAME", name=f"conv{i}")(image))
        x = image.reshape(-1)  # (nlat*nlon*44,)
        for i in range(2):
            x = nn.relu(nn.Dense(128, name=f"dense{i}")(x))
        return x


class CNNActor(nn.Module):
    """A2C-CNN actor for grid cities -> N concentrations."""

    grid_shape: tuple[int, int]
    ed_start: bool = True

    @nn.compact
    def __call__(self, obs: jax.Array, adjacency: jax.Array, mask: jax.Array) -> jax.Array:
        """obs: (N, F) with N = nlat*nlon; adjacency: (N, N) unused; mask: (N,) -> concentration (N,)."""
        del adjacency
        x = _CNNTrunk(self.grid_shape, name="trunk")(obs, mask)
        logits = _head(obs.shape[0], self.ed_start, "head")(x)
        return _concentration(logits, mask)


class CNNCritic(nn.Module):
    """A2C-CNN critic for grid cities -> value ()."""

    grid_shape: tuple[int, int]

    @nn.compact
    def __call__(self, obs: jax.Array, adjacency: jax.Array, mask: jax.Array) -> jax.Array:
        """obs: (N, F) with N = nlat*nlon; adjacency: (N, N) unused; mask: (N,) -> value ()."""
        del adjacency
        x = _CNNTrunk(self.grid_shape, name="trunk")(obs, mask)
        return nn.Dense(1, name="head")(x)[0]


def make_actor_critic(
    kind: NetworkKind, *, num_regions: int, grid_shape: tuple[int, int] | None = None, ed_start: bool = True
) -> tuple[nn.Module, nn.Module]:
    """(actor, critic) modules for ``kind`` in ("gcn", "mlp", "cnn").

    ``num_regions`` fixes the MLP/CNN output size (the GCN works for any N);
    ``grid_shape = (nlat, nlon)`` is required for "cnn" with ``nlat * nlon == num_regions``;
    ``ed_start``: the MLP/CNN actor's initial mean action is ED (module docstring).
    """
    if kind == "gcn":
        return GNNActor(), GNNCritic()
    if kind == "mlp":
        return MLPActor(num_regions, ed_start), MLPCritic(num_regions)
    if kind == "cnn":
        if grid_shape is None:
            raise ValueError("kind='cnn' needs grid_shape=(nlat, nlon) (grid cities only)")
        grid_shape = (int(grid_shape[0]), int(grid_shape[1]))
        _check_grid(grid_shape, num_regions)
        return CNNActor(grid_shape, ed_start), CNNCritic(grid_shape)
    raise ValueError(f"unknown network kind {kind!r}; expected one of {KINDS}")


def init_params(
    key: jax.Array, actor: nn.Module, critic: nn.Module, obs: jax.Array, adjacency: jax.Array, mask: jax.Array
) -> dict:
    """{"actor": params, "critic": params} initialised on one example (obs (N, F), adjacency (N, N), mask (N,))."""

    @jax.jit
    def init(key, obs, adjacency, mask):
        actor_key, critic_key = jax.random.split(key)
        return {
            "actor": actor.init(actor_key, obs, adjacency, mask),
            "critic": critic.init(critic_key, obs, adjacency, mask),
        }

    return init(key, obs, adjacency, mask)
