"""Mean guidance cosine by step within a base chunk, for each guidance geometry (development seeds, no training).

Stage II rewards a step's TCP move by its cosine with the chunk's imagined goal P_goal = the TCP at planning +
R ds_hat: the position the delta-state head imagines `ds_horizon` (5) steps after the plan, fixed for the chunk.
This prints, for the base's OWN actions, that cosine at each step k of an execution period under each
`--guide-origin` (`scvla.train.residual.guidance_of`), to show what steps past the imagination horizon are
rewarded for (a geometry under which following the plan scores below 0 punishes the base's own motion).
    PYTHONPATH=src .venv/bin/python scripts/dev_guide_phase.py TASK BASE_CHECKPOINT EPISODES [EXECUTE]
"""

import sys

import numpy as np

from scvla.envs.factory import EnvConfig, ScvlaEnv
from scvla.policies.loading import load_policy
from scvla.seeds import DEV_SEED_START
from scvla.train.residual import GUIDE_ORIGINS, chunk_goal, guidance_of


def main(task: str, ckpt: str, episodes: int, execute: int = 8) -> None:
    env, policy = ScvlaEnv(EnvConfig(task=task)), load_policy(ckpt, task)
    cos = {kind: {k: [] for k in range(execute)} for kind in GUIDE_ORIGINS}
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=DEV_SEED_START + ep)
            policy.reseed(DEV_SEED_START + ep)
            done, t = False, 0
            while not done and t < 200:
                chunk = policy.infer_batch([obs])
                goal = chunk_goal(obs, np.asarray(chunk.delta_state[0]), local_frame=True)
                for k in range(execute):
                    p0 = obs["tcp_pose"][:3].astype(np.float64)
                    obs, _, term, trunc, _ = env.step(chunk.actions[0][k])
                    t += 1
                    for kind in GUIDE_ORIGINS:  # the training loop's own reward: 0 where a vector is too short
                        r = guidance_of(kind, p0[None], obs["tcp_pose"][None, :3].astype(np.float64), [goal])
                        cos[kind][k].append(float(r[0]))
                    if term or trunc:
                        done = True
                        break
    finally:
        env.close()
    for kind, by_step in cos.items():
        print(f"{task} {kind:8s}", " ".join(f"k{k + 1}:{np.mean(v):+.2f}" for k, v in by_step.items()),
              f"(n={len(by_step[0])} chunks)")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), *(int(x) for x in sys.argv[4:5]))
