"""scvla: Self-Correcting VLA (sparse world imagination + online action refinement) on ManiSkill3."""

import os

__version__ = "0.1.0"

# OpenMP threads that find no work spin on a core before they sleep. On a machine where another job holds a
# core, two threads of one job then wait on each other's time slices: 2.2-6.7 s per Stage I step instead of
# 0.06-0.08 s. PASSIVE makes idle threads sleep at once, so contention slows a job in proportion. It must be set
# before the OpenMP runtime starts (the first torch import); a user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
