"""Architecture of a GGNN controller: encoder MLP, GGNN stack, output filter, readout MLP.

The architecture travels inside every exported weights file (safetensors
metadata), so one file is a complete model.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Annotated

from pydantic import Field, model_validator

from swarm_runtime.config import FrozenModel
from swarm_runtime.model.support import SupportKind

MAX_WIDTH = 4096
"""The widest GGNN state a model file may declare (a bound against typos: 50 is the paper's)."""
MAX_LAYERS = 16
"""The most GGNN layers."""
MAX_TAPS = 64
"""The longest graph filter K (the paper's is 2; the certificate sums K + 1 powers of ‖S‖)."""


class FilterForm(StrEnum):
    """How the k-hop terms S^k x of a graph filter are formed."""

    INSTANTANEOUS = "instantaneous"
    """S(t)^k x(t): K exchanges within one step (the paper's eq. 2)."""
    DELAYED = "delayed"
    """Unit-delayed (Sect. V): z⁽ᵏ⁾(t) = S(t) z⁽ᵏ⁻¹⁾(t−1), one exchange per step."""


class ModelConfig(FrozenModel):
    """Architecture of a GGNN controller (encoder → GGNN layers → output filter → readout)."""

    input_features: int = Field(ge=1, description="Per-agent input feature size (the task's G0).")
    output_features: int = Field(ge=1, description="Per-agent control size (the task's).")
    max_output: float = Field(gt=0, description="Readout saturation |y_i| ≤ max_output per component.")
    encoder_hidden: list[int] = Field(
        description="Hidden widths of the input MLP; its last layer is tanh so ‖u‖∞ ≤ 1 (Assumption 1)."
    )
    encoder_output: int = Field(
        ge=1, description="Width G of the encoded input u fed to the first GGNN layer."
    )
    ggnn_features: list[Annotated[int, Field(ge=1, le=MAX_WIDTH)]] = Field(
        min_length=1, max_length=MAX_LAYERS, description="Hidden state width F of each GGNN layer."
    )
    taps: int = Field(ge=0, le=MAX_TAPS, description="Filter length K: taps k = 0..K of every graph filter.")
    support: SupportKind = Field(description="Graph shift operator used by every filter.")
    output_filter_features: int = Field(ge=1, description="Width of the output graph filter Y_S(x^M) + b_y.")
    readout_hidden: list[int] = Field(description="Hidden widths of the readout MLP after the output filter.")
    certificate_max_degree: int | None = Field(
        default=None,
        ge=1,
        description=(
            "Largest node degree the certificate assumes (Remark 2); required by the supports "
            "whose norm depends on degree, ignored by random_walk_laplacian."
        ),
    )

    input_scaling: bool = Field(
        default=False,
        description=(
            "Whether the file holds per-feature input statistics ``input.shift`` and ``input.scale`` "
            "(G0,): the encoder then takes (x − shift) / scale, in every implementation alike."
        ),
    )
    input_clip: float | None = Field(
        default=None,
        gt=0,
        description="Clip every (scaled) input feature to ±input_clip before the encoder; None: no clip.",
    )

    @model_validator(mode="after")
    def _max_degree_when_needed(self) -> ModelConfig:
        if self.support.needs_max_degree and self.certificate_max_degree is None:
            raise ValueError(
                f"support {self.support.value!r} needs certificate_max_degree: its ‖S‖∞ grows with degree"
            )
        return self

    def layer_input_features(self, layer: int) -> int:
        """Width of the input u^i of GGNN layer ``layer`` (0-based)."""
        return self.encoder_output if layer == 0 else self.ggnn_features[layer - 1]
