"""Stable-baselines3 ego policies for highway-env and TransfusorHighway-v0, and their stress test."""
