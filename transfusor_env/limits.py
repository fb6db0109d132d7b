"""Bounds on values a user or a file can set, in one place.

The checkpoint loader, the environment's config validation and the command line all take their
limits from here, so that a setting accepted at the door is one the sampler can run. The
diffusion sampler's own step limit is the checkpoint's ``diffusion.num_steps`` (K): see
:func:`transfusor_env.generation.checkpoint.check_sampling`.
"""

from __future__ import annotations

# Classifier-free guidance weight. The paper sweeps 0..3 and the shipped default is 2; far beyond
# that the guided noise estimate leaves the data and, at 1e30, overflows to garbage.
MAX_GUIDANCE = 20.0

# A checkpoint's diffusion steps K (the paper's is 100).
MAX_DIFFUSION_STEPS = 10_000

# Model sizes a checkpoint config may ask for. The shipped models use width 128, 4 layers,
# feedforward 768; these caps keep a tampered config from allocating gigabytes, and the weights
# file's header must agree with the configured shapes before any model is built.
MODEL_SIZE_LIMITS: dict[str, int] = {
    "width": 4096,
    "heads": 64,
    "layers": 64,
    "feedforward": 16_384,
    "class_dim": 4096,
    "step_dim": 4096,
    "speed_dim": 4096,
    "latent_dim": 4096,
    "hidden_dim": 16_384,
}
MAX_MODEL_PARAMETERS = 100_000_000  # 400 MB of float32 weights; the shipped models have about 1-2 M

# SB3 policies: hidden layers and units per layer of ``policy_kwargs["net_arch"]``.
MAX_POLICY_LAYERS = 16
MAX_POLICY_UNITS = 4096

# Trajectories one `transfusor sample` call may ask for (120 bytes each, plus the model's activations).
MAX_SAMPLES = 1_000_000

# The environment's trajectory bank: trajectories sampled at once per (label, speed bin).
MAX_PER_BIN = 1024
