"""The training dataset on real demo frames: targets, chunks, masks, normalisation, multi-task."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation as R

from scvla.data import keys
from scvla.data.dataset import STATS_FILE, DatasetConfig, DemoDataset
from scvla.envs.tasks import PAPER_TASK_SPECS

pytestmark = pytest.mark.sim


def scipy_ds(pose_t, g_t, pose_f, g_f):
    rt = R.from_quat([*pose_t[4:], pose_t[3]])
    rf = R.from_quat([*pose_f[4:], pose_f[3]])
    return np.concatenate([rt.inv().apply(pose_f[:3] - pose_t[:3]), (rt.inv() * rf).as_euler("ZYX")[::-1], [g_f - g_t]])


def test_delta_state_target_on_real_frames(place_sphere_demos):
    ds = DemoDataset([place_sphere_demos], DatasetConfig(ds_horizon=5, ds_jitter=0))
    n = ds.normalizer
    for i in range(0, len(ds), 7):
        s = ds[i]
        ei, t = int(s[keys.EPISODE_INDEX]), int(s[keys.FRAME_INDEX])
        ep = ds.episodes[ei]
        tf = min(t + 5, ep.length)
        want = scipy_ds(ep.tcp_pose[t].astype(np.float64), ep.gripper[t], ep.tcp_pose[tf].astype(np.float64), ep.gripper[tf])
        got = n.delta_state.unnormalize(s[keys.DELTA_STATE].numpy())
        np.testing.assert_allclose(got, want, atol=2e-4)
        assert float(s[keys.PROGRESS]) == pytest.approx(t / ep.length)


def test_jitter_picks_one_of_three_futures(place_sphere_demos):
    ds = DemoDataset([place_sphere_demos], DatasetConfig(ds_horizon=5, ds_jitter=1), seed=3)
    ep = ds.episodes[0]
    t = 10
    i = int(np.flatnonzero((ds.index[:, 0] == 0) & (ds.index[:, 1] == t))[0])
    seen = set()
    for _ in range(60):
        got = ds.normalizer.delta_state.unnormalize(ds[i][keys.DELTA_STATE].numpy())
        for k in (4, 5, 6):
            want = scipy_ds(ep.tcp_pose[t].astype(np.float64), ep.gripper[t],
                            ep.tcp_pose[t + k].astype(np.float64), ep.gripper[t + k])
            if np.allclose(got, want, atol=2e-4):
                seen.add(k)
    assert seen == {4, 5, 6}


def test_action_chunk_padding_and_mask_at_episode_end(place_sphere_demos):
    ds = DemoDataset([place_sphere_demos], DatasetConfig(action_horizon=16))
    ep = ds.episodes[0]
    last = int(np.flatnonzero((ds.index[:, 0] == 0) & (ds.index[:, 1] == ep.length - 3))[0])
    s = ds[last]
    mask = s[keys.ACTION_MASK].numpy()
    np.testing.assert_array_equal(mask, [1, 1, 1] + [0] * 13)
    acts = ds.normalizer.action.unnormalize(s[keys.ACTION].numpy())
    np.testing.assert_allclose(acts[:3], ep.actions[-3:], atol=1e-5)
    np.testing.assert_allclose(acts[3:], np.repeat(ep.actions[-1:], 13, 0), atol=1e-5)
    first = ds[int(np.flatnonzero((ds.index[:, 0] == 0) & (ds.index[:, 1] == 0))[0])]
    assert first[keys.ACTION_MASK].sum() == 16 and float(first[keys.PROGRESS]) == 0.0


def test_stats_saved_once_and_reused(place_sphere_demos):
    DemoDataset([place_sphere_demos])
    path = place_sphere_demos / STATS_FILE
    assert path.exists()
    before = path.stat().st_mtime_ns
    ds = DemoDataset([place_sphere_demos])
    assert path.stat().st_mtime_ns == before
    acts = np.concatenate([e.actions for e in ds.episodes])
    np.testing.assert_allclose(ds.normalizer.action.mean, acts.mean(0), atol=1e-5)


def test_multitask_dataset(demo_root):
    folders = [demo_root / t for t in PAPER_TASK_SPECS]
    ds = DemoDataset(folders)
    assert ds.tasks == list(PAPER_TASK_SPECS)
    widths = {t: len(ds.normalizer.state[t].mean) for t in ds.tasks}
    assert ds.normalizer.state_dim == max(widths.values())
    assert len(set(ds.instructions)) == 4
    for ti, task in enumerate(ds.tasks):
        i = int(np.flatnonzero(np.array(ds.episode_task)[ds.index[:, 0]] == ti)[0])
        s = ds[i]
        assert int(s[keys.TASK_INDEX]) == ti
        assert s[keys.STATE].shape == (ds.normalizer.state_dim,)
        assert (s[keys.STATE][widths[task]:] == 0).all()
    all_actions = np.concatenate([e.actions for e in ds.episodes])
    np.testing.assert_allclose(ds.normalizer.action.mean, all_actions.mean(0), atol=1e-5)
    np.testing.assert_allclose(ds.normalizer.action.std, all_actions.std(0), atol=1e-5)


@pytest.mark.parametrize("cfg", [DatasetConfig(), DatasetConfig(state_features="relative", obs_history=3, history_stride=4,
                                                                 ds_jitter=2)], ids=["paper", "relative_hist3"])
def test_batch_equals_stacked_samples(demo_root, cfg):
    """Training gathers batches with `DemoDataset.batch`; it must give what `ds[i]` gives frame by frame (zero-padded
    multi-task states, history frames before the first, padded chunks at the end, the same jitter draws)."""
    folders = [demo_root / t for t in PAPER_TASK_SPECS]
    per_item, batched = DemoDataset(folders, cfg, seed=5), DemoDataset(folders, cfg, seed=5)
    ends = np.flatnonzero(np.diff(per_item.index[:, 0]) != 0)  # the last frame of each episode but the last one
    idx = np.concatenate([[0, len(per_item) - 1], ends, ends + 1,
                          np.random.default_rng(0).integers(len(per_item), size=200)])
    for chunk in np.array_split(idx, 4):
        items = [per_item[int(i)] for i in chunk]
        got = batched.batch(chunk)
        assert got.keys() == items[0].keys()
        for k, v in got.items():
            want = np.stack([it[k].numpy() for it in items])
            assert v.dtype == items[0][k].dtype and v.shape == want.shape, k
            if k == keys.DELTA_STATE:  # batched float32 rotation maths rounds differently
                np.testing.assert_allclose(v.numpy(), want, atol=1e-5, rtol=0)
            else:
                np.testing.assert_array_equal(v.numpy(), want, err_msg=k)
    assert per_item.rng.integers(1 << 30) == batched.rng.integers(1 << 30)  # the same number of draws
