"""GGNN weights on disk: one safetensors file holding tensors and the architecture.

Tensor names and shapes are documented in docs/model-format.md. Everything uses
the row-vector convention: a per-node signal is a row, a linear map is stored
(in × out), and a graph-filter tap H_k maps y_i = Σ_k (S^k x)_i H_k.
This module needs NumPy and safetensors only, never torch.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError
from safetensors import SafetensorError, safe_open
from safetensors.numpy import save_file

from swarm_runtime.files import atomic_path
from swarm_runtime.model.config import ModelConfig

FORMAT_NAME = "swarm-runtime-ggnn"
FORMAT_VERSION = 1

GATE_FILTERS = ("A", "B", "A_hat", "B_hat", "A_tilde", "B_tilde")
GATE_BIASES = ("b", "b_hat", "b_tilde")


class ModelFileError(ValueError):
    """A file is not a readable swarm_runtime GGNN model."""


def expected_shapes(config: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Name → shape of every tensor a model with this architecture must hold."""
    shapes: dict[str, tuple[int, ...]] = {}
    if config.input_scaling:
        shapes["input.shift"] = (config.input_features,)
        shapes["input.scale"] = (config.input_features,)
    widths = [config.input_features, *config.encoder_hidden, config.encoder_output]
    for j, (fan_in, fan_out) in enumerate(pairwise(widths)):
        shapes[f"encoder.{j}.weight"] = (fan_in, fan_out)
        shapes[f"encoder.{j}.bias"] = (fan_out,)
    k1 = config.taps + 1
    for i, features in enumerate(config.ggnn_features):
        g = config.layer_input_features(i)
        for name in GATE_FILTERS:
            fan_in = features if name.startswith("A") else g
            shapes[f"ggnn.{i}.{name}"] = (k1, fan_in, features)
        for name in GATE_BIASES:
            shapes[f"ggnn.{i}.{name}"] = (features,)
    shapes["output.Y"] = (k1, config.ggnn_features[-1], config.output_filter_features)
    shapes["output.b_y"] = (config.output_filter_features,)
    widths = [config.output_filter_features, *config.readout_hidden, config.output_features]
    for j, (fan_in, fan_out) in enumerate(pairwise(widths)):
        shapes[f"readout.{j}.weight"] = (fan_in, fan_out)
        shapes[f"readout.{j}.bias"] = (fan_out,)
    return shapes


@dataclass(frozen=True)
class ModelWeights:
    """A complete model: architecture plus named float64 NumPy tensors."""

    config: ModelConfig
    tensors: dict[str, NDArray[np.float64]]
    extra_metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        shapes = expected_shapes(self.config)
        missing = sorted(set(shapes) - set(self.tensors))
        unexpected = sorted(set(self.tensors) - set(shapes))
        if missing or unexpected:
            raise ModelFileError(
                f"tensor names do not match the architecture: missing {missing}, unexpected {unexpected}"
            )
        for name, shape in shapes.items():
            if tuple(self.tensors[name].shape) != shape:
                raise ModelFileError(f"tensor {name} has shape {self.tensors[name].shape}, expected {shape}")
            if not np.all(np.isfinite(self.tensors[name])):
                raise ModelFileError(f"tensor {name} holds NaN or inf")
        if self.config.input_scaling and not np.all(self.tensors["input.scale"] > 0):
            raise ModelFileError("tensor input.scale holds a value that is not positive")

    @property
    def training(self) -> dict[str, Any]:
        """The training's record in the file (``swarm train``: its config, the selected epoch, …);
        empty for a file without one (``swarm model init``)."""
        found = self.extra_metadata.get("training")
        return found if isinstance(found, dict) else {}

    @property
    def task(self) -> str | None:
        """The task this model was made for, where its file says: ``task`` (``swarm model init``)
        or the training config's (``swarm train``); None for a file that records neither."""
        config = self.training.get("config")
        named = config.get("task") if isinstance(config, dict) else self.extra_metadata.get("task")
        return named if isinstance(named, str) else None

    @property
    def validation_loss(self) -> float | None:
        """The training's validation loss at the exported epoch, where the file records one
        (``swarm train``); None for a file that does not (``swarm model init``, an older file)."""
        loss = self.training.get("selected_val_loss")
        return float(loss) if isinstance(loss, (int, float)) and not isinstance(loss, bool) else None

    def layer(self, i: int) -> dict[str, NDArray[np.float64]]:
        """The nine tensors of GGNN layer ``i`` keyed by their short names (A, b_hat, …)."""
        return {name: self.tensors[f"ggnn.{i}.{name}"] for name in (*GATE_FILTERS, *GATE_BIASES)}

    def save(self, path: str | Path) -> None:
        """Write one safetensors file; the architecture goes into its metadata as JSON."""
        metadata = {
            "format": FORMAT_NAME,
            "format_version": str(FORMAT_VERSION),
            "architecture": self.config.model_dump_json(),
        }
        for key, value in self.extra_metadata.items():
            metadata[key] = json.dumps(value)
        arrays = {name: np.ascontiguousarray(t, dtype=np.float32) for name, t in self.tensors.items()}
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(Path(path)) as tmp:
            save_file(arrays, str(tmp), metadata=metadata)

    def fingerprint(self) -> str:
        """SHA-256 of the model's content (architecture, metadata, float32 tensors), independent of
        the file's byte layout: safetensors writes its metadata in no fixed order, so two saves of
        the same model may differ byte for byte (their hashes too)."""
        import hashlib

        digest = hashlib.sha256()
        digest.update(self.config.model_dump_json().encode())
        digest.update(json.dumps(self.extra_metadata, sort_keys=True).encode())
        for name in sorted(self.tensors):
            tensor = np.ascontiguousarray(self.tensors[name], dtype="<f4")
            digest.update(f"{name}{tensor.shape}".encode())
            digest.update(tensor.tobytes())
        return digest.hexdigest()

    def to_bytes(self) -> bytes:
        """The bytes :meth:`save` writes (what travels to agents and workers); see :meth:`fingerprint`."""
        import tempfile

        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "model.safetensors"
            self.save(path)
            return path.read_bytes()


TENSOR_DTYPES = frozenset({"F16", "F32", "F64"})
"""Tensor dtypes a model file may hold: those NumPy reads exactly (bfloat16 and float8 it cannot)."""


MAX_HEADER_BYTES = 100_000_000
"""safetensors' own bound on a header."""


def _check_dtypes(source: str, header: dict[str, Any]) -> None:
    """ModelFileError for a tensor of a dtype outside :data:`TENSOR_DTYPES`, named."""
    for name, entry in header.items():
        if name == "__metadata__":
            continue
        dtype = entry.get("dtype") if isinstance(entry, dict) else None
        if dtype not in TENSOR_DTYPES:
            raise ModelFileError(
                f"{source}: tensor {name!r} is {dtype!r}; "
                f"a model holds {', '.join(sorted(TENSOR_DTYPES))} only"
            )


def _header(blob: bytes) -> dict[str, Any]:
    """The JSON header of safetensors bytes (8 bytes of length, then the header)."""
    length = int.from_bytes(blob[:8], "little")
    if length > MAX_HEADER_BYTES:
        raise ValueError(f"a header of {length} bytes")
    if len(blob) < 8 + length:
        raise ValueError("truncated header")
    header = json.loads(blob[8 : 8 + length])
    if not isinstance(header, dict):
        raise ValueError("the header is not a JSON object")
    return header


def load_weights(path: str | Path) -> ModelWeights:
    """Read a model file, checking format, architecture and every tensor's shape."""
    path = Path(path)
    if path.is_dir():
        raise ModelFileError(f"{path}: is a folder, not a model file")
    if not path.is_file():
        raise ModelFileError(f"{path}: no such file")
    try:
        with open(path, "rb") as raw:
            head = raw.read(8)
            length = min(int.from_bytes(head, "little"), MAX_HEADER_BYTES + 1)
            _check_dtypes(str(path), _header(head + raw.read(length)))
        with safe_open(str(path), framework="np") as handle:
            metadata = handle.metadata() or {}
            tensors = {name: handle.get_tensor(name).astype(np.float64) for name in handle.keys()}  # noqa: SIM118 - safe_open has no __iter__
    except (SafetensorError, OSError, ValueError) as exc:
        raise ModelFileError(f"{path}: not a safetensors model file ({exc})") from exc
    return _checked(str(path), metadata, tensors)


def weights_from_bytes(blob: bytes, source: str) -> ModelWeights:
    """:func:`load_weights` of a model file's bytes (received over the network); ``source`` names it."""
    from safetensors.numpy import load

    try:
        header = _header(blob)  # the metadata sits in the file's JSON header
        _check_dtypes(source, header)
        metadata = header.get("__metadata__") or {}
        tensors = {name: array.astype(np.float64) for name, array in load(blob).items()}
    except (SafetensorError, ValueError, AttributeError) as exc:
        raise ModelFileError(f"{source}: not a safetensors model file ({exc})") from exc
    return _checked(source, metadata, tensors)


def _checked(source: str, metadata: dict[str, str], tensors: dict[str, NDArray[np.float64]]) -> ModelWeights:
    if metadata.get("format") != FORMAT_NAME:
        raise ModelFileError(f"{source}: not a swarm_runtime GGNN model (format {metadata.get('format')!r})")
    if metadata.get("format_version") != str(FORMAT_VERSION):
        raise ModelFileError(f"{source}: unsupported model format version {metadata.get('format_version')!r}")
    try:
        config = ModelConfig.model_validate_json(metadata["architecture"])
    except (KeyError, ValidationError) as exc:
        raise ModelFileError(f"{source}: architecture metadata is missing or invalid") from exc
    try:
        extra = {
            key: json.loads(value)
            for key, value in metadata.items()
            if key not in {"format", "format_version", "architecture"}
        }
    except ValueError as exc:
        raise ModelFileError(f"{source}: metadata that is not JSON ({exc})") from exc
    return ModelWeights(config=config, tensors=tensors, extra_metadata=extra)


def random_weights(config: ModelConfig, seed: int, gain: float = 1.0) -> ModelWeights:
    """Untrained weights: every tensor uniform in ±gain/√fan_in (PyTorch's default scale)."""
    rng = np.random.default_rng(seed)
    tensors: dict[str, NDArray[np.float64]] = {}
    for name, shape in expected_shapes(config).items():
        if name.startswith("input."):  # statistics, not weights: the identity until a dataset sets them
            tensors[name] = np.zeros(shape) if name == "input.shift" else np.ones(shape)
            continue
        fan_in = shape[-2] * (shape[0] if len(shape) == 3 else 1) if len(shape) > 1 else shape[0]
        bound = gain / np.sqrt(fan_in)
        tensors[name] = rng.uniform(-bound, bound, size=shape)
    return ModelWeights(config=config, tensors=tensors)
