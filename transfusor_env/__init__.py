"""transfusor-env: controllable human-like lane changes for highway-env."""

from transfusor_env.labels import LABELS, Label

__all__ = ["LABELS", "Label", "TrajectorySampler"]
__version__ = "0.1.0"

ENV_IDS = {
    "TransfusorHighway-v0": "transfusor_env.envs.transfusor_highway:TransfusorHighwayEnv",
    "TransfusorHighwayFast-v0": "transfusor_env.envs.transfusor_highway:TransfusorHighwayFastEnv",
    "TransfusorCutIn-v0": "transfusor_env.envs.cut_in:TransfusorCutInEnv",
    "TransfusorCutInMix-v0": "transfusor_env.envs.cut_in_mixture:TransfusorCutInMixEnv",
}


def register_envs() -> None:
    """Register the environments with gymnasium; calling it again does nothing."""
    from gymnasium.envs.registration import register, registry

    for env_id, entry_point in ENV_IDS.items():
        if env_id not in registry:
            register(id=env_id, entry_point=entry_point)


register_envs()


def __getattr__(name: str):
    # TrajectorySampler needs torch: import it on first use, so `import transfusor_env` stays fast.
    if name == "TrajectorySampler":
        from transfusor_env.generation.sampler import TrajectorySampler

        return TrajectorySampler
    raise AttributeError(f"module 'transfusor_env' has no attribute {name!r}")
