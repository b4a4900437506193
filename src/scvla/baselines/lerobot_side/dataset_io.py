"""Runs in the LeRobot venv (imports LeRobot and numpy, never scvla).

    python dataset_io.py write EPISODES.npz ROOT REPO_ID FPS    # LeRobot's own writer -> a LeRobotDataset at ROOT
    python dataset_io.py read ROOT REPO_ID OUT.npz               # load it back with LeRobotDataset -> arrays

EPISODES.npz holds, per episode i: state_i (T, D), action_i (T, 7), tcp_pose_i (T, 7), gripper_i (T,),
and `tasks` (one instruction per episode). The last line printed is a JSON summary.
"""

import json
import sys
from pathlib import Path

import numpy as np


def write(npz_path: str, root: str, repo_id: str, fps: str) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    data = np.load(npz_path, allow_pickle=False)
    tasks = [str(t) for t in data["tasks"]]
    d = data["state_0"].shape[1]
    features = {
        "observation.state": {"dtype": "float32", "shape": (d,), "names": None},
        # ACT needs an environment-state (or image) input besides the robot state: the same ManiSkill state vector
        "observation.environment_state": {"dtype": "float32", "shape": (d,), "names": None},
        "observation.tcp_pose": {"dtype": "float32", "shape": (7,), "names": ["x", "y", "z", "qw", "qx", "qy", "qz"]},
        "observation.gripper": {"dtype": "float32", "shape": (1,), "names": ["opening"]},
        "action": {"dtype": "float32", "shape": (7,),
                   "names": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]},
    }
    ds = LeRobotDataset.create(repo_id=repo_id, fps=int(fps), features=features, root=root, robot_type="panda",
                               use_videos=False)
    frames = 0
    for i, task in enumerate(tasks):
        state, action = data[f"state_{i}"], data[f"action_{i}"]
        tcp, grip = data[f"tcp_pose_{i}"], data[f"gripper_{i}"]
        for t in range(len(action)):
            ds.add_frame({"observation.state": state[t], "observation.environment_state": state[t],
                          "observation.tcp_pose": tcp[t], "observation.gripper": grip[t:t + 1],
                          "action": action[t], "task": task})
        ds.save_episode()
        frames += len(action)
    ds.finalize()
    print(json.dumps(dict(episodes=len(tasks), frames=frames, root=root, repo_id=repo_id)))


def read(root: str, repo_id: str, out: str) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id, root=root)
    hf = ds.hf_dataset.with_format("numpy")
    ep_index = np.asarray(hf["episode_index"])
    arrays, tasks = {}, []
    for e in range(ds.meta.total_episodes):
        rows = np.flatnonzero(ep_index == e)
        arrays[f"state_{e}"] = np.stack(hf[rows]["observation.state"]).astype(np.float32)
        arrays[f"action_{e}"] = np.stack(hf[rows]["action"]).astype(np.float32)
        arrays[f"frame_index_{e}"] = np.asarray(hf[rows]["frame_index"])
        tasks.append(ds[int(rows[0])]["task"])
    np.savez(out, tasks=np.array(tasks), **arrays)
    print(json.dumps(dict(episodes=int(ds.meta.total_episodes), frames=int(ds.meta.total_frames), fps=int(ds.fps))))


if __name__ == "__main__":
    cmd, *args = sys.argv[1:]
    {"write": write, "read": read}[cmd](*args)
