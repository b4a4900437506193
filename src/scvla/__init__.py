"""scvla: Self-Correcting VLA (sparse world imagination + online action refinement) on ManiSkill3."""

__version__ = "0.1.0"
