"""Mean guidance cosine by step within a base chunk, as Stage II computes it (development seeds, no training).

Stage II rewards cos(TCP motion this step, P_goal - TCP), with P_goal = the TCP at planning + R ds_hat: the
position the delta-state head imagines `ds_horizon` (5) steps after the plan, fixed for the chunk. This prints
that cosine for the base's OWN actions at each step k of an 8-step execution period, to show what steps past
the imagination horizon are rewarded for.
    PYTHONPATH=src .venv/bin/python scripts/dev_guide_phase.py TASK BASE_CHECKPOINT EPISODES [EXECUTE]
"""

import sys

import numpy as np

from scvla.envs.factory import EnvConfig, ScvlaEnv
from scvla.policies.loading import load_policy
from scvla.rl.rewards import guidance_reward
from scvla.seeds import DEV_SEED_START
from scvla.train.residual import chunk_goal


def main(task: str, ckpt: str, episodes: int, execute: int = 8) -> None:
    env, policy = ScvlaEnv(EnvConfig(task=task)), load_policy(ckpt, task)
    cos: dict[int, list[float]] = {k: [] for k in range(execute)}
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
                    # the training loop's own call (guide_origin "step"): 0 where either vector is too short
                    r = guidance_reward(p0[None], obs["tcp_pose"][None, :3], np.zeros((1, 4)), (goal.point - p0)[None],
                                        local_frame=False)
                    cos[k].append(float(r[0]))
                    if term or trunc:
                        done = True
                        break
    finally:
        env.close()
    print(task, " ".join(f"k{k}:{np.mean(v):+.2f}(n={len(v)})" for k, v in cos.items()))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]), *(int(x) for x in sys.argv[4:5]))
