"""Stage II, online action refinement: residual SAC, replay, rewards and the lambda schedule.

    config.py    SACConfig (Table 8): its schedule, algorithm and reward parts; sac_config_for(task, budget)
    rewards.py   guidance reward, eta(p) schedules, final reward terms
    schedule.py  ResidualSchedule: lambda(step) in three phases
    replay.py    ReplayBuffer, Batch
    sac.py       imagination_obs, combine_action, ResidualActor, TwinQ, SACAgent
"""

from scvla.rl.config import ACT_DIM, OBS_DIM, TABLE8, SACConfig, sac_config_for
from scvla.rl.replay import Batch, ReplayBuffer
from scvla.rl.rewards import (ETA_SCHEDULES, RewardTerms, final_reward, get_eta_schedule, guidance_reward,
                              rotate_to_world)
from scvla.rl.sac import OBS_SLICES, ResidualActor, SACAgent, TwinQ, combine_action, imagination_obs
from scvla.rl.schedule import Phase, ResidualSchedule

__all__ = [
    "ACT_DIM", "OBS_DIM", "OBS_SLICES", "TABLE8", "ETA_SCHEDULES",
    "SACConfig", "sac_config_for",
    "Batch", "ReplayBuffer",
    "RewardTerms", "final_reward", "get_eta_schedule", "guidance_reward", "rotate_to_world",
    "ResidualActor", "SACAgent", "TwinQ", "combine_action", "imagination_obs",
    "Phase", "ResidualSchedule",
]
