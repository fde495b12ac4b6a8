"""The ``survey`` rule's classifier as plain arrays (:mod:`plas.engine.survey` fits it): a flow
process caches it and ships it to the workers without importing torch, which only the workers
that apply it need."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch


@dataclass(frozen=True)
class SurveyClassifier:
    """p(class | feature T) for ``num_classes`` classes: softmax(((T - mean) / scale) W + b).

    ``classes`` lists the class indices that had points; the others get probability 0.
    """

    mean: np.ndarray  # [C_T]
    scale: np.ndarray  # [C_T]
    weights: np.ndarray  # [C_T, K]
    bias: np.ndarray  # [K]
    classes: np.ndarray  # [K] class indices
    num_classes: int

    def probabilities(self, features: torch.Tensor) -> torch.Tensor:
        """Class probabilities of feature rows [S, C_T]: float32 [S, num_classes]."""
        import torch  # only here: holding or caching a classifier needs no torch

        def tensor(array: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(array, dtype=torch.float32, device=features.device)

        standard = (features.float() - tensor(self.mean)) / tensor(self.scale)
        known = torch.softmax(standard @ tensor(self.weights) + tensor(self.bias), dim=1)  # [S, K]
        full = torch.zeros(features.shape[0], self.num_classes, device=features.device)
        full[:, torch.as_tensor(self.classes, device=features.device)] = known
        return full

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain arrays (``np.savez`` or a cache can hold them); :meth:`from_arrays` inverts."""
        return {
            "mean": self.mean,
            "scale": self.scale,
            "weights": self.weights,
            "bias": self.bias,
            "classes": self.classes,
            "num_classes": np.array(self.num_classes),
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> SurveyClassifier:
        return cls(
            mean=np.asarray(arrays["mean"], np.float32),
            scale=np.asarray(arrays["scale"], np.float32),
            weights=np.asarray(arrays["weights"], np.float32),
            bias=np.asarray(arrays["bias"], np.float32),
            classes=np.asarray(arrays["classes"], np.int64),
            num_classes=int(arrays["num_classes"]),
        )
