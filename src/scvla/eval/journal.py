"""An evaluation's finished episodes, kept as they come, so an interrupted `scvla eval` resumes where it stopped.

Each episode is a pure function of its seed (`run_episode` reseeds the policy and resets the env from the seed
alone), so the episodes an interrupted run kept are the ones a new run would make: the resumed evaluation writes
the result an uninterrupted one does, episode for episode (its `seconds` add up the sessions'). The journal is
`<out>.partial`, JSON lines: a header with the key of what is evaluated, then one record per finished episode. It
is removed once the result is written. A journal with another key (the checkpoint re-trained or touched, other
execution settings) is started afresh, and a torn last line (a kill inside a write) is dropped.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

from scvla.io import append_jsonl, atomic_path, read_jsonl


def folder_fingerprint(folder: Path) -> list:
    """What identifies a checkpoint's files without reading them: (relative path, size, mtime) of each."""
    folder = Path(folder)
    return sorted([str(p.relative_to(folder)), p.stat().st_size, p.stat().st_mtime_ns]
                  for p in folder.rglob("*") if p.is_file() and not p.name.startswith(".")
                  and not p.name.endswith(".partial"))  # not temporary files, nor a journal kept in it


class EpisodeJournal:
    def __init__(self, out: Path, key: dict):
        self.path = out.with_name(out.name + ".partial")
        self.key = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
        self.prior_seconds = 0.0
        self.t0 = time.time()

    def load(self, seeds: list[int]) -> dict[int, dict]:
        """Records kept for `seeds` by an earlier run of the same evaluation (seed -> record); (re)starts the
        journal with them."""
        rows = read_jsonl(self.path)  # a torn last line is skipped
        kept: dict[int, dict] = {}
        if rows and rows[0] == {"key": self.key}:
            for row in rows[1:]:
                kept[row["record"]["seed"]] = row["record"]
                self.prior_seconds = max(self.prior_seconds, row["seconds"])
        with atomic_path(self.path) as tmp:  # whole: the header, then the records kept
            tmp.write_text("".join(json.dumps(r) + "\n" for r in [
                {"key": self.key}, *({"record": r, "seconds": self.prior_seconds} for r in kept.values())]))
        self.t0 = time.time()
        wanted = set(seeds)
        return {s: r for s, r in kept.items() if s in wanted}

    def seconds(self) -> float:
        """Wall seconds of this evaluation so far, over every session that worked on it."""
        return self.prior_seconds + time.time() - self.t0

    def append(self, rec: dict) -> None:
        append_jsonl(self.path, {"record": rec, "seconds": round(self.seconds(), 1)})

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)
