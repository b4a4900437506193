"""Runs in the LeRobot venv (imports LeRobot and torch, never scvla): `lerobot-train` itself, with the
delta-timestamp queries of its LeRobotDataset answered from memory.

    python train.py [lerobot-train arguments]        # what `scvla train-lerobot` runs
    python train.py check ROOT REPO_ID               # LeRobot's samples == these, and the time of each (JSON)

Why: LeRobot 0.4.4 reads each sample's history and action chunk column-first, `hf_dataset[key][indices]`, through
the dataset's custom torch transform, one Arrow lookup and format per queried row (a known slow path:
huggingface/lerobot#2549). Measured here (StackCube, 100 demos, DP at batch 32,
beside two other trainings): 0.41 s of data loading per step against 0.31 s of update. A state-only dataset is a
few MB, so each non-video column is read into one tensor on first use and a query is an index into it. Policy,
processors, optimiser, schedule, checkpoints and `--resume` stay lerobot-train's own, and a sample is the same
tensors as LeRobot's (`tests/test_lerobot_export.py` compares them).
"""

import sys

import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

PATCHED = "_query_hf_dataset"  # LeRobot 0.4.4's per-sample query; scripts/setup_lerobot_env.sh pins that release


def _column(ds: LeRobotDataset, key: str) -> torch.Tensor:
    """Column `key` of the dataset's frames (in hf_dataset order) as one tensor, read on first use."""
    cache = ds.__dict__.setdefault("_scvla_columns", {})
    if key not in cache:
        cache[key] = ds.hf_dataset.with_format("torch", columns=[key])[:][key]  # [key] alone is a lazy Column
    return cache[key]


def query_from_memory(self: LeRobotDataset, query_indices: dict[str, list[int]]) -> dict[str, torch.Tensor]:
    """LeRobotDataset._query_hf_dataset, answered from the in-memory columns (video keys are decoded elsewhere)."""
    out = {}
    for key, q_idx in query_indices.items():
        if key in self.meta.video_keys:
            continue
        rel = q_idx if self._absolute_to_relative_idx is None else [self._absolute_to_relative_idx[i] for i in q_idx]
        out[key] = _column(self, key)[rel]
    return out


def install() -> None:
    if not callable(getattr(LeRobotDataset, PATCHED, None)):  # another LeRobot: fail loudly, never run unpatched
        raise SystemExit(f"[scvla] LeRobotDataset.{PATCHED} is gone in this LeRobot: the in-memory query needs "
                         "LeRobot 0.4.4 (re-run `make lerobot-env`)")
    setattr(LeRobotDataset, PATCHED, query_from_memory)


def check(root: str, repo_id: str, n: int = 64) -> dict:
    """Every tensor of `n` samples (DP's history and chunk; the whole dataset, then its second half of episodes, whose
    indices LeRobot maps from absolute to relative) equals LeRobot's own; ms per sample of each."""
    import time

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    fps, keys = meta.fps, [k for k in meta.features if k.startswith("observation.")]
    delta = {**{k: [-1 / fps, 0.0] for k in keys}, "action": [i / fps for i in range(-1, 15)]}
    original, compared, seconds = getattr(LeRobotDataset, PATCHED), 0, {"lerobot": 0.0, "memory": 0.0}
    for episodes in (None, list(range(meta.total_episodes // 2, meta.total_episodes))):
        ds = LeRobotDataset(repo_id, root=root, episodes=episodes, delta_timestamps=delta)
        idx = torch.randint(0, len(ds), (n,), generator=torch.Generator().manual_seed(0)).tolist()
        got = {}
        for name, query in (("lerobot", original), ("memory", query_from_memory)):
            setattr(LeRobotDataset, PATCHED, query)
            ds[0]  # the in-memory columns are read here, outside the timing
            t0 = time.perf_counter()
            got[name] = [ds[i] for i in idx]
            seconds[name] += time.perf_counter() - t0
        setattr(LeRobotDataset, PATCHED, original)
        for a, b in zip(got["lerobot"], got["memory"]):
            if a.keys() != b.keys():
                raise SystemExit(f"[scvla] sample keys differ: {sorted(a)} vs {sorted(b)}")
            for k, v in a.items():
                same = (torch.equal(v, b[k]) and v.dtype == b[k].dtype) if isinstance(v, torch.Tensor) else v == b[k]
                if not same:
                    raise SystemExit(f"[scvla] sample {k} differs from LeRobot's")
            compared += 1
    return dict(equal=True, samples=compared, **{f"ms_{k}": round(1e3 * v / compared, 3) for k, v in seconds.items()})


if __name__ == "__main__":
    if sys.argv[1:2] == ["check"]:
        import json

        print(json.dumps(check(*sys.argv[2:4])))
        sys.exit(0)
    install()
    from lerobot.scripts.lerobot_train import main

    sys.argv[0] = "lerobot-train"
    sys.exit(main())
