"""Policies: one small interface (`Policy`) that the evaluation harness drives."""

from scvla.policies.base import ChunkedPolicy, Policy

__all__ = ["ChunkedPolicy", "Policy"]
