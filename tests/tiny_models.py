"""Hyper-parameters of the tiny models the tests train in seconds."""

TINY = {"width": 32, "heads": 2, "layers": 1, "feedforward": 64, "class_dim": 16, "step_dim": 16}
TINY_CVAE = {
    "width": 32,
    "heads": 2,
    "layers": 1,
    "feedforward": 64,
    "class_dim": 16,
    "latent_dim": 4,
    "hidden_dim": 32,
}
