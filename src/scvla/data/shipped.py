"""The demonstration sets this repository ships (`datasets/<task>/`): one fixed set per task, on any machine.

Motion planning is a pure function of (task, seed, settings) on one machine but not across CPUs: another machine
with the same packages made the same seeds with other last float bits, and PlaceSphere's planner kept 5 other
seeds (`results/demos/cross_machine.json`). Rows trained on different bytes cannot be paired or pooled, so a
table made over several machines needs one set of bytes: `scvla demos` installs the shipped set wherever it holds
what was asked for (state observations, seeds from 0, at most the shipped number of demos) and plans only otherwise,
or with `--plan`. Fewer demos than shipped are the set's first N: what planning N gives where the set was planned
(a set is the first N successful seeds), so `--num 2` in the tests and `--num 40` in the main job are the same
bytes on every machine. The shipped set is verified against its manifest's content hash when installed.

    datasets/<task>/trajectories.h5.xz  the demos as `scvla demos` wrote them where they were planned, xz-compressed
                                        (2-3 MB per task instead of 4-6; the content hash does not see the bytes)
    datasets/<task>/manifest.json       that run's manifest (command, versions, planner stats, demo_hash)
"""

from __future__ import annotations

import json
import lzma
import os
import shutil
import sys
import tempfile
from pathlib import Path

import h5py

from scvla.data.format import MANIFEST_FILE, TRAJ_FILE, DemoHasher, load_dataset_episodes, write_episode
from scvla.errors import ScvlaError, environment_fault, is_environment_fault
from scvla.io import write_json_atomic

SHIPPED_ROOT = Path(__file__).resolve().parents[3] / "datasets"
"""The repository's `datasets/` (absent in an installed wheel: then every set is planned)."""
PACKED = TRAJ_FILE + ".xz"
SHIPPED_KEY = "shipped_from"
"""The manifest entry that marks an installed set (a path relative to the repository)."""


def shipped_folder(task: str, num: int, obs: str, seed_start: int, root: Path | None = None) -> Path | None:
    """The shipped set that holds this request (its first `num` demos), or None (state observations only)."""
    src = (root or SHIPPED_ROOT) / task
    if obs != "state" or seed_start != 0 or not (src / MANIFEST_FILE).exists():
        return None
    try:
        manifest = json.loads((src / MANIFEST_FILE).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ScvlaError(f"{src / MANIFEST_FILE} is unreadable ({e}): restore it with `git checkout datasets/`, "
                         "or make the demos here with `scvla demos --plan`") from None
    return src if 1 <= num <= manifest.get("num_episodes", 0) else None


def shipped_hash(tasks: list[str], root: Path | None = None) -> str | None:
    """The demo hash a policy trained on the shipped sets of `tasks` records ('+'-joined); None: one is not shipped."""
    hashes = []
    for t in tasks:
        try:
            hashes.append(json.loads(((root or SHIPPED_ROOT) / t / MANIFEST_FILE).read_text()).get("demo_hash"))
        except (OSError, json.JSONDecodeError, UnicodeDecodeError):
            return None
    return "+".join(hashes) if hashes and all(hashes) else None


def verified_hash(folder: Path) -> str:
    """The content hash of a finished set, checked against the one its manifest records."""
    manifest, episodes = load_dataset_episodes(folder)
    hasher = DemoHasher()
    for ep in episodes:
        hasher.update(ep)
    if hasher.hexdigest() != manifest.get("demo_hash"):
        raise ScvlaError(f"{folder / TRAJ_FILE} hashes to {hasher.hexdigest()}, not the {manifest.get('demo_hash')} "
                         "its manifest records: restore it with `git checkout datasets/`, or plan the demos here "
                         "with `scvla demos --plan`")
    return hasher.hexdigest()


def install_shipped(src: Path, folder: Path, num: int | None = None) -> Path:
    """Unpack a shipped set, or its first `num` demos, into `folder`, verified before it lands there (the manifest
    is written last); returns `folder`. A folder that already holds this set is left as it is, so re-running
    `scvla demos` is free."""
    shipped = json.loads((src / MANIFEST_FILE).read_text())
    num = shipped["num_episodes"] if num is None else num
    whole = num == shipped["num_episodes"]
    try:
        here = json.loads((folder / MANIFEST_FILE).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        here = None
    if here is not None and (folder / TRAJ_FILE).exists() and (
            here.get("demo_hash") == shipped["demo_hash"] if whole else
            (here.get("subset_of") or {}).get("demo_hash") == shipped["demo_hash"] and here.get("num_episodes") == num):
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".shipped-", dir=folder) as tmp:  # same filesystem: one rename
        staged = Path(tmp)
        try:
            with lzma.open(src / PACKED) as f, open(staged / TRAJ_FILE, "wb") as out:
                shutil.copyfileobj(f, out)
            shutil.copyfile(src / MANIFEST_FILE, staged / MANIFEST_FILE)
            demo_hash = verified_hash(staged)  # the whole set first: a subset of a tampered set is refused too
            manifest = shipped if whole else _first(staged, shipped, num)
            if not whole:
                demo_hash = manifest["demo_hash"]
        except (OSError, lzma.LZMAError) as e:
            if is_environment_fault(e):  # a full disk while unpacking: the shipped file is fine
                raise environment_fault(e, folder / TRAJ_FILE) from e
            raise ScvlaError(f"{src / PACKED} is unreadable ({e}): restore it with `git checkout datasets/`, or plan "
                             "the demos here with `scvla demos --plan`") from None
        os.replace(staged / TRAJ_FILE, folder / TRAJ_FILE)
    try:
        where = str(src.relative_to(SHIPPED_ROOT.parent))
    except ValueError:
        where = f"datasets/{src.name}"
    write_json_atomic(folder / MANIFEST_FILE, {**manifest, SHIPPED_KEY: where})
    what = (f"the shipped set {demo_hash}" if whole else
            f"the first {num} demos of the shipped set {shipped['demo_hash']}, {demo_hash}")
    print(f"[demos] {shipped['task']}: installed {what} ({where}, {num} demos); `--plan` plans them on this machine "
          "instead", file=sys.stderr)
    return folder


def _first(staged: Path, shipped: dict, num: int) -> dict:
    """Cut the staged whole set down to its first `num` episodes in place; returns the manifest of that subset.

    Every seed up to the last one kept was tried where the set was planned (seeds are tried in order), so the
    subset's `attempts` is that seed + 1; how many of those the planner solved is not recorded per seed (None)."""
    _, episodes = load_dataset_episodes(staged)
    keep, hasher = episodes[:num], DemoHasher()
    part = staged / (TRAJ_FILE + ".part")
    with h5py.File(part, "w") as f:
        for i, ep in enumerate(keep):
            write_episode(f.create_group(f"traj_{i}"), ep)
            hasher.update(ep)
    os.replace(part, staged / TRAJ_FILE)
    lengths = [ep.length for ep in keep]
    return {**shipped, "num_episodes": num, "demo_hash": hasher.hexdigest(), "mean_length": sum(lengths) / num,
            "stats": dict(attempts=keep[-1].seed + 1, planner_successes=None, replay_successes=num,
                          planner_success_rate=None, replay_success_rate=None),
            "config": {**shipped["config"], "num": num}, "episodes": shipped["episodes"][:num],
            "subset_of": {"num_episodes": shipped["num_episodes"], "demo_hash": shipped["demo_hash"]}}


def planned_note(folder: Path, src: Path) -> str | None:
    """One line when a folder holds demos planned here that are not the shipped set of the same request."""
    try:
        here = json.loads((folder / MANIFEST_FILE).read_text()).get("demo_hash")
        shipped = json.loads((src / MANIFEST_FILE).read_text()).get("demo_hash")
    except (OSError, json.JSONDecodeError, UnicodeDecodeError, AttributeError):
        return None
    if here and shipped and here != shipped:
        return (f"[demos] {folder} holds demos planned on this machine ({here}), not the shipped set ({shipped}) "
                "the committed results train on: delete the folder to install the shipped set")
    return None
