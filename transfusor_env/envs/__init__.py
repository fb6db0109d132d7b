"""highway-env environments with Transfusor-driven lane changes."""

from transfusor_env.envs.transfusor_highway import TransfusorHighwayEnv, TransfusorHighwayFastEnv

__all__ = ["TransfusorHighwayEnv", "TransfusorHighwayFastEnv"]
