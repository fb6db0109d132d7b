"""A batched engine for TransfusorCutIn-v0: N episodes in lockstep, vehicles as numpy arrays.

``engine.BatchedCutInEngine`` steps them; the rest is one piece of highway-env's (or the
project's) per-vehicle code each, in arrays: geometry (lanes), state (the arrays, and loading an
episode from the per-episode env), control (controllers, IDM), kinematics (the bicycle model),
collision, measure (the cut-in's measures), observation (Kinematics) and drivers (the reference
drivers). TransfusorHighwayFast-v0's traffic (IDM/MOBIL and Transfusor-driven vehicles) is
``highway.BatchedHighwayEngine`` (MOBIL in traffic.py), and the training mixture
TransfusorCutInMix-v0 is ``mixture.BatchedCutInMixEngine`` with its vector envs
``BatchedCutInMixVectorEnv`` (Gymnasium) and ``BatchedCutInMixVecEnv`` (SB3).
"""

from transfusor_env.envs.batched.engine import BatchedCutInEngine

__all__ = ["BatchedCutInEngine"]
