"""A2C as the reference (Gammelli et al. 2021), vectorised and compiled end to end.

Per episode: discounted returns (gamma 0.97) standardised within the episode (torch's
unbiased std, + float32 eps), advantage ``R - V`` without gradient into the critic, actor loss
``sum_t -log pi(a_t) A_t``, critic loss ``sum_t smooth_l1(V_t, R_t)``, separate Adam optimisers.
Vectorised: each update averages those per-episode losses over a batch of episodes rolled out
under ``vmap``; ``make_train(config, env, scenario)`` returns ``init(key)`` and a compiled
``train_chunk(state)`` that runs ``updates_per_call`` updates under ``lax.scan`` (PureJaxRL
style).  The key of update ``u`` is ``fold_in(run_key, u)``, so a run resumed from a
checkpoint continues exactly as the uninterrupted run would.

Faithful mode (the paper's setting): ``batch=1``, ``actor_lr=critic_lr=1e-3``, 16,000 episodes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from amodjax.distributions import MaskedDirichlet
from amodjax.env import AMoDEnv
from amodjax.networks import init_params, make_actor_critic
from amodjax.scenario import Scenario

EPS = float(np.finfo(np.float32).eps)  # the reference's eps in the return standardisation


@dataclass(frozen=True)
class A2CConfig:
    """Hyper-parameters of a training run (hashable; saved with every checkpoint)."""

    network: str = "gcn"  # gcn | mlp | cnn
    episodes: int = 16_000
    batch: int = 2  # episodes per update (1 = the reference); 2 learns best per second (RESULTS.md)
    actor_lr: float = 1e-3
    critic_lr: float = 1e-3
    gamma: float = 0.97
    updates_per_call: int = 50  # updates per compiled call (one progress/log/checkpoint tick)
    max_grad_norm: float | None = None  # the reference does not clip

    def __post_init__(self):
        if self.network not in ("gcn", "mlp", "cnn"):
            raise ValueError(f"unknown network '{self.network}' (gcn, mlp or cnn)")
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

    @property
    def updates(self) -> int:
        return self.episodes // self.batch

    def to_dict(self) -> dict:
        return asdict(self)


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


def _optimizer(lr: float, max_grad_norm: float | None) -> optax.GradientTransformation:
    adam = optax.adam(lr)
    return adam if max_grad_norm is None else optax.chain(optax.clip_by_global_norm(max_grad_norm), adam)


def standardized_returns(rewards: jax.Array, gamma: float) -> jax.Array:
    """Discounted returns (T,) of one episode, standardised as the reference (unbiased std)."""

    def back(carry, r):
        carry = r + gamma * carry
        return carry, carry

    _, returns = jax.lax.scan(back, jnp.zeros((), rewards.dtype), rewards, reverse=True)
    return (returns - returns.mean()) / (returns.std(ddof=1) + EPS)


class A2C:
    """Actor-critic networks for one scenario shape plus the loss of a batch of episodes."""

    def __init__(self, config: A2CConfig, env: AMoDEnv, scenario: Scenario):
        self.config, self.env, self.scenario = config, env, scenario
        self.actor, self.critic = make_actor_critic(
            config.network, num_regions=scenario.num_regions,
            grid_shape=grid_shape(scenario) if config.network == "cnn" else None)
        self.actor_opt = _optimizer(config.actor_lr, config.max_grad_norm)
        self.critic_opt = _optimizer(config.critic_lr, config.max_grad_norm)

    # -- networks --------------------------------------------------------------------------
    def concentration(self, actor_params, obs: jax.Array, scenario: Scenario) -> jax.Array:
        return self.actor.apply(actor_params, obs, scenario.adjacency, scenario.node_mask)

    def value(self, critic_params, obs: jax.Array, scenario: Scenario) -> jax.Array:
        return self.critic.apply(critic_params, obs, scenario.adjacency, scenario.node_mask)

    def policy(self, actor_params, mode: str = "mean"):
        """A :data:`amodjax.policies.Policy` from actor parameters: Dirichlet mean or sample."""
        if mode not in ("mean", "sample"):
            raise ValueError(f"action mode must be 'mean' or 'sample', got {mode!r}")

        def act(key, obs, state, scenario):
            dist = MaskedDirichlet(self.concentration(actor_params, obs, scenario), scenario.node_mask)
            return dist.mean() if mode == "mean" else dist.sample(seed=key)

        return act

    def init(self, key: jax.Array) -> TrainState:
        init_key, run_key = jax.random.split(key)
        obs, _ = self.env.reset(jax.random.key(0), self.scenario)
        params = init_params(init_key, self.actor, self.critic, obs, self.scenario.adjacency,
                             self.scenario.node_mask)
        opt_state = {"actor": self.actor_opt.init(params["actor"]),
                     "critic": self.critic_opt.init(params["critic"])}
        return TrainState(params=params, opt_state=opt_state, update=jnp.zeros((), jnp.int32),
                          run_key=run_key)

    # -- one update ------------------------------------------------------------------------
    def collect(self, actor_params, key: jax.Array):
        """One episode with sampled actions: obs (T, N, F), actions (T, N), rewards (T,), info."""
        scenario, env = self.scenario, self.env
        reset_key, steps_key = jax.random.split(key)
        obs, state = env.reset(reset_key, scenario)

        def body(carry, k):
            obs, state = carry
            act_key, env_key = jax.random.split(k)
            dist = MaskedDirichlet(self.concentration(actor_params, obs, scenario), scenario.node_mask)
            action = dist.sample(seed=act_key)
            next_obs, state, reward, _, info = env.step(env_key, state, action, scenario)
            return (next_obs, state), (obs, action, reward, info)

        _, (obs, actions, rewards, info) = jax.lax.scan(
            body, (obs, state), jax.random.split(steps_key, scenario.steps))
        return obs, actions, rewards, info

    def losses(self, params, obs, actions, rewards):
        """Reference A2C losses of one episode (summed over steps)."""
        scenario = self.scenario
        returns = standardized_returns(rewards, self.config.gamma)
        conc = jax.vmap(lambda o: self.concentration(params["actor"], o, scenario))(obs)
        log_prob = jax.vmap(lambda c, a: MaskedDirichlet(c, scenario.node_mask).log_prob(a))(conc, actions)
        values = jax.vmap(lambda o: self.value(params["critic"], o, scenario))(obs)
        advantage = jax.lax.stop_gradient(returns - values)
        actor_loss = -(log_prob * advantage).sum()
        critic_loss = optax.huber_loss(values, returns, delta=1.0).sum()  # = smooth L1
        return actor_loss, critic_loss

    def update(self, ts: TrainState) -> tuple[TrainState, dict]:
        cfg = self.config
        key = jax.random.fold_in(ts.run_key, ts.update)
        keys = jax.random.split(key, cfg.batch)
        obs, actions, rewards, info = jax.vmap(lambda k: self.collect(ts.params["actor"], k))(keys)

        def total(params):
            a, c = jax.vmap(lambda o, act, r: self.losses(params, o, act, r))(obs, actions, rewards)
            return a.mean() + c.mean(), (a.mean(), c.mean())

        # actor and critic parameters are disjoint, so one gradient of the sum gives both
        grads, (actor_loss, critic_loss) = jax.grad(total, has_aux=True)(ts.params)
        new_params, new_opt = {}, {}
        for part, opt in (("actor", self.actor_opt), ("critic", self.critic_opt)):
            upd, new_opt[part] = opt.update(grads[part], ts.opt_state[part], ts.params[part])
            new_params[part] = optax.apply_updates(ts.params[part], upd)
        metrics = {
            "reward": rewards.sum(1).mean(),
            "served_demand": info["served_demand"].sum(1).mean(),
            "rebalancing_cost": info["rebalancing_cost"].sum(1).mean(),
            "actor_loss": actor_loss,
            "critic_loss": critic_loss,
        }
        return ts.replace(params=new_params, opt_state=new_opt, update=ts.update + 1), metrics


def make_train(config: A2CConfig, env: AMoDEnv, scenario: Scenario):
    """``(agent, init(key) -> TrainState, train_chunk(TrainState, n) -> (TrainState, metrics))``.

    ``train_chunk`` is jitted (``n`` static, ``config.updates_per_call`` by default) and runs
    ``n`` updates under ``lax.scan``; metrics have a leading axis of length ``n``.
    """
    agent = A2C(config, env, scenario)

    @partial(jax.jit, static_argnums=1)
    def train_chunk(ts: TrainState, n: int = config.updates_per_call):
        return jax.lax.scan(lambda s, _: agent.update(s), ts, None, length=n)

    return agent, agent.init, train_chunk


def policy_from_checkpoint(path, env: AMoDEnv, scenario: Scenario, mode: str = "mean"):
    """The trained policy stored at ``path`` (a checkpoint file or a run directory).

    The networks are rebuilt from the checkpoint's own configuration for ``scenario``: a GCN
    policy runs on any city (transfer); MLP and CNN policies need the same number of regions.
    """
    from amodjax import checkpoint

    file = checkpoint.resolve(path)
    meta = checkpoint.load_meta(file)
    config = A2CConfig(**meta["a2c"])
    agent = A2C(config, env, scenario)
    state, _ = checkpoint.load(file, agent.init(jax.random.key(0)))
    return agent.policy(state.params["actor"], mode), meta
