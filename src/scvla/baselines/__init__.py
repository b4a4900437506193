"""Baselines from other libraries (LeRobot's Diffusion Policy and ACT), reached through a process boundary.

LeRobot 0.4.4 (the last release for Python 3.11) pins torch < 2.11; scvla pins torch 2.13.0. LeRobot
therefore lives in its own venv (`make lerobot-env`, scripts/setup_lerobot_env.sh), and the scripts in
`lerobot_side/` run there: they import LeRobot and numpy only, never scvla. Data crosses the boundary as
.npz files and JSON.
"""
