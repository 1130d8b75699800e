"""Evaluation: many episodes of a policy in compiled, vmapped (and sharded) batches; summaries and tables."""
