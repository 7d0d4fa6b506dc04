"""Batched integration over devices: the sharded per-impact kernel, queues and lanes."""
