"""Batch keys, in one place (never string literals scattered around)."""

STATE = "observation.state"  # (D,) robot + object state, normalised, zero-padded to the widest task
PROPRIO = "observation.proprio"  # (8,) TCP pose 7 + gripper 1, normalised
RGB = "observation.rgb"  # (V, H, W, 3) uint8
ACTION = "action"  # (H, 7) normalised action chunk
ACTION_MASK = "action_mask"  # (H,) 1 for real steps, 0 for padding past the episode end
PROGRESS = "progress"  # (1,) t / T
DELTA_STATE = "delta_state"  # (7,) normalised local-frame delta-state target
TASK_INDEX = "task_index"  # () index into the dataset's task list
FRAME_INDEX = "frame_index"
EPISODE_INDEX = "episode_index"
