"""Environments: each env's facts (EnvSpec, registered or derived), the picker's catalog, the
exact-state routes and the replay of a recorded step's state.
"""
