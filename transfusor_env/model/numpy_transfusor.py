"""The Transfusor denoiser in numpy, float32: the torch network's forward pass without torch.

The same network as :class:`~transfusor_env.model.transfusor.Transfusor` (post-norm Transformer
blocks with ReLU feed-forward, dropout 0), built from its state dict (the safetensors names) and
its :class:`~transfusor_env.model.configs.TransfusorConfig`. Like the torch one it knows nothing
of noise schedules.

The condition (class, diffusion step, speed) enters the network only through the
condition-induced layers' gates and biases, which are linear in it. So all of them are one
matmul of the condition, split in two terms that a sampler computes apart: the class and speed
term once per sampling call (:meth:`NumpyTransfusor.condition_terms`) and the step term once per
timestep (:meth:`NumpyTransfusor.step_terms`); each model call then adds the two
(:meth:`NumpyTransfusor.denoise`). At small batches numpy's per-operation overhead is what
counts, so the forward pass is few operations: one fused q/k/v matmul per block, the attention
scale folded into the q weights, the matmuls on (batch * tokens, width) rows.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from transfusor_env.model.configs import TransfusorConfig

LAYER_NORM_EPS = 1e-5  # torch.nn.TransformerEncoderLayer's default
EXP_SAFE = 80.0  # float32 exp overflows above 88.7
FUSED = ("fusion", "reduce1", "reduce2")  # the condition-induced layers, input to output


def parameter_shapes(config: TransfusorConfig) -> dict[str, tuple[int, ...]]:
    """The names and shapes of the torch denoiser's state dict for a config (what a checkpoint holds).

    :param config: hyper-parameters
    """
    width, condition_dim = config.width, config.class_dim + config.step_dim + config.speed_dim
    shapes: dict[str, tuple[int, ...]] = {
        "class_embedding.weight": (config.num_classes + 1, config.class_dim)
    }
    embeddings = [("step_embedding.mlp", config.step_dim, config.step_dim)]
    if config.speed_conditioned:
        embeddings.append(("speed_embedding", 1, config.speed_dim))
    for prefix, inputs, dim in embeddings:
        shapes |= {f"{prefix}.0.weight": (dim, inputs), f"{prefix}.0.bias": (dim,)}
        shapes |= {f"{prefix}.2.weight": (dim, dim), f"{prefix}.2.bias": (dim,)}
    shapes |= {"input_layer.weight": (width, config.channels), "input_layer.bias": (width,)}
    sizes = {
        "fusion": (width, width),
        "reduce1": (width, width // 2),
        "reduce2": (width // 2, config.channels),
    }
    for name, (inputs, outputs) in sizes.items():
        gate_inputs = condition_dim if config.gate == "condition" else inputs
        for part, part_inputs in (
            ("layer", inputs),
            ("gate_layer", gate_inputs),
            ("condition_bias", condition_dim),
        ):
            shapes |= {f"{name}.{part}.weight": (outputs, part_inputs), f"{name}.{part}.bias": (outputs,)}
    for i in range(config.layers):
        block = f"transformer.layers.{i}"
        shapes |= {
            f"{block}.self_attn.in_proj_weight": (3 * width, width),
            f"{block}.self_attn.in_proj_bias": (3 * width,),
            f"{block}.self_attn.out_proj.weight": (width, width),
            f"{block}.self_attn.out_proj.bias": (width,),
            f"{block}.linear1.weight": (config.feedforward, width),
            f"{block}.linear1.bias": (config.feedforward,),
            f"{block}.linear2.weight": (width, config.feedforward),
            f"{block}.linear2.bias": (width,),
        }
        for norm in ("norm1", "norm2"):
            shapes |= {f"{block}.{norm}.weight": (width,), f"{block}.{norm}.bias": (width,)}
    return shapes


def sinusoidal_features(values: np.ndarray, dim: int, max_period: float = 10000.0) -> np.ndarray:
    """(n, dim) float32 sin/cos features of (n,) values, as the torch layers compute them.

    :param values: (n,) steps, positions or speeds
    :param dim: even feature size
    :param max_period: longest wavelength
    """
    half = dim // 2
    frequencies = np.exp(
        np.float32(-math.log(max_period)) * np.arange(half, dtype=np.float32) / np.float32(half)
    )
    angles = np.asarray(values, dtype=np.float32)[:, None] * frequencies[None, :]
    return np.concatenate([np.sin(angles), np.cos(angles)], axis=-1)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    # The tanh form cannot overflow, unlike 1 / (1 + exp(-x)) for x < -88 in float32.
    return np.float32(0.5) * (np.tanh(np.float32(0.5) * x) + np.float32(1.0))


def _silu(x: np.ndarray) -> np.ndarray:
    return x * _sigmoid(x)


def _layer_norm(h: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """Layer norm of (rows, width), in place: ``h`` is a temporary of the caller's."""
    scale = np.float32(1.0 / h.shape[-1])
    mean = np.add.reduce(h, axis=-1, keepdims=True)
    mean *= scale
    h -= mean
    variance = np.add.reduce(np.square(h), axis=-1, keepdims=True)
    variance *= scale
    variance += np.float32(LAYER_NORM_EPS)
    h /= np.sqrt(variance, out=variance)
    h *= weight
    h += bias
    return h


def _softmax(scores: np.ndarray) -> np.ndarray:
    """Softmax over the last axis, in place.

    Without subtracting each row's maximum first, which on the 15-wide rows costs as much as the
    exponential: that changes no result unless a row would overflow (the whole array's maximum,
    a cheap reduction, says so) or underflow (its sum says so), and then it is done.
    """
    if scores.max() < EXP_SAFE:
        exponentials = np.exp(scores)
        totals = np.add.reduce(exponentials, axis=-1, keepdims=True)
        if totals.min() >= np.float32(1e-30):
            exponentials /= totals
            return exponentials
    scores -= scores.max(axis=-1, keepdims=True)
    exponentials = np.exp(scores, out=scores)
    exponentials /= np.add.reduce(exponentials, axis=-1, keepdims=True)
    return exponentials


class NumpyTransfusor:
    """The denoiser epsilon_theta(x_k, k, c [, speed]) in numpy.

    :param config: hyper-parameters
    :param state: the torch denoiser's state dict as arrays, with the names and shapes
        :func:`parameter_shapes` lists (the checkpoint loader checks them)
    """

    def __init__(self, config: TransfusorConfig, state: Mapping[str, np.ndarray]) -> None:
        self.config = config
        self.null_class = config.num_classes

        def weight(name: str) -> np.ndarray:
            return np.asarray(state[name], dtype=np.float32)

        def linear(name: str) -> tuple[np.ndarray, np.ndarray]:
            # (inputs, outputs) so that rows @ w, contiguous for BLAS
            return np.ascontiguousarray(weight(f"{name}.weight").T), weight(f"{name}.bias")

        self._class_table = weight("class_embedding.weight")
        self._step_mlp = (linear("step_embedding.mlp.0"), linear("step_embedding.mlp.2"))
        self._speed_mlp = None
        if config.speed_conditioned:
            self._speed_mlp = (linear("speed_embedding.0"), linear("speed_embedding.2"))
        self._input = linear("input_layer")
        self._position = sinusoidal_features(np.arange(config.tokens), config.width)
        # All the condition's linear maps side by side: the gates (condition gate only) first, so
        # that one sigmoid covers them, then the biases. Rows: class, step, speed features.
        self._layers = [linear(f"{name}.layer") for name in FUSED]
        parts = ["condition_bias"] if config.gate == "x" else ["gate_layer", "condition_bias"]
        maps = [linear(f"{name}.{part}") for part in parts for name in FUSED]
        self._gate_x = [linear(f"{name}.gate_layer") for name in FUSED] if config.gate == "x" else None
        condition_weight = np.concatenate([w for w, _ in maps], axis=1)
        self._condition_bias = np.concatenate([b for _, b in maps])
        step_rows = slice(config.class_dim, config.class_dim + config.step_dim)
        self._class_weight = np.ascontiguousarray(condition_weight[: config.class_dim])
        self._step_weight = np.ascontiguousarray(condition_weight[step_rows])
        self._speed_weight = np.ascontiguousarray(condition_weight[step_rows.stop :])
        condition_gate = config.gate == "condition"
        outputs = [w.shape[1] for w, _ in self._layers]
        edges = np.cumsum([0, *outputs, *outputs] if condition_gate else [0, *outputs])
        spans = [slice(int(start), int(stop)) for start, stop in zip(edges[:-1], edges[1:], strict=True)]
        self._gate_spans = spans[: len(FUSED)] if condition_gate else None
        self._gate_width = spans[len(FUSED) - 1].stop if condition_gate else 0
        self._bias_spans = spans[-len(FUSED) :]
        scale = np.ones(3 * config.width, dtype=np.float32)
        scale[: config.width] = 1.0 / math.sqrt(config.width // config.heads)  # q: the 1/sqrt(d) folded in
        self._blocks = []
        for i in range(config.layers):
            block = f"transformer.layers.{i}"
            qkv_weight = weight(f"{block}.self_attn.in_proj_weight").T
            qkv_bias = weight(f"{block}.self_attn.in_proj_bias")
            self._blocks.append(
                (
                    (np.ascontiguousarray(qkv_weight * scale), qkv_bias * scale),
                    linear(f"{block}.self_attn.out_proj"),
                    (weight(f"{block}.norm1.weight"), weight(f"{block}.norm1.bias")),
                    linear(f"{block}.linear1"),
                    linear(f"{block}.linear2"),
                    (weight(f"{block}.norm2.weight"), weight(f"{block}.norm2.bias")),
                )
            )

    @staticmethod
    def _mlp(values: np.ndarray, layers) -> np.ndarray:
        (w1, b1), (w2, b2) = layers
        return _silu(values @ w1 + b1) @ w2 + b2

    def condition_terms(self, class_index: np.ndarray, speed: np.ndarray | None = None) -> np.ndarray:
        """(batch, terms) the class and speed part of the condition-induced layers' gates and biases.

        :param class_index: (batch,) class indices; ``num_classes`` means "no class"
        :param speed: (batch,) normalised initial speed, only for a speed-conditioned model
        """
        terms = self._class_table[np.asarray(class_index)] @ self._class_weight + self._condition_bias
        if self._speed_mlp is not None:
            if speed is None:
                raise ValueError("this denoiser is speed-conditioned: pass the normalised speed")
            speed_features = self._mlp(np.asarray(speed, dtype=np.float32).reshape(-1, 1), self._speed_mlp)
            terms += speed_features @ self._speed_weight
        elif speed is not None:
            raise ValueError("this denoiser is not speed-conditioned: speed must be None")
        return terms

    def step_terms(self, step: np.ndarray) -> np.ndarray:
        """(n, terms) the diffusion steps' part of the gates and biases, to add to :meth:`condition_terms`.

        :param step: (n,) diffusion step indices 0..K-1
        """
        return self._mlp(sinusoidal_features(step, self.config.step_dim), self._step_mlp) @ self._step_weight

    def denoise(self, x: np.ndarray, terms: np.ndarray) -> np.ndarray:
        """Predicted noise, (batch, tokens, channels) float32.

        :param x: (batch, tokens, channels) float32 noisy normalised increments
        :param terms: (batch, terms) condition plus step terms
        """
        batch, tokens, channels = x.shape
        rows = batch * tokens
        gates = None
        if self._gate_spans is not None:
            gates = _sigmoid(terms[:, : self._gate_width])
        h = x.reshape(rows, channels) @ self._input[0]
        h += self._input[1]
        h = self._fuse(0, h, terms, gates, batch)
        h = (h.reshape(batch, tokens, -1) + self._position).reshape(rows, -1)
        heads = self.config.heads
        width = self.config.width
        for (qkv_w, qkv_b), (out_w, out_b), (n1_w, n1_b), (f1_w, f1_b), (f2_w, f2_b), (
            n2_w,
            n2_b,
        ) in self._blocks:
            qkv = h @ qkv_w
            qkv += qkv_b
            q, k, v = qkv.reshape(batch, tokens, 3, heads, width // heads).transpose(2, 0, 3, 1, 4)
            scores = _softmax(q @ k.transpose(0, 1, 3, 2))
            attended = (scores @ v).transpose(0, 2, 1, 3).reshape(rows, width)
            attended = attended @ out_w
            attended += out_b
            attended += h
            h = _layer_norm(attended, n1_w, n1_b)
            hidden = h @ f1_w
            hidden += f1_b
            np.maximum(hidden, 0, out=hidden)
            out = hidden @ f2_w
            out += f2_b
            out += h
            h = _layer_norm(out, n2_w, n2_b)
        h = _silu(self._fuse(1, h, terms, gates, batch))
        return self._fuse(2, h, terms, gates, batch).reshape(batch, tokens, channels)

    def _fuse(self, layer: int, h: np.ndarray, terms: np.ndarray, gates, batch: int) -> np.ndarray:
        """The condition-induced layer ``FUSED[layer]`` on (batch * tokens, in) rows."""
        weight, bias = self._layers[layer]
        out = h @ weight
        out += bias
        out = out.reshape(batch, -1, weight.shape[1])
        if gates is not None:
            out *= gates[:, None, self._gate_spans[layer]]
        else:
            gate_w, gate_b = self._gate_x[layer]
            out *= _sigmoid(h @ gate_w + gate_b).reshape(out.shape)
        out += terms[:, None, self._bias_spans[layer]]
        return out.reshape(-1, weight.shape[1])

    def __call__(
        self, x: np.ndarray, step: np.ndarray, class_index: np.ndarray, speed: np.ndarray | None = None
    ) -> np.ndarray:
        """Predicted noise, same shape as ``x``.

        :param x: (batch, tokens, channels) noisy normalised increments
        :param step: (batch,) diffusion step indices 0..K-1
        :param class_index: (batch,) class indices; ``num_classes`` means "no class"
        :param speed: (batch,) normalised initial speed, only for a speed-conditioned model
        """
        terms = self.condition_terms(class_index, speed) + self.step_terms(step)
        return self.denoise(np.asarray(x, dtype=np.float32), terms)
