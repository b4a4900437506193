"""Runs in the LeRobot venv (imports LeRobot, torch and numpy, never scvla): a LeRobot policy behind a pipe.

    python policy_server.py PRETRAINED_MODEL_DIR

Loads the policy and its saved pre/post-processors (normalisation) exactly as LeRobot's own evaluation does,
then answers requests on stdin with replies on stdout, one `select_action` per env step, so the policy's own
observation history and action queue (DP: 2 frames in, 8 actions out; ACT: 20 of 50) apply unchanged.

Framing: an 8-byte little-endian length, then an .npz archive (no pickles, so numpy 1 and 2 interoperate).
  request  {"cmd": "reset"}                                -> {"ok": 1}
  request  {"cmd": "seed", "seed"}                         -> {"ok": 1}   (torch's generator, per episode)
  request  {"cmd": "act", "state", "tcp_pose", "gripper", "task"}  -> {"action": (7,), "planned": ()}
Everything LeRobot logs goes to stderr; stdout carries replies only.
"""

import io
import os
import struct
import sys

import numpy as np


def read_msg(stream) -> dict | None:
    head = stream.read(8)
    if len(head) < 8:
        return None  # the client closed the pipe: exit
    (n,) = struct.unpack("<Q", head)
    with np.load(io.BytesIO(stream.read(n)), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def write_msg(stream, **arrays) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    stream.write(struct.pack("<Q", len(data)) + data)
    stream.flush()


def queue_len(policy) -> int:
    """Actions left in the policy's own queue (0: the next select_action plans a new chunk)."""
    if getattr(policy, "_action_queue", None) is not None:  # ACT
        return len(policy._action_queue)
    queues = getattr(policy, "_queues", None)  # Diffusion Policy
    return len(queues["action"]) if queues else 0


def main(pretrained: str) -> None:
    replies = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)  # LeRobot's prints and logs must not corrupt the reply stream
    import torch

    torch.set_num_threads(int(os.environ.get("SCVLA_LEROBOT_THREADS", "1")))
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(pretrained)
    cfg.device = "cpu"
    policy = get_policy_class(cfg.type).from_pretrained(pretrained, config=cfg)
    policy.eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=pretrained,
                                         preprocessor_overrides={"device_processor": {"device": "cpu"}})
    features = set(cfg.input_features)
    width = cfg.input_features["observation.state"].shape[0]  # multi-task policies: zero-padded to the widest task
    write_msg(replies, ready=np.array(1), n_action_steps=np.array(cfg.n_action_steps), type=np.array(cfg.type))
    requests = sys.stdin.buffer
    while (msg := read_msg(requests)) is not None:
        if str(msg["cmd"]) == "reset":
            policy.reset()
            write_msg(replies, ok=np.array(1))
            continue
        if str(msg["cmd"]) == "seed":  # the sampling noise of an episode: a pure function of its seed (DP's draws)
            torch.manual_seed(int(msg["seed"]))
            write_msg(replies, ok=np.array(1))
            continue
        raw = msg["state"].astype(np.float32)
        if raw.shape[0] > width:
            raise SystemExit(f"observation.state has {raw.shape[0]} values but the policy was trained on {width}")
        state = torch.from_numpy(np.pad(raw, (0, width - raw.shape[0])))[None]
        obs = {"observation.state": state, "observation.environment_state": state,
               "observation.tcp_pose": torch.from_numpy(msg["tcp_pose"].astype(np.float32))[None],
               "observation.gripper": torch.from_numpy(msg["gripper"].astype(np.float32)).reshape(1, 1)}
        batch = {k: v for k, v in obs.items() if k in features}
        batch["task"] = [str(msg["task"])]
        planned = queue_len(policy) == 0
        with torch.inference_mode():
            action = post(policy.select_action(pre(batch)))
        write_msg(replies, action=action.reshape(-1).float().numpy(), planned=np.array(planned))


if __name__ == "__main__":
    main(sys.argv[1])
