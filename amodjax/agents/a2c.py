"""A2C as the reference (Gammelli et al. 2021), vectorised and compiled end to end.

Per episode: discounted returns (gamma 0.97) standardised within the episode (torch's
unbiased std, + float32 eps), advantage ``R - V`` without gradient into the critic, actor loss
``sum_t -log pi(a_t) A_t``, critic loss ``sum_t smooth_l1(V_t, R_t)``, separate Adam optimisers.
Vectorised: each update averages those per-episode losses over a batch of episodes rolled out
under ``vmap`` by the shared episode loop (:func:`amodjax.core.episode.rollout`).

``make_train(config, env)`` returns ``init(key, scenario)`` and a compiled
``train_chunk(state, scenario, n)`` that runs ``n`` updates under ``lax.scan`` (PureJaxRL style).
The scenario is an argument, not a closure, so training seeds and stacked cities are ``vmap``
axes: ``jax.vmap(train_chunk, in_axes=(0, None, None))`` trains several seeds on one city.
The key of update ``u`` is ``fold_in(run_key, u)``, so a run resumed from a checkpoint
continues exactly as the uninterrupted run would.

Stability (``benchmarks/RESULTS.md`` §3 has the evidence): the paper's
algorithm at 2 episodes per update collapses on some seeds.  One region's concentration drifts
below 1, where the Dirichlet score of that region is ~10x noisier than in the healthy regime
(alpha ~ 100) and feeds the shared GCN weights; below ~0.03 float32 samples underflow to 0, the
score turns biased and softplus' flat tail makes the floor absorbing (the region never gets
vehicles back).  The default therefore adds ``min_concentration = 1`` to the actor's output (a
bounded density, no underflow; a region at the floor still gets a share < 0.1%, i.e. no vehicles,
so nothing is lost in expressiveness) and halves the learning rate to 5e-4.

Returns (``A2CConfig.returns``): standardised within each episode by default, as the reference; that
drops how much an episode earned against the others, and training drifts late on several cities
(Rome, Brooklyn, Chicago).  ``"batch"`` standardises over every step of the update's episodes (each in
units of its city's revenue per step), which kept the last checkpoints near the best ones there
(``benchmarks/RESULTS.md`` §3).  ``"ed"`` does the same with the rewards minus ED's on the episode's
own demand draw: a baseline that no action changes (demand is exogenous), paired, and free of a city's level.

Faithful mode (:meth:`A2CConfig.faithful`, the paper's algorithm exactly): ``batch=1``,
``actor_lr=critic_lr=1e-3``, no concentration floor, no clipping, no entropy bonus, 16,000 episodes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P
from jax.tree_util import Partial

from amodjax import distributed
from amodjax.agents.distributions import MaskedDirichlet
from amodjax.agents.networks import KINDS, NetworkKind, init_params, make_actor_critic
from amodjax.core.augment import check_spread, reweight_demand
from amodjax.core.env import AMoDEnv, EnvConfig
from amodjax.core.episode import ACTION_MODES, ActionMode, Transition, rollout
from amodjax.core.scenario import Scenario, city, is_stacked

EPS = float(np.finfo(np.float32).eps)  # the reference's eps in the return standardisation


# How discounted returns are standardised before they become the critic's targets: within each
# episode (the reference; an episode's mean is removed, so only when its rewards came counts, not how
# much it earned against the batch's other episodes), or over all steps of the update's batch, each
# episode's rewards first divided by its city's expected revenue per step (which changes nothing on one
# city, and puts the cities of a multi-city batch on one scale); "ed" as "batch" on the rewards minus
# those of ED on the same demand draw (a baseline independent of the actions: demand is exogenous).
RETURNS = ("episode", "batch", "ed")
DEMAND_STREAM = 0xD3  # fold_in tag of an update's key for its demand reweighting (apart from its episodes' keys)

FAITHFUL = dict(batch=1, actor_lr=1e-3, critic_lr=1e-3, episodes=16_000, max_grad_norm=None,
                min_concentration=0.0, entropy_coef=0.0, ed_start=False)


@dataclass(frozen=True)
class A2CConfig:
    """Hyper-parameters of a training run (hashable; saved with every checkpoint).

    ``grid_shape`` is the city's ``(nlat, nlon)`` for the CNN (which only runs on that grid);
    ``None`` for the GCN (any city) and the MLP (any city with the same number of regions).
    """

    network: NetworkKind = "gcn"
    episodes: int = 16_000
    batch: int = 2  # episodes per update (1 = the reference); 2 learns best per second (RESULTS.md)
    actor_lr: float = 5e-4  # the reference: 1e-3 (collapses at batch 2 on some seeds)
    critic_lr: float = 5e-4
    gamma: float = 0.97
    updates_per_call: int = 50  # updates per compiled call (one progress/log/checkpoint tick)
    max_grad_norm: float | None = None  # the reference does not clip
    min_concentration: float = 1.0  # added to the actor's softplus output on real regions (the reference: 0)
    entropy_coef: float = 0.0  # actor loss - entropy_coef * sum_t entropy (the reference: 0)
    final_lr_fraction: float = 1.0  # both learning rates decay linearly to this fraction over the run (1: constant)
    returns: str = "episode"  # standardise returns within each episode (the reference), over the "batch", or "ed"
    demand_spread: float = 0.0  # > 0: each training episode's demand reweighted at random (amodjax.core.augment)
    demand_volume: float = 0.0  # > 0: and its total scaled by a random log-normal factor with this sd (ibid.)
    grid_shape: tuple[int, int] | None = None
    ed_start: bool = True  # MLP/CNN actors start at ED's mean action (amodjax.agents.networks); the GCN ignores it

    def __post_init__(self):
        if self.network not in KINDS:
            raise ValueError(f"unknown network {self.network!r} (one of {KINDS})")
        for name in ("episodes", "batch", "updates_per_call"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.episodes % self.batch:
            raise ValueError(f"episodes ({self.episodes}) must be a multiple of batch ({self.batch})")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        for name in ("actor_lr", "critic_lr"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("min_concentration", "entropy_coef"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if self.returns not in RETURNS:
            raise ValueError(f"returns must be one of {RETURNS}, got {self.returns!r}")
        for name in ("demand_spread", "demand_volume"):
            check_spread(name, getattr(self, name))
        if not 0 <= self.final_lr_fraction <= 1:
            raise ValueError(f"final_lr_fraction must be in [0, 1], got {self.final_lr_fraction}")
        if self.max_grad_norm is not None and not self.max_grad_norm > 0:
            raise ValueError(f"max_grad_norm must be > 0 or None, got {self.max_grad_norm}")
        if self.grid_shape is not None:  # JSON gives a list back
            object.__setattr__(self, "grid_shape", tuple(int(x) for x in self.grid_shape))
        if self.network == "cnn" and self.grid_shape is None:
            raise ValueError("network 'cnn' needs grid_shape=(nlat, nlon): it runs on grid cities only")

    @classmethod
    def faithful(cls, **overrides) -> A2CConfig:
        """The paper's algorithm exactly: batch 1, Adam 1e-3, 16,000 episodes, no stabilisers."""
        return cls(**{**FAITHFUL, **overrides})

    @property
    def updates(self) -> int:
        return self.episodes // self.batch

    @property
    def reweights_demand(self) -> bool:
        """Whether training episodes run on reweighted demand (``demand_spread`` or ``demand_volume``)."""
        return self.demand_spread > 0 or self.demand_volume > 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> A2CConfig:
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


@struct.dataclass
class TrainState:
    params: dict  # {"actor": ..., "critic": ...}
    opt_state: dict  # {"actor": ..., "critic": ...}
    update: jax.Array  # () int32, updates done so far
    run_key: jax.Array  # key of the run; update u uses fold_in(run_key, u)


def grid_shape(scenario: Scenario) -> tuple[int, int] | None:
    """(nlat, nlon) when the regions' coordinates are the cells of a full grid, else None."""
    coords = np.asarray(scenario.coords)[np.asarray(scenario.node_mask)]
    if coords.size == 0 or not np.allclose(coords, np.round(coords)) or coords.min() < 0:
        return None
    shape = tuple(int(x) for x in coords.max(0) + 1)
    if shape[0] * shape[1] != scenario.num_regions or len({tuple(c) for c in coords}) != len(coords):
        return None
    return shape


def _optimizer(lr: float, config: A2CConfig) -> optax.GradientTransformation:
    """Adam at ``lr``, decaying linearly to ``lr * final_lr_fraction`` at the run's last update (a run of one
    update keeps ``lr``); a constant rate when the fraction is 1, whose optimiser state, and so the checkpoints,
    are then the plain Adam's (a schedule adds a step counter; ``train.py --init`` takes only the networks)."""
    if config.final_lr_fraction != 1:
        lr = optax.linear_schedule(lr, lr * config.final_lr_fraction, max(config.updates - 1, 1))
    adam = optax.adam(lr)
    clip = config.max_grad_norm
    return adam if clip is None else optax.chain(optax.clip_by_global_norm(clip), adam)


def discounted_returns(rewards: jax.Array, gamma: float) -> jax.Array:
    """Discounted returns (..., T) of rewards (..., T): ``R_t = r_t + gamma R_{t+1}``."""

    def back(carry, r):
        carry = r + gamma * carry
        return carry, carry

    _, returns = jax.lax.scan(back, jnp.zeros(rewards.shape[:-1], rewards.dtype), jnp.moveaxis(rewards, -1, 0),
                              reverse=True)
    return jnp.moveaxis(returns, 0, -1)


def standardized_returns(rewards: jax.Array, gamma: float) -> jax.Array:
    """Discounted returns (T,) of one episode, standardised as the reference (unbiased std)."""
    returns = discounted_returns(rewards, gamma)
    return (returns - returns.mean()) / (returns.std(ddof=1) + EPS)


def revenue_per_step(scenario: Scenario) -> jax.Array:
    """The city's expected trip revenue per step, ``sum lambda_ij p_ij`` over the horizon's steps: () for one
    city, (B,) for per-episode cities.  A reward scale for standardising several cities' returns together."""
    revenue = scenario.expected_revenue  # (..., H, N)
    return jnp.maximum(revenue.sum((-2, -1)) / revenue.shape[-2], 1e-30)


def batch_standardized_returns(rewards: jax.Array, gamma: float, axis_name=None) -> jax.Array:
    """Discounted returns (B, T) standardised over every step of every episode of the batch (unbiased
    std), the batch split over the devices of ``axis_name`` when given (the statistics are then global)."""
    returns = discounted_returns(rewards, gamma)
    total = jnp.stack([jnp.asarray(returns.size, returns.dtype), returns.sum(), jnp.square(returns).sum()])
    if axis_name is not None:
        total = jax.lax.psum(total, axis_name)
    count, s, s2 = total
    mean = s / count
    var = jnp.maximum(s2 - count * mean**2, 0.0) / (count - 1)
    return (returns - mean) / (jnp.sqrt(var) + EPS)


def _record_sample(tr: Transition):
    return tr.obs, tr.action, tr.reward, tr.info


@dataclass(frozen=True)
class Actor:
    """What turns actor parameters and an observation into an action: the acting part of an
    :class:`A2CConfig`.  Hashable, so the policies of checkpoints that act alike (whatever their
    training hyper-parameters) are one pytree structure and share one compiled evaluation.
    """

    network: NetworkKind
    grid_shape: tuple[int, int] | None
    ed_start: bool
    min_concentration: float
    mode: ActionMode = "mean"

    def concentration(self, actor_params, obs: jax.Array, scenario: Scenario) -> jax.Array:
        """(N,) Dirichlet concentration at ``obs`` (N, F): the network's output + ``min_concentration``."""
        actor = make_actor_critic(self.network, num_regions=scenario.num_regions, grid_shape=self.grid_shape,
                                  ed_start=self.ed_start)[0]
        conc = actor.apply(actor_params, obs, scenario.adjacency, scenario.node_mask)
        if self.min_concentration:
            conc = jnp.where(scenario.node_mask, conc + self.min_concentration, conc)
        return conc

    def __call__(self, actor_params, key: jax.Array, obs: jax.Array, state, scenario: Scenario) -> jax.Array:
        dist = MaskedDirichlet(self.concentration(actor_params, obs, scenario), scenario.node_mask)
        return dist.mean() if self.mode == "mean" else dist.sample(seed=key)


class A2C:
    """Actor-critic networks of one kind plus the loss of a batch of episodes on a scenario.

    ``episode_sharding`` (a ``jax.sharding.Sharding`` of a batch axis, or None) spreads each
    update's episodes over devices, of one process or of many (``jax.distributed``): parameters
    and optimiser state stay replicated, each device rolls out its share of the episodes and the
    gradients are summed across devices, so the update is the single-device one up to float
    rounding.
    """

    def __init__(self, config: A2CConfig, env: AMoDEnv, episode_sharding=None):
        if episode_sharding is not None and config.batch % episode_sharding.num_devices:
            raise ValueError(f"the batch of {config.batch} episodes does not split evenly over "
                             f"{episode_sharding.num_devices} devices (--batch must be a multiple of --devices)")
        self.config, self.env, self.episode_sharding = config, env, episode_sharding
        self.replicated = None if episode_sharding is None else NamedSharding(episode_sharding.mesh, P())
        self.actor_opt = _optimizer(config.actor_lr, config)
        self.critic_opt = _optimizer(config.critic_lr, config)

    def place(self, tree):
        """``tree`` replicated over the devices of ``episode_sharding``, where training keeps its state."""
        return tree if self.replicated is None else distributed.put(tree, self.replicated)

    # -- networks --------------------------------------------------------------------------
    def networks(self, scenario: Scenario):
        """(actor, critic) flax modules for the scenario's size (the GCN's parameters fit any size)."""
        return make_actor_critic(self.config.network, num_regions=scenario.num_regions,
                                 grid_shape=self.config.grid_shape, ed_start=self.config.ed_start)

    def actor(self, mode: ActionMode = "mean") -> Actor:
        """The acting part of this agent: Dirichlet mean or sample."""
        if mode not in ACTION_MODES:
            raise ValueError(f"action mode must be one of {ACTION_MODES}, got {mode!r}")
        c = self.config
        return Actor(c.network, c.grid_shape, c.ed_start, c.min_concentration, mode)

    def concentration(self, actor_params, obs: jax.Array, scenario: Scenario) -> jax.Array:
        """(N,) Dirichlet concentration at ``obs`` (N, F): the actor's output + ``min_concentration`` (real regions)."""
        return self.actor().concentration(actor_params, obs, scenario)

    def value(self, critic_params, obs: jax.Array, scenario: Scenario) -> jax.Array:
        """() state value at ``obs`` (N, F)."""
        return self.networks(scenario)[1].apply(critic_params, obs, scenario.adjacency, scenario.node_mask)

    def policy(self, actor_params, mode: ActionMode = "mean") -> Partial:
        """A :data:`amodjax.core.episode.Policy` from actor parameters: Dirichlet mean or sample.

        A ``Partial`` of the :class:`Actor`: a pytree whose leaves are the parameters, so a compiled
        evaluation takes it as an argument and serves every checkpoint that acts alike.
        """
        return Partial(self.actor(mode), actor_params)

    def init(self, key: jax.Array, scenario: Scenario) -> TrainState:
        init_key, run_key = jax.random.split(key)
        first = city(scenario, 0) if is_stacked(scenario) else scenario
        obs, _ = self.env.reset(jax.random.key(0), first)
        actor, critic = self.networks(scenario)
        params = init_params(init_key, actor, critic, obs, first.adjacency, first.node_mask)
        opt_state = {"actor": self.actor_opt.init(params["actor"]),
                     "critic": self.critic_opt.init(params["critic"])}
        return TrainState(params=params, opt_state=opt_state, update=jnp.zeros((), jnp.int32),
                          run_key=run_key)

    # -- one update ------------------------------------------------------------------------
    def collect(self, actor_params, key: jax.Array, scenario: Scenario):
        """One episode with sampled actions: obs (T, N, F), actions (T, N), rewards (T,), info."""
        return rollout(self.env, self.policy(actor_params, "sample"), key, scenario, _record_sample)

    def ed_rewards(self, key: jax.Array, scenario: Scenario) -> jax.Array:
        """Rewards (T,) of ED on episode ``key``'s demand draw (the same as the policy's episode of that key)."""
        from amodjax.policies.heuristics import equal_distribution  # (policies import the agents)

        return rollout(self.env, equal_distribution, key, scenario, lambda tr: tr.reward)

    def critic_targets(self, rewards: jax.Array, keys: jax.Array, scenario: Scenario, axis_name=None) -> jax.Array:
        """The critic's targets (B, T) for the episodes ``keys`` (B,) and their ``rewards`` (B, T): discounted
        returns standardised as ``config.returns`` says (``scenario``: one city, or per-episode cities;
        ``axis_name``: the devices the batch is split over)."""
        cfg = self.config
        if cfg.returns == "episode":
            return jax.vmap(standardized_returns, in_axes=(0, None))(rewards, cfg.gamma)
        per_episode = 0 if is_stacked(scenario) else None
        if cfg.returns == "ed":  # what each episode earned beyond ED under the same demand
            rewards = rewards - jax.vmap(self.ed_rewards, in_axes=(0, per_episode))(keys, scenario)
        scale = revenue_per_step(scenario)  # in units of each city's revenue: the cities share one scale
        scale = scale if per_episode is None else scale[:, None]
        return batch_standardized_returns(rewards / scale, cfg.gamma, axis_name)

    def losses(self, params, obs, actions, rewards, scenario: Scenario):
        """Reference A2C losses of one episode (summed over steps), returns standardised within it."""
        returns = standardized_returns(rewards, self.config.gamma)
        actor_loss, critic_loss, _ = self.losses_and_diagnostics(params, obs, actions, returns, scenario)
        return actor_loss, critic_loss

    def losses_and_diagnostics(self, params, obs, actions, returns, scenario: Scenario):
        """(actor loss, critic loss, per-episode diagnostics) of one episode: obs (T, N, F), actions (T, N),
        standardised ``returns`` (T,) the critic's targets."""
        mask = scenario.node_mask
        conc = jax.vmap(lambda o: self.concentration(params["actor"], o, scenario))(obs)  # (T, N)
        dist = MaskedDirichlet(conc, mask)
        log_prob, entropy = dist.log_prob(actions), dist.entropy()  # (T,)
        values = jax.vmap(lambda o: self.value(params["critic"], o, scenario))(obs)
        advantage = jax.lax.stop_gradient(returns - values)
        actor_loss = -(log_prob * advantage).sum()
        if self.config.entropy_coef:
            actor_loss = actor_loss - self.config.entropy_coef * entropy.sum()
        critic_loss = optax.huber_loss(values, returns, delta=1.0).sum()  # = smooth L1
        conc = jax.lax.stop_gradient(conc)
        diagnostics = {
            "conc_min": jnp.where(mask, conc, jnp.inf).min(),
            "conc_max": jnp.where(mask, conc, -jnp.inf).max(),
            "conc_sum": jnp.where(mask, conc, 0.0).sum(-1).mean(),
            "entropy": jax.lax.stop_gradient(entropy).mean(),
            "adv_std": advantage.std(),
            "adv_absmax": jnp.abs(advantage).max(),
            "log_prob_min": jax.lax.stop_gradient(log_prob).min(),
        }
        return actor_loss, critic_loss, diagnostics

    def episode_gradients(self, params, keys: jax.Array, scenario: Scenario):
        """Gradient of the batch's mean loss and per-episode statistics, for episodes ``keys`` (B,).

        ``scenario`` is one city, or per-episode cities (leading axis B) for training on several.
        With an ``episode_sharding`` each device rolls out and differentiates its own episodes
        (``shard_map``) and the gradients are summed across devices (``psum``): the
        single-device program per device, one all-reduce per update.
        """
        batch = keys.shape[0]
        per_episode = 0 if is_stacked(scenario) else None  # vmap axis of the scenario

        def local(params, keys, scenario, axis_name=None):
            obs, actions, rewards, info = jax.vmap(lambda k, s: self.collect(params["actor"], k, s),
                                                   in_axes=(0, per_episode))(keys, scenario)
            returns = self.critic_targets(rewards, keys, scenario, axis_name)

            def total(params):
                a, c, d = jax.vmap(lambda o, act, r, s: self.losses_and_diagnostics(params, o, act, r, s),
                                   in_axes=(0, 0, 0, per_episode))(obs, actions, returns, scenario)
                return (a.sum() + c.sum()) / batch, (a, c, d)

            # actor and critic parameters are disjoint, so one gradient of the sum gives both
            grads, (a, c, d) = jax.grad(total, has_aux=True)(params)
            stats = {"actor_loss": a, "critic_loss": c, **d, "reward": rewards.sum(1),
                     "served_demand": info["served_demand"].sum(1),
                     "rebalancing_cost": info["rebalancing_cost"].sum(1),
                     "sanitised_share": info["action_sanitised"].mean(1)}
            return grads, stats

        if self.episode_sharding is None:
            return local(params, keys, scenario)
        axis = self.episode_sharding.spec[0]

        def per_device(params, keys, scenario):
            grads, stats = local(params, keys, scenario, axis)
            return jax.lax.psum(grads, axis), stats

        # check_vma off: the solvers' while loops start from constants that the checker would
        # want marked as varying per device; the psum makes the gradients replicated, as out_specs says
        return jax.shard_map(per_device, mesh=self.episode_sharding.mesh,
                             in_specs=(P(), P(axis), P() if per_episode is None else P(axis)),
                             out_specs=(P(), P(axis)), check_vma=False)(params, keys, scenario)

    def update(self, ts: TrainState, scenario: Scenario) -> tuple[TrainState, dict]:
        """One A2C update on ``batch`` new episodes of ``scenario``: one city, or several stacked.

        Several cities (a :func:`amodjax.core.scenario.stack`): episode ``i`` of update ``u``
        runs on city ``(u * batch + i) mod C``, round-robin, so every city gets the same share
        of the episodes (exactly, over ``C / gcd(C, batch)`` updates); the loss is the mean over
        the batch as for one city.  ``metrics["reward_by_city"]`` (C,) is each city's mean
        episode reward in the update (NaN for a city with no episode in it).

        With ``demand_spread > 0`` or ``demand_volume > 0`` every episode's city has its demand
        reweighted at random first (:func:`amodjax.core.augment.reweight_demand`; give ``scenario`` the sampler of
        :func:`~amodjax.core.augment.with_headroom`, else the larger rates are capped).
        """
        cfg = self.config
        key = jax.random.fold_in(ts.run_key, ts.update)
        cities = None
        if is_stacked(scenario):
            n_cities = scenario.initial_idle.shape[0]
            cities = (ts.update * cfg.batch + jnp.arange(cfg.batch)) % n_cities
            scenario = city(scenario, cities)  # (B, ...): each episode's own city
        if cfg.reweights_demand:  # each episode's own reweighting of its city's demand
            if not is_stacked(scenario):
                scenario = jax.tree.map(lambda x: jnp.broadcast_to(x, (cfg.batch, *x.shape)), scenario)
            demand_keys = jax.random.split(jax.random.fold_in(key, DEMAND_STREAM), cfg.batch)
            scenario = jax.vmap(reweight_demand, in_axes=(0, 0, None, None))(
                demand_keys, scenario, cfg.demand_spread, cfg.demand_volume)
        grads, stats = self.episode_gradients(ts.params, jax.random.split(key, cfg.batch), scenario)
        new_params, new_opt = {}, {}
        for part, opt in (("actor", self.actor_opt), ("critic", self.critic_opt)):
            upd, new_opt[part] = opt.update(grads[part], ts.opt_state[part], ts.params[part])
            new_params[part] = optax.apply_updates(ts.params[part], upd)
        metrics = {
            "reward": stats["reward"].mean(),
            "served_demand": stats["served_demand"].mean(),
            "rebalancing_cost": stats["rebalancing_cost"].mean(),
            "actor_loss": stats["actor_loss"].mean(),
            "critic_loss": stats["critic_loss"].mean(),
            # what a collapse shows first (gradient norms before any clipping; over the batch's episodes)
            "actor_grad_norm": optax.tree.norm(grads["actor"]),
            "critic_grad_norm": optax.tree.norm(grads["critic"]),
            "conc_min": stats["conc_min"].min(),
            "conc_max": stats["conc_max"].max(),
            "conc_sum": stats["conc_sum"].mean(),
            "entropy": stats["entropy"].mean(),
            "adv_std": stats["adv_std"].mean(),
            "adv_absmax": stats["adv_absmax"].max(),
            "log_prob_min": stats["log_prob_min"].min(),
            "sanitised_share": stats["sanitised_share"].mean(),
        }
        if cities is not None:
            counts = jnp.zeros(n_cities).at[cities].add(1.0)
            metrics["reward_by_city"] = jnp.zeros(n_cities).at[cities].add(stats["reward"]) / counts
        return ts.replace(params=new_params, opt_state=new_opt, update=ts.update + 1), metrics


def make_train(config: A2CConfig, env: AMoDEnv, episode_sharding=None):
    """``(agent, init(key, scenario) -> TrainState, train_chunk(state, scenario, n) -> (state, metrics))``.

    Both are jitted; ``train_chunk`` (``n`` static, ``config.updates_per_call`` by default) runs
    ``n`` updates under ``lax.scan`` and returns metrics with a leading axis of length ``n``.
    ``episode_sharding`` spreads each update's episodes over devices (see :class:`A2C`).
    """
    agent = A2C(config, env, episode_sharding)

    @partial(jax.jit, static_argnums=2)
    def train_chunk(ts: TrainState, scenario: Scenario, n: int = config.updates_per_call):
        return jax.lax.scan(lambda s, _: agent.update(s, scenario), ts, None, length=n)

    if episode_sharding is None:
        return agent, jax.jit(agent.init), train_chunk

    def replicated_chunk(ts: TrainState, scenario: Scenario, n: int = config.updates_per_call):
        # the state placed as it comes back, so a loaded checkpoint and the previous chunk's state
        # share one compilation (the scenario is the same object from call to call)
        return train_chunk(agent.place(ts), scenario, n)

    return agent, jax.jit(agent.init, out_shardings=agent.replicated), replicated_chunk


def check_compatible(meta: dict, env: AMoDEnv, scenario: Scenario, what: str = "checkpoint") -> A2CConfig:
    """The checkpoint's A2C config, after checking that ``env`` and ``scenario`` fit it.

    Raises ``ValueError`` naming each differing environment field, or the network's size /
    grid constraint that the scenario breaks.
    """
    if "env" not in meta or "a2c" not in meta:
        raise ValueError(f"{what} has no environment or A2C configuration (written by an older version): retrain it")
    try:
        config, trained = A2CConfig.from_dict(meta["a2c"]), EnvConfig.from_dict(meta["env"])
    except (TypeError, ValueError) as e:  # a field this version does not know, or a value it refuses
        raise ValueError(f"{what}: its recorded configuration is not one this version runs ({e})") from None
    # the networks do not depend on the rebalancing solver that reaches their desired counts: any may run them
    diff = [d for d in trained.differences(env.config) if not d.startswith("solver.")]
    if diff:
        raise ValueError(f"{what} was trained with another environment (trained vs requested): " + "; ".join(diff))
    if config.network == "mlp" and meta.get("num_regions") not in (None, scenario.num_regions):
        raise ValueError(f"{what} is an MLP for {meta['num_regions']} regions; this city has {scenario.num_regions}")
    if config.network == "cnn" and grid_shape(scenario) != config.grid_shape:
        raise ValueError(f"{what} is a CNN for the {config.grid_shape} grid; "
                         f"this city's grid is {grid_shape(scenario)}")
    return config


def policy_from_checkpoint(path, env: AMoDEnv, scenario: Scenario, mode: ActionMode = "mean"):
    """The trained policy stored at ``path`` (a checkpoint file or a run directory): (policy, meta).

    The networks are rebuilt from the checkpoint's own configuration for ``scenario``: a GCN
    policy runs on any city (transfer); MLP and CNN policies need the same number of regions
    (the CNN: the same grid).  ``env`` must be configured as in training (checked field by field).
    """
    from amodjax.agents import checkpoint

    file = checkpoint.resolve(path)
    meta = checkpoint.load_meta(file)
    config = check_compatible(meta, env, scenario, str(file))
    agent = A2C(config, env)
    params = checkpoint.load_params(file, agent.init(jax.random.key(0), scenario).params)
    return agent.policy(params["actor"], mode), meta
