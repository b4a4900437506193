"""Runs in the LeRobot venv: open-loop action error of a trained LeRobot policy on its own training demos.

    .venv-lerobot/bin/python src/scvla/baselines/lerobot_side/open_loop.py \
        runs/lerobot/PlaceSphere-v1__act__s42/checkpoint/pretrained_model exports/lerobot/PlaceSphere-v1 [EPISODES]

Feeds the first EPISODES (default 3) demos' observations through `select_action`, one per frame (LeRobot's own
queues run, as in closed loop), and prints the mean absolute error per action dimension next to that of always
predicting the dataset's mean action: a policy that has learned anything beats the mean. Tells an undertrained
policy (closed-loop failures because it has not learned) from a broken harness (good open loop, bad closed loop).
"""

import json
import sys

import numpy as np
import torch


def main(pretrained: str, root: str, episodes: int = 3) -> None:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    torch.set_num_threads(1)
    torch.manual_seed(0)  # DP samples its denoising noise: fix it so the numbers repeat
    cfg = PreTrainedConfig.from_pretrained(pretrained)
    cfg.device = "cpu"
    policy = get_policy_class(cfg.type).from_pretrained(pretrained, config=cfg).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=pretrained,
                                         preprocessor_overrides={"device_processor": {"device": "cpu"}})
    info = json.loads(open(f"{root}/meta/info.json").read())
    ds = LeRobotDataset(f"scvla/{root.rstrip('/').split('/')[-1]}", root=root)
    hf = ds.hf_dataset.with_format("numpy")
    ep_index, actions = np.asarray(hf["episode_index"]), np.stack(hf["action"])
    mean = actions.mean(0)
    err, err_mean = [], []
    for e in range(min(episodes, info["total_episodes"])):
        policy.reset()
        for row in np.flatnonzero(ep_index == e):
            frame = hf[int(row)]
            batch = {k: torch.from_numpy(np.asarray(frame[k], np.float32))[None] for k in cfg.input_features}
            batch["task"] = ["demo"]
            with torch.inference_mode():
                a = post(policy.select_action(pre(batch))).reshape(-1).numpy()
            err.append(np.abs(a - frame["action"]))
            err_mean.append(np.abs(mean - frame["action"]))
    out = dict(policy=cfg.type, frames=len(err), mae=[round(float(x), 4) for x in np.mean(err, 0)],
               mae_mean_action=[round(float(x), 4) for x in np.mean(err_mean, 0)],
               ratio=round(float(np.mean(err) / np.mean(err_mean)), 3))
    print(json.dumps(out))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], *(int(a) for a in sys.argv[3:4]))
