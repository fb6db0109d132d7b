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

# CPU threads of a sampler (config["transfusor"]["sampler"]["threads"]). OpenBLAS caps its own pool
# at its build's maximum (64 here); more threads than cores only oversubscribe them (64 threads on
# 2 cores made 4 samples take 64 s instead of 0.06 s).
MAX_THREADS = 64

# The highway environments' own settings (envs/settings.py: validate_highway_config).
# highway-env's highway is a straight road of this length (RoadNetwork.straight_road_network), with
# a 30 m/s speed limit; an episode must end before its traffic reaches the road's end.
HIGHWAY_ROAD_LENGTH = 10_000.0  # m
HIGHWAY_SPEED_LIMIT = 30.0  # m/s
# s: at the speed limit a 300 s episode covers 9 km of the 10 km road (highway-v0 uses 40 s).
MAX_EPISODE_DURATION = 300.0
MAX_LANES = 10  # per carriageway: the widest motorways have 8-10; highway-v0 uses 4
# One scene's vehicles: highway-env lines them up ahead of the ego about 10-25 m apart (closer with
# more lanes), so 1,000 already reach past the 10 km road; each policy step costs ~1.4 s with 1,000.
MAX_VEHICLES = 1000
# Hz: highway-v0 simulates at 15 Hz, highway-fast-v0 at 5 Hz, the cut-in benchmark at 10 Hz (which
# agrees with 15 Hz, benchmarks/check_cut_in_frequency.py); 200 Hz costs 13x 15 Hz and gains nothing.
MAX_SIMULATION_FREQUENCY = 200.0
# highway-env spaces the initial vehicles by 1 / vehicles_density (1 in highway-v0); at 5 cars start
# bumper to bumper.
MAX_VEHICLES_DENSITY = 5.0

# Physical ranges of highD values (data/highd/read.py), far outside anything a drone records on a
# motorway, so that only corrupt cells are refused: a speed of 100 m/s is 360 km/h; 30 m/s^2 is
# three times a car's emergency braking; no road vehicle is 30 m long or wide; highD's drone sees
# about 420 m of road, and the synthetic corpus's roads are shorter than 10 km.
MAX_HIGHD_SPEED = 100.0  # m/s, |xVelocity|, |yVelocity|, |precedingXVelocity|
MAX_HIGHD_ACCELERATION = 30.0  # m/s^2, |xAcceleration|, |yAcceleration|
MAX_HIGHD_VEHICLE_SIZE = 30.0  # m, width (the extent along x) and height (along y), both > 0
MAX_HIGHD_POSITION = 10_000.0  # m, |x| and |y|
HIGHD_FRAME_RATE_RANGE = (1.0, 1000.0)  # Hz, frameRate (highD records 25)
# m/s an xVelocity may go against its vehicle's drivingDirection: standstill noise in a jam; a
# flipped sign (a car at 30 m/s driving backwards) is corrupt.
MAX_HIGHD_REVERSE_SPEED = 0.5

# A sampled 6 s lane change (15 points 0.4 s apart) a vehicle may follow: no point moves faster
# than this from the one before, in either axis (envs/vehicles.py: check_trajectory).
MAX_TRAJECTORY_SPEED = MAX_HIGHD_SPEED

# The stress test (agents/stress_test.py). Its main job runs 2,100 episodes; every result is kept
# in memory (about 1.5 kB each) until the documents are built, so the total is capped at about
# 300 MB of results, some 55 CPU-hours of episodes. Its grid takes at most this many gaps and
# relative speeds each (the benchmark's has 5), and at most this many policies are compared.
MAX_STRESS_TEST_EPISODES = 200_000  # per cell, of the plain suite, and in all
MAX_STRESS_TEST_GRID_VALUES = 64
MAX_STRESS_TEST_POLICIES = 32
# Episode processes or Ray actors: a cluster may run many; one machine gains nothing from more
# than one per core, and each worker holds a policy, an environment and the sampler's bank.
MAX_STRESS_TEST_WORKERS = 1024
MAX_LOCAL_WORKERS_PER_CORE = 4
# Base seeds: gymnasium refuses negative ones; episode seeds add at most a few million to it.
MAX_SEED = 2**32 - 1

# Checkpoints (generation/checkpoint_files.py): weights and normalisation statistics a trained model
# can have. The shipped models' largest |weight| is 4.1; Adam moves a weight by about the learning
# rate (1e-3) a step, so 250,000 steps (2,500 epochs of the default corpus) reach 250 at most.
MAX_WEIGHT_MAGNITUDE = 1e4
# Normalisation.fit floors the standard deviations at 1e-6 (m per step, m/s), so a smaller one was
# not fitted; at 1e-30 every generated increment collapses onto the mean.
MIN_NORMALISATION_STD = 1e-6
# s between trajectory points (highD's lane changes use 0.4 s): 15 points 10 s apart are no lane change.
MAX_TIME_STEP = 10.0

# SB3 ego training (agents/train.py, agents/train_egos.py). Environment steps one run may ask for:
# the shipped egos train 1e5; 1e9 is years of this machine's time.
MAX_TRAINING_TIMESTEPS = 1_000_000_000
# A run seeds numpy with seed + steps done and its evaluations with seed + 10,000; keeping the
# seed below 2**31 keeps both under numpy's MAX_SEED however long the run.
MAX_TRAINING_SEED = 2**31 - 1
# SubprocVecEnv workers (--n-envs) or train_egos runs at a time (--jobs): processes on one machine.
MAX_TRAINING_PROCESSES = 64
MAX_EVAL_EPISODES = 10_000  # greedy episodes per evaluation
# Transitions a replay buffer or a PPO rollout holds (buffer_size, n_steps, batch_size): SB3's
# default buffer, 200 MB for highway-env's Kinematics observation.
MAX_REPLAY_TRANSITIONS = 1_000_000
# Largest |weight| a policy may hold. Adam moves a weight by about the learning rate (SB3's 5e-4 to
# 1e-3) a gradient step, so even MAX_TRAINING_TIMESTEPS steps stay below it; the shipped egos'
# largest |weight| is 4.3, and 1e6 x 1e6 products stay far from float32's 3.4e38 (1e30 overflows).
MAX_POLICY_WEIGHT = 1e6

# agents.ego_report --bin: environment steps per point of the learning curves (default 5,000); a
# wider bin than any run's steps just draws one point.
MAX_REPORT_BIN_STEPS = 10**9

# A lane-change dataset (data/dataset.py: LaneChangeDataset.load). The speed ratio is
# mean(|v_lat|) / mean(v_lon): highD's lie below 0.2 and a vehicle moving sideways faster than
# forward is no lane change, so 10 is far beyond any; a window (6 s fixed, at most 30 s dynamic at
# 25 Hz) of 5 minutes is corrupt. Points move at most MAX_TRAJECTORY_SPEED between samples.
MAX_SPEED_RATIO = 10.0
MAX_WINDOW_DURATION = 300.0  # s
# m/s: a sampled batch with a step faster than this (10x MAX_TRAJECTORY_SPEED) is a broken checkpoint's
# output, not a model's tail (an untrained tiny model's tails reach 112 m/s), and the sampler refuses
# it; single trajectories beyond MAX_TRAJECTORY_SPEED are refused where a vehicle follows them.
MAX_GENERATED_SPEED = 1000.0

# Naturalistic cut-in exposure (evaluation/exposure.py). Draws one `sample` call may ask for (24 bytes
# each, plus a label): a crude Monte Carlo run of a million episodes takes days on 2 cores. Mixture
# components per label: 400,000 lane changes (Zhao et al.'s corpus) need no more than a few dozen.
MAX_EXPOSURE_SAMPLES = 100_000_000
MAX_EXPOSURE_COMPONENTS = 32

# `transfusor synth --recordings`: highD has 60 recordings; the default corpus builds in about a minute
# per 60 on 2 cores, so 600 is hours of work, and the corpus plan is allocated up front.
MAX_SYNTH_RECORDINGS = 600

# `transfusor figures --dpi`: a 300 dpi figure is print quality; a page of panels at 1200 dpi is
# already hundreds of megabytes of pixels.
MAX_DPI = 1200

# `transfusor train --lr`: the shipped models train at 1e-3; Adam at 1 or above diverges at once.
MAX_LEARNING_RATE = 1.0
