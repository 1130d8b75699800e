"""Why a region whose Dirichlet concentration falls below ~1 destabilises A2C (RESULTS.md §3).

    python experiments/dirichlet_score.py

One region has concentration ``alpha_i`` = softplus(logit) + floor, the other 15 have 100 (total ~1,500,
as in training).  For 20,000 samples of :class:`amodjax.agents.distributions.MaskedDirichlet`, prints
the mean and std of the score ``d log p(a) / d logit_i`` (what one sample feeds the actor's
gradient) and how often the region's sampled share is exactly 0 in float32.
"""

from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp

from amodjax.agents.distributions import MaskedDirichlet

N, SAMPLES = 16, 20_000


def score_stats(alpha_i: float, floor: float) -> tuple[float, float, float]:
    mask = jnp.ones(N, bool)
    y = jnp.float32(alpha_i - floor)
    logit = y + jnp.log(-jnp.expm1(-y))  # softplus^-1, stable for large y

    def concentration(logit):
        return jnp.concatenate([jax.nn.softplus(logit)[None] + floor, jnp.full(N - 1, 100.0)])

    x = MaskedDirichlet(concentration(logit), mask).sample(seed=jax.random.key(0), sample_shape=(SAMPLES,))
    score = jax.vmap(jax.grad(lambda l, a: MaskedDirichlet(concentration(l), mask).log_prob(a)), (None, 0))(logit, x)
    return float(score.mean()), float(score.std()), float((x[:, 0] == 0).mean())


def main() -> None:
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
    print("| floor | alpha_i | mean score | std score | P(share == 0) |\n|---|---|---|---|---|")
    for floor, alphas in ((0.0, (100, 10, 3, 1, 0.3, 0.1, 0.03, 0.01, 1e-3)), (1.0, (100, 10, 3, 1.5, 1.01))):
        for a in alphas:
            m, s, zero = score_stats(a, floor)
            print(f"| {floor:g} | {a:g} | {m:+.3f} | {s:.3f} | {zero:.3f} |")


if __name__ == "__main__":
    main()
