"""Training and recording: episodes recorded through the rollout loop (collect), the training
presets, and a run in progress (SB3 callbacks, weights, files).
"""
