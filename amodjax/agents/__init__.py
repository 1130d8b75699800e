"""Learning agents: actor-critic networks (GCN, MLP, CNN), the masked Dirichlet policy, A2C, checkpoints."""
