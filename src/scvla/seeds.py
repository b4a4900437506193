"""The seed ranges, defined once: which seeds make data, which choose recipes, which report results.

    demonstrations            0 ..   999,999  (`scvla demos`, tried in order)
    test (final rows only) 1,000,000 .. 1,999,999  (`scvla eval`'s default; `results/` tables)
    RL training episodes   2,000,000 .. 2,999,999  (Stage II collection, 100,000 per RL seed)
    development            3,000,000 .. 3,999,999  (every choice of recipe, step count or variant,
                                                    Stage II's periodic evaluation, learning curves)
"""

from __future__ import annotations

DEMO_SEED_START = 0
TEST_SEED_START = 1_000_000
RL_TRAIN_SEED_START = 2_000_000
RL_SEEDS_PER_RUN = 100_000
DEV_SEED_START = 3_000_000
_END = 4_000_000


def seed_range(seed: int) -> str:
    """'demo', 'test', 'rl-train', 'dev' or 'other' for an episode seed."""
    for name, lo, hi in (("demo", DEMO_SEED_START, TEST_SEED_START), ("test", TEST_SEED_START, RL_TRAIN_SEED_START),
                         ("rl-train", RL_TRAIN_SEED_START, DEV_SEED_START), ("dev", DEV_SEED_START, _END)):
        if lo <= seed < hi:
            return name
    return "other"
