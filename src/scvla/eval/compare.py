"""Rows over training seeds and paired comparisons between methods (what `scvla report` states).

A *row* is one method on one task at one profile, evaluated on the same evaluation seeds
for each of its training seeds. Its interval is a two-level bootstrap (training seeds,
then episodes within each seed), so it holds seed-to-seed spread as well as episode noise.

A *comparison* pairs two rows episode by episode: the same training seed number and the
same evaluation seed (for OAR against its base: the very base checkpoint it refines, on
the same seeds). The difference of success rates gets a paired two-level bootstrap
interval and a p-value from a sign-flip (randomisation) test that swaps A and B within
each pair, the exact test of "A and B are exchangeable on every paired episode". A paper
claim "A beats B" is *reproduced* when the interval lies above 0 and p < 0.05,
*contradicted* when it lies below 0 and p < 0.05, and *not shown* otherwise; a claim about a
method needs at least two paired training seeds (one seed's interval holds no seed-to-seed
spread, so it speaks for that checkpoint only), else it is *not shown* whatever its interval.
Rows trained on different demonstration sets (different demo hashes) are never compared.

*Milestones* (`paired_milestones`): where two policies part ways. Every milestone an evaluation recorded
(`scvla.envs.milestones`, and success), paired episode by episode (same evaluation seed): A's and B's rates, the
pairs A lost (B reached it, A did not) and won, and the exact two-sided McNemar p of the discordant pairs
(`mcnemar_exact`), so a change that leaves success alone but costs an earlier stage shows up
(`scripts/paired_milestones.py`). An exploratory reading: no verdict rule is attached to it.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import comb

import numpy as np

from scvla.eval.stats import wilson_interval

N_BOOT = 10_000
ALPHA = 0.05
MIN_SEEDS = 2  # paired training seeds a verdict other than "not shown" needs


@dataclass(frozen=True)
class SeedResult:
    """One training seed's evaluation: success and length per evaluation seed."""

    train_seed: int
    success: dict[int, bool]
    length: dict[int, int]


def _boot_mean(per_seed: list[np.ndarray], rng: np.random.Generator, n_boot: int) -> np.ndarray:
    """Bootstrap distribution of the mean over seeds of per-seed means (seeds, then episodes, resampled).

    Vectorised: for every replicate b and slot j an episode resample of every seed is drawn (E[b, j, i]),
    and slot j then takes the seed the seed-level resample put there.
    """
    k = len(per_seed)
    seeds = rng.integers(k, size=(n_boot, k))
    means = np.empty((n_boot, k, k))
    for i, x in enumerate(per_seed):
        means[:, :, i] = x[rng.integers(len(x), size=(n_boot, k, len(x)))].mean(-1)
    return means[np.arange(n_boot)[:, None], np.arange(k)[None, :], seeds].mean(1)


def row_stats(seeds: list[SeedResult], rng_seed: int = 0, n_boot: int = N_BOOT) -> dict:
    """Mean success over training seeds with its 95% two-level bootstrap interval, and per-seed values."""
    per_seed = [np.array([float(v) for _, v in sorted(s.success.items())]) for s in seeds]
    if len(per_seed) == 1:  # one seed: the binomial (Wilson) interval, sane at 0 and 1 unlike a bootstrap
        ci = list(wilson_interval(int(per_seed[0].sum()), len(per_seed[0])))
    else:
        boot = _boot_mean(per_seed, np.random.default_rng(rng_seed), n_boot)
        ci = [float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975))]
    lengths = [l for s in seeds for e, l in s.length.items() if s.success[e]]
    return dict(
        seeds=[s.train_seed for s in seeds],
        episodes=int(sum(len(p) for p in per_seed)),
        success_mean=float(np.mean([p.mean() for p in per_seed])),
        success_ci95=ci,
        success_per_seed=[float(p.mean()) for p in per_seed],
        length_mean=float(np.mean(lengths)) if lengths else None,
    )


def _paired_episodes(a: list[SeedResult], b: list[SeedResult], keep=None) -> list[tuple[SeedResult, SeedResult, list[int]]]:
    """Per shared training seed: (A, B, the shared evaluation seeds `keep(A, B, e)` accepts), if any."""
    b_by = {s.train_seed: s for s in b}
    out = []
    for sa in a:
        sb = b_by.get(sa.train_seed)
        if sb is None:
            continue
        common = sorted(e for e in set(sa.success) & set(sb.success) if keep is None or keep(sa, sb, e))
        if common:
            out.append((sa, sb, common))
    return out


def paired_arrays(a: list[SeedResult], b: list[SeedResult]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per shared training seed, A's and B's successes on their shared evaluation seeds."""
    return [(np.array([float(sa.success[e]) for e in common]), np.array([float(sb.success[e]) for e in common]))
            for sa, sb, common in _paired_episodes(a, b)]


def _paired_test(diffs: list[np.ndarray], rng_seed: int, n_boot: int) -> tuple[float, float, float, float, int]:
    """Mean over seeds of per-seed mean differences, its two-level bootstrap 95% interval, and the p-value of a
    sign-flip test (under H0 each pair's difference is as likely to have either sign); also the non-zero pairs."""
    observed = float(np.mean([d.mean() for d in diffs]))
    rng = np.random.default_rng(rng_seed)
    boot = _boot_mean(diffs, rng, n_boot)
    flat = np.concatenate(diffs)
    weights = np.concatenate([np.full(len(d), 1.0 / (len(d) * len(diffs))) for d in diffs])
    nz = flat != 0
    if not nz.any():
        p = 1.0
    else:
        signs = rng.choice([-1.0, 1.0], size=(n_boot, int(nz.sum())))
        null = signs @ (flat[nz] * weights[nz])
        p = float((np.sum(np.abs(null) >= abs(observed) - 1e-12) + 1) / (n_boot + 1))
    return observed, float(np.quantile(boot, 0.025)), float(np.quantile(boot, 0.975)), p, int(nz.sum())


def paired_comparison(a: list[SeedResult], b: list[SeedResult], rng_seed: int = 0, n_boot: int = N_BOOT,
                      min_seeds: int = MIN_SEEDS) -> dict | None:
    """A - B in success rate, paired by (training seed, evaluation seed); None if nothing pairs. `min_seeds=1`
    is for a claim about one checkpoint (a development-seed design choice), not about a method."""
    pairs = paired_arrays(a, b)
    if not pairs:
        return None
    diffs = [xa - xb for xa, xb in pairs]  # per seed, per paired episode: -1, 0 or +1
    observed, lo, hi, p, discordant = _paired_test(diffs, rng_seed, n_boot)
    return dict(diff=observed, ci95=[lo, hi], p_value=p, pairs=int(sum(len(d) for d in diffs)), seeds=len(pairs),
                discordant=discordant, verdict=verdict(lo, hi, p, seeds=len(pairs), min_seeds=min_seeds))


def paired_length(a: list[SeedResult], b: list[SeedResult], rng_seed: int = 0, n_boot: int = N_BOOT) -> dict | None:
    """A - B in completion length on the paired episodes both succeed in (same training seed, same evaluation
    seed): two-level bootstrap interval and sign-flip p, as for success; None if no such episode."""
    both = _paired_episodes(a, b, keep=lambda sa, sb, e: sa.success[e] and sb.success[e])
    if not both:
        return None
    diffs = [np.array([float(sa.length[e] - sb.length[e]) for e in common]) for sa, sb, common in both]
    observed, lo, hi, p, _ = _paired_test(diffs, rng_seed, n_boot)
    return dict(length_diff=observed, length_ci95=[lo, hi], length_p_value=p,
                length_pairs=int(sum(len(d) for d in diffs)))


def verdict(lo: float, hi: float, p: float, seeds: int, min_seeds: int = MIN_SEEDS) -> str:
    """For a claim "A is better than B" (diff = A - B), from `seeds` paired training seeds."""
    if seeds < min_seeds:
        return "not shown"
    if lo > 0 and p < ALPHA:
        return "reproduced"
    if hi < 0 and p < ALPHA:
        return "contradicted"
    return "not shown"


def mcnemar_exact(lost: int, won: int) -> float:
    """Two-sided exact McNemar p: under H0 each discordant pair goes either way with probability 1/2."""
    n = lost + won
    if n == 0:
        return 1.0
    k = min(lost, won)
    return min(1.0, 2 * sum(comb(n, i) for i in range(k + 1)) / 2 ** n)


def milestones_reached(episode: dict) -> dict[str, bool]:
    """An evaluation episode's record -> each milestone it reached (those recorded), and success."""
    return {**{k: bool(v) for k, v in (episode.get("milestones") or {}).items()}, "success": bool(episode["success"])}


def paired_milestones(pairs: list[tuple[dict, dict]]) -> dict[str, dict]:
    """Per milestone, over pairs of evaluation results (A, B) (`scvla eval` JSON, e.g. OAR and the base it refines,
    one pair per base seed) paired by evaluation seed: A's and B's rates, the pairs A lost and won, all pairs, and
    the McNemar p. A milestone counts on the episodes whose both records name it."""
    counts: dict[str, list[int]] = {}  # name -> [A reached, B reached, lost, won, pairs]
    for ra, rb in pairs:
        ea = {e["seed"]: milestones_reached(e) for e in ra["episodes"]}
        eb = {e["seed"]: milestones_reached(e) for e in rb["episodes"]}
        for seed in sorted(set(ea) & set(eb)):
            for name in sorted(ea[seed].keys() & eb[seed].keys()):
                c = counts.setdefault(name, [0, 0, 0, 0, 0])
                xa, xb = ea[seed][name], eb[seed][name]
                c[0] += xa
                c[1] += xb
                c[2] += xb and not xa
                c[3] += xa and not xb
                c[4] += 1
    return {name: dict(a=xa / n, b=xb / n, lost=lost, won=won, pairs=n, p_value=mcnemar_exact(lost, won))
            for name, (xa, xb, lost, won, n) in counts.items()}
