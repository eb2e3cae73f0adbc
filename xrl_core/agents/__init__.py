"""Agents: the Agent wrapper and its kinds (PPO/A2C, DQN, SAC, TD3), the restricted agent-zip and
RL Zoo readers, VecNormalize statistics and training checkpoints (npz, no pickles).
"""
