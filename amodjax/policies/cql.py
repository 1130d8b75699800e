"""CQL: cascaded tabular Q-learning (Fluri et al., ITSC 2019), the CQL baseline of Gammelli et al. 2021.

Our reading / simplification of "Learning to operate a fleet of cars":

* **Hierarchy.**  The real regions are bisected recursively by their coordinates
  (``scenario.coords``): a node's regions are sorted along the coordinate with the larger
  extent (ties by index) and split at the median (left child = the first ``n // 2``), down to
  single regions.  A binary tree with ``N_real - 1`` internal nodes and the real regions as
  leaves, computed once on the host with NumPy and stored as static 0/1 masks.
* **Actions.**  Every internal node ``k`` has a tabular Q-learner that chooses which fraction
  ``f_k`` of its node's desired vehicles goes to its left child, from a small set of offsets
  relative to the equal-distribution split: ``f_k = sigmoid(logit(|left_k| / |k|) + delta)``
  with ``delta`` in :attr:`CQLConfig.offsets` (``delta = 0`` is ED's split).  The desired
  distribution over the leaves is the product of the chosen fractions (``f`` or ``1 - f``)
  along the root-to-leaf path: a point of the simplex over the real regions, 0 on padding.
* **State.**  Node ``k`` sees two shares, each discretised into ``bins`` equal bins of [0, 1]:
  the left child's share of the node's idle vehicles (0.5 when the node has none) and the
  left child's share of the node's expected revenue over the next ``revenue_steps`` steps
  (``scenario.expected_revenue[t + 1 : t + 1 + revenue_steps]``).  ``bins**2`` states a node.
* **Learning (the cascade).**  All nodes act at once every step; each learns from its own
  step reward (``credit``, :func:`step_rewards`; default ``"local"``: the profit the action
  caused in the node's own regions, the next step's matching there minus the cost of the
  vehicles sent there), centred by ED's mean step reward of the same kind (one batch of
  training episodes) and divided by a fixed scale (the node's regions' mean expected revenue
  per step): one-step Q-learning, ``Q_k(s, a) += alpha_eff (r' + gamma max_a' Q_k(s', a') - Q_k(s, a))`` (no
  bootstrap at the last step; ``alpha_eff = max(alpha, 1 / visits)``, a sample average while a
  cell is young, so the zero initialisation does not bias it), epsilon-greedy exploration per
  node (epsilon decays linearly from
  ``epsilon`` to ``epsilon_final``).  Vectorised: ``batch`` episodes run under ``vmap`` in the
  real environment (its default rebalancing solver; a batch's episode count rounds ``episodes`` up)
  and at every step the TD errors of the
  batch that hit the same ``(node, state, action)`` cell are averaged into one update (so a
  batch of 1 is plain online Q-learning).  An episode is a ``lax.scan`` over steps, training a
  ``lax.scan`` over batches; everything is one compiled function.  A batch is played with the
  table frozen at its start (through the shared episode loop), then its transitions update the
  table in time order.
* **Greedy policy.**  ``argmax_a Q_k(s, a)`` over the cells updated at least ``min_visits``
  times; ties, and states with no such cell, go to the offset closest to 0, so an untrained
  table is exactly the ED policy.
* **Model selection.**  ``validations`` times over the run the greedy policy plays
  ``val_episodes`` validation episodes (demand seeds disjoint from training and evaluation, as
  train.py's); the best validated table is the result, as A2C keeps its best validated
  checkpoint.

Status (``python experiments/cql_study.py``; RESULTS.md §4).  With every node learning from the
environment's global step reward the greedy policy was 27% below ED on the NYC 4x4 stand-in
(3,000 episodes, alpha 0.1, gamma 0.97) and, after more episodes and a smaller step (20,000,
0.05, 0.9), still 3% below on NYC and 25% below on Brooklyn, with a large spread over seeds.
The global reward is very noisy for one node's action (it carries the matching of the step
before the action, and the rest of the city), and the greedy choice over noisy estimates picks
whichever happened to come out high; on Brooklyn some seeds' last tables were far worse than
others.  Crediting each node with the profit it caused in its own regions, and keeping the best
validated table, are what fixed it (the study's table).  A confidence margin on the greedy
choice, a time phase in the state and a per-step reward baseline were tried earlier and did
not help.

Simplifications vs Fluri et al.: a binary coordinate bisection instead of their hand-made
hierarchy, a two-feature state, offsets relative to ED instead of absolute fractions, the
batch-averaged TD update; the node-local reward and the validated model selection are ours.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from amodjax.core.env import AMoDEnv, EnvState, matching_reward
from amodjax.core.episode import Policy, Transition, batch_rollout, episode_keys, fold_in_seed
from amodjax.core.scenario import Scenario
from amodjax.policies.heuristics import equal_distribution
from amodjax.policies.registry import PolicyContext, policy

TRAINING_SEED = 2**31 - 7  # disjoint from the evaluation demand seeds (small integers)
VALIDATION_SEED = 2_000_000  # train.py's validation demand seeds: disjoint from training and evaluation
CREDITS = ("global", "next", "local")


@dataclass(frozen=True)
class CQLConfig:
    """Hyper-parameters of a CQL training run (hashable)."""

    episodes: int = 20_000  # cheap (vmapped): ~1-2 min on the NYC stand-in, 2 cores
    batch: int = 32  # episodes per vmapped batch; their TD errors are averaged per cell
    alpha: float = 0.05  # was 0.1: halving the step halved the loss against ED (RESULTS.md, CQL)
    gamma: float = 0.9  # was 0.97: the value of a rebalancing move shows within a few steps
    epsilon: float = 0.1  # exploration at the start, decays linearly to epsilon_final
    epsilon_final: float = 0.01
    bins: int = 5  # bins per state feature (bins**2 states per node)
    revenue_steps: int = 3  # look-ahead of the expected-revenue share
    offsets: tuple[float, ...] = (-1.5, -0.75, 0.0, 0.75, 1.5)  # logit offsets from the ED split
    min_visits: int = 20  # the greedy choice only trusts cells updated at least this often
    credit: str = "local"  # step reward a node learns from: "global", "next" or "local" (see step_rewards)
    validations: int = 20  # greedy-policy validations over the run; the best validated table is kept (0: the last)
    val_episodes: int = 16  # validation episodes (demand seeds VALIDATION_SEED + i, as train.py's)

    def __post_init__(self):
        for name in ("episodes", "batch", "bins", "revenue_steps", "val_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0 < self.alpha <= 1:
            raise ValueError(f"alpha must be in (0, 1], got {self.alpha}")
        if not (0 <= self.epsilon <= 1 and 0 <= self.epsilon_final <= 1):
            raise ValueError("epsilon and epsilon_final must be in [0, 1]")
        if len(self.offsets) < 1:
            raise ValueError("offsets must not be empty")
        if self.validations < 0:
            raise ValueError(f"validations must be >= 0, got {self.validations}")
        if self.credit not in CREDITS:
            raise ValueError(f"credit must be one of {', '.join(CREDITS)}, got {self.credit!r}")


@struct.dataclass
class CQLTable:
    """The learned Q tables and the hierarchy they act on.

    Attributes:
      q:        (K, S, A) float32 Q values; K = N_real - 1 internal nodes, S = bins**2, A actions.
      visits:   (K, S, A) float32 TD updates each cell received (greedy choice ignores unvisited cells).
      members:  (K, N) bool, regions below internal node k.
      left:     (K, N) bool, regions below its left child.
      offsets:  (A,) float32 logit offsets from the ED split.
      bins, revenue_steps: static discretisation; min_visits: static greedy threshold.
    """

    q: jax.Array
    visits: jax.Array
    members: jax.Array
    left: jax.Array
    offsets: jax.Array
    bins: int = struct.field(pytree_node=False)
    min_visits: int = struct.field(pytree_node=False)
    revenue_steps: int = struct.field(pytree_node=False)


# -- the hierarchy (host, NumPy) --------------------------------------------------------------

def bisection_tree(coords: np.ndarray, node_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Recursive median bisection of the real regions; (members (K, N), left (K, N)) bool.

    ``coords`` (N, 2), ``node_mask`` (N,).  Nodes are listed parent before children (pre-order).
    """
    coords = np.asarray(coords, np.float64)
    n = coords.shape[0]
    members, left = [], []

    def split(regions: np.ndarray) -> None:
        if regions.size < 2:
            return
        extent = coords[regions].max(0) - coords[regions].min(0)
        axis = int(np.argmax(extent))
        ordered = regions[np.lexsort((regions, coords[regions, axis]))]
        half = regions.size // 2
        members.append(np.isin(np.arange(n), regions))
        left.append(np.isin(np.arange(n), ordered[:half]))
        split(ordered[:half])
        split(ordered[half:])

    split(np.flatnonzero(np.asarray(node_mask, bool)))
    empty = np.zeros((0, n), bool)
    return (np.array(members) if members else empty), (np.array(left) if left else empty)


def empty_table(scenario: Scenario, config: CQLConfig = CQLConfig()) -> CQLTable:
    """An all-zero Q table on the scenario's hierarchy (its greedy policy is ED)."""
    members, left = bisection_tree(np.asarray(scenario.coords), np.asarray(scenario.node_mask))
    q = jnp.zeros((members.shape[0], config.bins**2, len(config.offsets)), jnp.float32)
    return CQLTable(q=q, visits=jnp.zeros_like(q), members=jnp.asarray(members), left=jnp.asarray(left),
                    offsets=jnp.asarray(config.offsets, jnp.float32), bins=config.bins, min_visits=config.min_visits,
                    revenue_steps=config.revenue_steps)


# -- state, action, distribution (pure JAX) ---------------------------------------------------

def left_share(values: jax.Array, members: jax.Array, left: jax.Array) -> jax.Array:
    """(K,) left child's share of ``values`` (N,) within each node; 0.5 where the node has none."""
    total = members @ values
    part = left @ values
    return jnp.where(total > 0, part / jnp.where(total > 0, total, 1.0), 0.5)


def node_states(table: CQLTable, state: EnvState, scenario: Scenario) -> jax.Array:
    """(K,) int32 discrete state per node: idle-share bin * bins + revenue-share bin."""
    members = table.members.astype(jnp.float32)
    left = table.left.astype(jnp.float32)
    revenue = jnp.concatenate([scenario.expected_revenue, jnp.zeros((table.revenue_steps + 1,
                                                                     scenario.num_regions))])
    ahead = jax.lax.dynamic_slice_in_dim(revenue, state.t + 1, table.revenue_steps).sum(0)
    bins = table.bins

    def to_bin(share):
        return jnp.clip(jnp.floor(share * bins), 0, bins - 1).astype(jnp.int32)

    idle_bin = to_bin(left_share(state.idle.astype(jnp.float32), members, left))
    revenue_bin = to_bin(left_share(ahead.astype(jnp.float32), members, left))
    return idle_bin * bins + revenue_bin


def greedy_actions(table: CQLTable, q: jax.Array, visits: jax.Array, states: jax.Array) -> jax.Array:
    """(K,) argmax over the well-visited actions (``>= table.min_visits``) of ``q`` (K, S, A) at ``states`` (K,).

    Ties, and states with no visited action, go to the smallest |offset| (ED's split).
    """
    trusted = jnp.where(visits >= table.min_visits, q, -jnp.inf)
    values = jnp.take_along_axis(trusted, states[:, None, None], axis=1)[:, 0]  # (K, A)
    best = values >= values.max(-1, keepdims=True)  # (K, A); all True when nothing is visited
    return jnp.argmin(jnp.where(best, jnp.abs(table.offsets), jnp.inf), axis=-1).astype(jnp.int32)


def leaf_distribution(table: CQLTable, actions: jax.Array, node_mask: jax.Array) -> jax.Array:
    """(N,) desired distribution: product of the left/right fractions on each root-to-leaf path.

    ``actions`` (K,) int indices into ``table.offsets``; ``node_mask`` (N,).
    """
    members = table.members.astype(jnp.float32)
    left = table.left.astype(jnp.float32)
    ed_split = (left.sum(1) / jnp.maximum(members.sum(1), 1.0)).clip(1e-6, 1 - 1e-6)
    fraction = jax.nn.sigmoid(jnp.log(ed_split) - jnp.log1p(-ed_split) + table.offsets[actions])  # (K,)
    right = members - left
    factor = 1.0 + left * (fraction[:, None] - 1.0) + right * (-fraction[:, None])  # (K, N)
    return jnp.prod(factor, axis=0) * node_mask.astype(jnp.float32)


def cql_policy(table: CQLTable) -> Policy:
    """The greedy policy of ``table``: ``(key, obs, state, scenario) -> action (N,)``."""

    def act(key, obs, state, scenario):
        actions = greedy_actions(table, table.q, table.visits, node_states(table, state, scenario))
        return leaf_distribution(table, actions, scenario.node_mask)

    return act


# -- training ---------------------------------------------------------------------------------

def reward_scale(table: CQLTable, scenario: Scenario) -> jax.Array:
    """(K,) mean expected revenue per step over the episode of each node's regions (floor 1): fixed reward scales."""
    per_step = scenario.expected_revenue[: scenario.steps].sum(0) / scenario.steps
    return jnp.maximum(table.members.astype(jnp.float32) @ per_step, 1.0)


def unit_profit(scenario: Scenario) -> jax.Array:
    """(H, N) expected profit of one served request from each origin: demand-weighted price minus trip cost."""
    rate = scenario.demand_rate
    profit = (rate * (scenario.price - scenario.cost_per_step * scenario.trip_time)).sum(-1)
    return profit / jnp.maximum(rate.sum(-1), 1e-9)


def step_rewards(env: AMoDEnv, table: CQLTable, scenario: Scenario, credit: str) -> Callable[[Transition], jax.Array]:
    """``tr -> (K,)`` the reward each node learns from at a transition.

    * ``"global"``: the environment's step reward (every node the same): step t's matching, which
      happened before the action, minus the action's rebalancing cost;
    * ``"next"``: the reward the action caused: step t + 1's matching (0 after the last step)
      minus the rebalancing cost.  The same return up to step 0's matching, which no action changes;
    * ``"local"``: ``"next"`` restricted to each node's regions: requests served from them at
      t + 1 (times the origin's expected profit per request) minus the cost of the vehicles sent
      into them, so a node below the root is not credited with the noise of the rest of the city.
    """
    members = table.members.astype(jnp.float32)
    profit = unit_profit(scenario)
    last = scenario.steps - 1

    def reward(tr: Transition) -> jax.Array:
        if credit == "global":
            return jnp.broadcast_to(tr.reward, members.shape[:1])
        after = tr.state.t < last
        if credit == "next":
            return jnp.broadcast_to(jnp.where(after, matching_reward(tr.next_state, env.config), 0.0)
                                    - tr.info["rebalancing_cost"], members.shape[:1])
        matched = jnp.where(after, tr.next_state.served * profit[jnp.minimum(tr.state.t + 1, profit.shape[0] - 1)], 0.0)
        moved = scenario.cost_per_step * (tr.flow * scenario.rebalancing_time).sum(0)  # (N,) by destination
        return members @ (matched - moved)

    return reward


def ed_step_reward(env: AMoDEnv, scenario: Scenario, key: jax.Array, batch: int,
                   reward: Callable[[Transition], jax.Array]) -> jax.Array:
    """(K,) mean step ``reward`` of ED over ``batch`` episodes: the baseline subtracted from every reward."""
    return batch_rollout(env, equal_distribution, jax.random.split(key, batch), scenario, reward).mean((0, 1))


def explore(key: jax.Array, greedy: jax.Array, epsilon: jax.Array, num_actions: int) -> jax.Array:
    """Epsilon-greedy per node: ``greedy`` (K,) replaced by a uniform action with prob. epsilon."""
    k1, k2 = jax.random.split(key)
    random = jax.random.randint(k1, greedy.shape, 0, num_actions)
    return jnp.where(jax.random.uniform(k2, greedy.shape) < epsilon, random, greedy)


def td_update(q: jax.Array, visits: jax.Array, states, actions, targets, alpha: float):
    """Average the TD errors of a batch per (node, state, action) cell and step towards them.

    ``q``, ``visits`` (K, S, A); ``states``, ``actions`` (B, K) int; ``targets`` (B, K).
    Returns the updated (q, visits).
    """
    nodes = jnp.broadcast_to(jnp.arange(q.shape[0]), states.shape)
    td = targets - q[nodes, states, actions]
    td_sum = jnp.zeros_like(q).at[nodes, states, actions].add(td)
    count = jnp.zeros_like(q).at[nodes, states, actions].add(1.0)
    step_size = jnp.maximum(alpha, count / jnp.maximum(visits + count, 1.0))  # sample average while young
    return q + step_size * td_sum / jnp.maximum(count, 1.0), visits + count


def behaviour_policy(table: CQLTable, epsilon: jax.Array) -> tuple[Policy, Callable]:
    """Epsilon-greedy cascade of ``table``: (policy, ``node_actions(key, state, scenario) -> (K,)`` its choices).

    The indices are recomputed from the step's policy key, so the shared episode loop needs
    to record nothing but the transition.
    """
    num_actions = table.q.shape[-1]

    def node_actions(key, state, scenario):
        greedy = greedy_actions(table, table.q, table.visits, node_states(table, state, scenario))
        return explore(key, greedy, epsilon, num_actions)

    def act(key, obs, state, scenario):
        return leaf_distribution(table, node_actions(key, state, scenario), scenario.node_mask)

    return act, node_actions


def train_cql(env: AMoDEnv, scenario: Scenario, key: jax.Array, config: CQLConfig = CQLConfig()) -> CQLTable:
    """The Q tables :func:`learn_cql` learns (deterministic in ``key``)."""
    return learn_cql(env, scenario, key, config)[0]


def learn_cql(env: AMoDEnv, scenario: Scenario, key: jax.Array,
              config: CQLConfig = CQLConfig()) -> tuple[CQLTable, jax.Array]:
    """Learn the cascade's Q tables on ``scenario`` from ``config.episodes`` episodes (deterministic in ``key``);
    (table, learning curve: (batches,) mean episode reward of each training batch, exploration included).

    Each batch of ``config.batch`` episodes is played by the shared episode loop
    (:func:`amodjax.core.episode.batch_rollout`) with the epsilon-greedy cascade of the table as
    it stood at the start of the batch; then its transitions update the table step by step, in
    time order, the batch's TD errors of one cell averaged.
    """
    table = empty_table(scenario, config)
    scale = reward_scale(table, scenario)  # (K,): a node's own regions for local credit, else the root's (the city)
    scale = scale if config.credit == "local" else scale[:1]
    baseline_key, key = jax.random.split(key)
    baseline = ed_step_reward(env, scenario, baseline_key, config.batch, step_rewards(env, table, scenario,
                                                                                     config.credit))
    n_batches = -(-config.episodes // config.batch)
    progress = jnp.arange(n_batches) / max(n_batches - 1, 1)
    epsilons = config.epsilon + (config.epsilon_final - config.epsilon) * progress
    batch_keys = jax.vmap(lambda i: jax.random.fold_in(key, i))(jnp.arange(n_batches))
    q, visits, curve = _learn(env, config, table, scenario, scale, baseline, batch_keys, epsilons)
    return table.replace(q=q, visits=visits), curve


@functools.partial(jax.jit, static_argnums=(0, 1))
def _learn(env: AMoDEnv, config: CQLConfig, table: CQLTable, scenario: Scenario, scale, baseline, batch_keys,
           epsilons):
    """:func:`learn_cql`'s compiled part, (q, visits, curve): one compilation per environment, configuration and
    city shape, whatever the key (several training seeds, or cities of one shape, compile once).  The reward
    scale, ED baseline, batch keys and epsilons are computed outside it, as before it was compiled whole; the city's
    arrays are arguments, not constants XLA can fold, so a table may differ from the earlier code's in float32's
    last digits (measured: <= 2.4e-7, benchmarks/RESULTS.md §6)."""
    n_batches = len(epsilons)
    reward_of = step_rewards(env, table, scenario, config.credit)
    last = scenario.steps - 1

    n_val = min(config.validations, n_batches)
    val_every = n_batches // n_val if n_val else n_batches + 1  # batches between validations
    val_keys = episode_keys(VALIDATION_SEED, config.val_episodes)

    def validate(q, visits):
        greedy = cql_policy(table.replace(q=q, visits=visits))
        return batch_rollout(env, greedy, val_keys, scenario)["reward"].sum(-1).mean()

    def batch_step(carry, inputs):
        (q, visits), best = carry
        i, batch_key, epsilon = inputs
        frozen = table.replace(q=q, visits=visits)
        act, node_actions = behaviour_policy(frozen, epsilon)

        def record(tr: Transition):
            return (node_states(table, tr.state, scenario), node_actions(tr.policy_key, tr.state, scenario),
                    reward_of(tr), node_states(table, tr.next_state, scenario), tr.state.t, tr.reward)

        keys = jax.random.split(batch_key, config.batch)
        # (B, T, K) states, actions, rewards, next states; (B, T) steps, env rewards -> step-major for the updates
        recorded = batch_rollout(env, act, keys, scenario, record)
        recorded = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), recorded)

        def learn(tables, step):
            q, visits = tables
            states, actions, reward, next_states, t, _ = step
            known = jnp.where(visits > 0, q, 0.0)[None]
            best_next = jnp.take_along_axis(known, next_states[:, :, None, None], axis=2)[:, :, 0].max(-1)  # (B, K)
            bootstrap = jnp.where(t >= last, 0.0, config.gamma)[:, None]
            targets = (reward - baseline) / scale + bootstrap * best_next
            return td_update(q, visits, states, actions, targets, config.alpha), None

        tables = jax.lax.scan(learn, (q, visits), recorded)[0]
        due = (i + 1) % val_every == 0
        score = jax.lax.cond(due, lambda: validate(*tables), lambda: -jnp.inf)
        better = score > best[0]
        best = jax.tree.map(lambda new, old: jnp.where(better, new, old), (score, tables), best)
        return (tables, best), (recorded[5].sum(0).mean(), score)

    tables = (table.q, table.visits)
    (last_tables, (_, best_tables)), (curve, _) = jax.lax.scan(batch_step, (tables, (-jnp.inf, tables)),
                                                               (jnp.arange(n_batches), batch_keys, epsilons))
    q, visits = best_tables if n_val else last_tables
    return q, visits, curve


def non_ed_share(env: AMoDEnv, table: CQLTable, scenario: Scenario, keys: jax.Array) -> jax.Array:
    """() share of the greedy policy's node decisions, over the states it visits in the episodes of
    ``keys`` (B,), that are not ED's split (offset 0): how far the learned policy is from ED."""
    ed_action = jnp.argmin(jnp.abs(table.offsets))

    def record(tr: Transition):
        return greedy_actions(table, table.q, table.visits, node_states(table, tr.state, scenario)) != ed_action

    return batch_rollout(env, cql_policy(table), keys, scenario, record).mean()


# -- registry ---------------------------------------------------------------------------------

# (scenario, its trained policy): the same policy object again, so its compiled evaluations are reused
_TRAINED: dict[tuple, tuple[Scenario, Policy]] = {}


@policy("cql", argument="EPISODES[:SEED]")
def _cql(context: PolicyContext, arg: str | None) -> Policy:
    """Cascaded tabular Q-learning, trained on the fly; ``cql:EPISODES`` sets the budget, ``cql:EPISODES:SEED``
    the training seed too (default 0)."""
    episodes, _, seed = (arg or "").partition(":")
    config = CQLConfig() if not episodes else CQLConfig(episodes=int(episodes))
    seed = int(seed or 0)
    cache_key = (id(context.scenario), config.episodes, seed, context.env.config)
    cached = _TRAINED.get(cache_key)
    if cached is None or cached[0] is not context.scenario:
        table = train_cql(context.env, context.scenario, fold_in_seed(jax.random.key(TRAINING_SEED), seed),
                          config)
        cached = _TRAINED[cache_key] = (context.scenario, cql_policy(table))
    return cached[1]
