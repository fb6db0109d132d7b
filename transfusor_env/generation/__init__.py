"""The generation layer: noise schedules and samplers, checkpoints, sampling, training, distillation.

``schedule`` (noise schedule and sampler updates) and ``diffusion`` (the forward process and the
training loss) know nothing of the network; ``checkpoint`` reads and writes safetensors + JSON;
``sampler`` turns a checkpoint into absolute positions; ``train`` and ``distill`` fit models.
"""
