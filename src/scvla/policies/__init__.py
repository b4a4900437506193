"""Policies: one batched contract (`Policy`) and one wrapper that executes its chunks (`ChunkExecutor`)."""

from scvla.policies.base import ChunkExecutor, Chunks, Policy, PolicyInfo

__all__ = ["ChunkExecutor", "Chunks", "Policy", "PolicyInfo"]
