"""Policies: one batched contract (`Policy`) and one wrapper that executes its chunks (`ChunkExecutor`)."""

from scvla.policies.base import SPI_EXECUTE, ChunkExecutor, Chunks, Policy, PolicyInfo

__all__ = ["SPI_EXECUTE", "ChunkExecutor", "Chunks", "Policy", "PolicyInfo"]
