"""Propagation methods by name, so that the benchmark, the CLI and the flows pick them alike.

Every method maps a batch of images and their points to one result per image; baselines loop
over the images, the PLAS engine batches them. One encoder is built per registry and shared by
the feature-nearest-neighbour baseline and the engine.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plas.baselines import METHOD_NAMES
from plas.baselines.multilevel import MultilevelConfig, coralseg, fast_multilevel
from plas.baselines.nearest import nearest_point
from plas.baselines.random_walker import RandomWalkerConfig, random_walker_labels
from plas.config import PropagationConfig
from plas.engine.result import PropagationResult
from plas.labels.points import Points

BatchMethod = Callable[[Sequence[np.ndarray], Sequence[Points]], list[PropagationResult]]


@dataclass
class MethodRegistry:
    """Builds methods by name with shared settings; the encoder is built on first need."""

    propagation: PropagationConfig = field(default_factory=PropagationConfig)
    multilevel: MultilevelConfig = field(default_factory=MultilevelConfig)
    random_walker: RandomWalkerConfig = field(default_factory=RandomWalkerConfig)
    device: str = "cpu"
    batch_size: int | None = None  # None: the engine's default for the device
    encoder: object | None = None
    position_weight: float = 1.0  # feature-xy-nn: weight of position against features

    def method(self, name: str) -> BatchMethod:
        """The batch method called ``name``; ValueError naming the known ones otherwise."""
        if name == "coralseg":
            return self._per_image(lambda image, points: coralseg(image, points, self.multilevel))
        if name == "fast-multilevel":
            return self._per_image(
                lambda image, points: fast_multilevel(image, points, self.multilevel)
            )
        if name == "nearest":
            return self._per_image(nearest_point)
        if name == "random-walker":
            return self._per_image(
                lambda image, points: random_walker_labels(image, points, self.random_walker)
            )
        if name in ("feature-nn", "feature-xy-nn"):
            from plas.baselines.feature_nn import feature_nearest_neighbour

            weight = self.position_weight if name == "feature-xy-nn" else 0.0
            return self._with_encoder(feature_nearest_neighbour, position_weight=weight)
        if name == "ssn":
            from plas.baselines.ssn import ssn_superpixels

            return self._with_encoder(ssn_superpixels)
        if name in ("plas-single", "plas-ensemble"):
            return self._engine(
                self.propagation.model_copy(update={"ensemble": name == "plas-ensemble"})
            )
        raise ValueError(f"unknown method {name!r}; known methods: {', '.join(METHOD_NAMES)}")

    def _with_encoder(
        self, function: Callable[..., PropagationResult], **options: Any
    ) -> BatchMethod:
        """A per-image method on the engine's features: ``function(image, points, encoder=,
        config=, bandwidths=, device=, **options)``."""
        encoder = self._encoder()
        return self._per_image(
            lambda image, points: function(
                image, points, encoder=encoder, config=self.propagation.engine,
                bandwidths=self.propagation.single, device=self.device, **options,
            )
        )  # fmt: skip

    def _encoder(self) -> object:
        if self.encoder is None:
            from plas.engine.features import build_encoder

            self.encoder = build_encoder(self.propagation.engine, self.device)
        return self.encoder

    def _engine(self, config: PropagationConfig) -> BatchMethod:
        from plas.engine.pipeline import propagate

        encoder = self._encoder()

        def run(images: Sequence[np.ndarray], points: Sequence[Points]) -> list[PropagationResult]:
            return propagate(
                list(images),
                list(points),
                config,
                device=self.device,
                encoder=encoder,
                batch_size=self.batch_size,
            )

        return run

    @staticmethod
    def _per_image(single: Callable[[np.ndarray, Points], PropagationResult]) -> BatchMethod:
        def run(images: Sequence[np.ndarray], points: Sequence[Points]) -> list[PropagationResult]:
            return [
                single(image, image_points)
                for image, image_points in zip(images, points, strict=True)
            ]

        return run


def check_method_names(names: Sequence[str]) -> None:
    """Fail early (before any work) on an unknown or repeated method name."""
    unknown = [name for name in names if name not in METHOD_NAMES]
    if unknown:
        raise ValueError(f"unknown methods {unknown}; known methods: {', '.join(METHOD_NAMES)}")
    repeated = sorted({name for name in names if list(names).count(name) > 1})
    if repeated:
        raise ValueError(f"methods listed twice: {repeated}")
