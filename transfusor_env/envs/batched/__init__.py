"""A batched engine for TransfusorCutIn-v0: N episodes in lockstep, vehicles as numpy arrays.

``engine.BatchedCutInEngine`` steps them; the rest is one piece of highway-env's (or the
project's) per-vehicle code each, in arrays: geometry (lanes), state (the arrays, and loading an
episode from the per-episode env), control (controllers, IDM), kinematics (the bicycle model),
collision, measure (the cut-in's measures), observation (Kinematics) and drivers (the reference
drivers).
"""

from transfusor_env.envs.batched.engine import BatchedCutInEngine

__all__ = ["BatchedCutInEngine"]
