"""Typed, validated configuration for every stage.

Constants from the paper (Raine et al., "Point Label Aware Superpixels for Multi-species
Segmentation of Underwater Imagery", IEEE RA-L 2022) live here with their source, so that a
catalogue, the CLI and the flows all share one set of defaults.
"""

from __future__ import annotations

import os
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, model_validator


def _uri_text(value: Any) -> Any:
    return os.fspath(value) if isinstance(value, os.PathLike) else value


# A local path or a URL (s3://, gs://, ... read through fsspec): kept as text, since a Path would
# turn "s3://bucket" into "s3:/bucket".
Uri = Annotated[str, BeforeValidator(_uri_text)]


class Strict(BaseModel):
    """Base for config objects: unknown keys are an error (a typo must not pass silently)."""

    model_config = ConfigDict(extra="forbid", frozen=True)


class MemberConfig(Strict):
    """One PLAS classifier: the two membership bandwidths and the conflict-loss weight."""

    sigma_feature: float = Field(0.5534, gt=0, description="st: bandwidth of the feature term")
    sigma_xy: float = Field(0.631, gt=0, description="sx: bandwidth of the position term")
    conflict_weight: float = Field(1140.0, ge=0, description="lambda: weight of the conflict loss")


# The paper's ensemble (Section IV, and the authors' propagate.py): (st, sx, lambda).
PAPER_ENSEMBLE: tuple[MemberConfig, ...] = (
    MemberConfig(sigma_feature=0.5539, sigma_xy=0.5597, conflict_weight=1500.0),
    MemberConfig(sigma_feature=0.846, sigma_xy=0.5309, conflict_weight=1590.0),
    MemberConfig(sigma_feature=0.553, sigma_xy=0.631, conflict_weight=1140.0),
)


UnlabelledRule = Literal["similarity", "features", "graph", "survey"]


class EngineConfig(Strict):
    """Stage One settings shared by every ensemble member."""

    feature_mode: Literal["ssn", "lab"] = Field(
        "ssn", description="'ssn': CNN encoder over XYLab; 'lab': the paper's raw-LAB ablation"
    )
    lab_input: Literal["standardised", "plain"] = Field(
        "standardised",
        description="'standardised': Lab of the per-channel standardised image (the authors' "
        "code); 'plain': Lab of the [0, 1] image",
    )
    feature_channels: int = Field(100, ge=6, description="C, total feature channels incl. XYLab")
    weights: Uri | None = Field(
        None, description="encoder state dict, a local path or a URL; None = seeded random"
    )
    num_superpixels: int = Field(100, ge=1, description="K")
    pixels_per_step: int = Field(
        1000,
        ge=1,
        description="pixels drawn per distortion-loss step (the authors' code draws 3000; 1000 "
        "halves the centre optimisation's time with no loss of mIoU at 10-300 points)",
    )
    learning_rate: float = Field(0.1, gt=0)
    max_steps: int = Field(50, ge=1)
    plateau_factor: float = Field(0.1, gt=0, lt=1)
    plateau_patience: int = Field(1, ge=0)
    min_learning_rate: float = Field(1e-4, gt=0)
    stop_learning_rate: float = Field(1e-3, gt=0, description="stop once lr falls below this")
    clamp_every: int = Field(10, ge=1, description="clamp centre x, y into the image every N steps")
    min_segment_fraction: float = Field(
        0.06, ge=0, lt=1, description="segments below this fraction of the mean area are merged"
    )
    fallback_class: int | None = Field(
        None,
        ge=0,
        le=254,
        description="class for superpixels without points; None = most similar labelled one",
    )
    density: Literal["auto", "fixed"] = Field(
        "auto",
        description="'auto': the members' conflict weights follow the points per image "
        "(plas.engine.density); 'fixed': the weights as configured, at every density",
    )
    unlabelled_rule: UnlabelledRule | Literal["auto"] = Field(
        "similarity",
        description="how a segment without points picks its class: 'similarity', the most "
        "similar labelled segment by the membership kernel on [X, T]; 'features', the nearest "
        "labelled segment by T alone (the authors' code); 'graph', the class a random walk over "
        "touching, similar segments reaches first; 'survey', that kernel's class evidence "
        "combined with a classifier fitted on every labelled point of the survey; 'auto', each "
        "survey picks a rule and a conflict factor on held-out points of its own "
        "(PropagationConfig.auto, plas.engine.auto)",
    )
    survey_weight: float = Field(
        0.5, ge=0, description="'survey' rule: weight of the survey classifier's log-probability"
    )
    survey_floor: float = Field(
        1e-3,
        gt=0,
        lt=1,
        description="'survey' rule: in-image probability given to a class no labelled segment of "
        "the image has, so the classifier can name classes the image's points missed",
    )
    survey_features: Literal["engine", "imagenet"] = Field(
        "engine",
        description="'survey' rule: what its classifier reads, at the points for fitting and "
        "pooled per segment for scoring: 'engine', the engine's own feature T; 'imagenet', "
        "ImageNet EfficientNet-Lite0 stages at strides 8-32 (plas.engine.context_features)",
    )
    survey_regularisation: float | None = Field(
        None,
        gt=0,
        description="'survey' rule: the classifier's inverse L2 strength (scikit-learn's C); "
        "None: by survey_features, plas.engine.survey.REGULARISATION",
    )
    max_side: int | None = Field(
        None, ge=16, description="optimise on an image downscaled to this longest side"
    )
    precision: Literal["fp32", "bf16"] = Field(
        "bf16", description="encoder precision; bf16 autocast where the device supports it"
    )
    seed: int = 0


class AutoConfig(Strict):
    """``unlabelled_rule: auto``: the candidates a survey chooses among, the setting it keeps
    unless the evidence is clear, and how its own points are held out (:mod:`plas.engine.auto`)."""

    rules: tuple[UnlabelledRule, ...] = Field(
        ("similarity", "features", "graph", "survey"),
        min_length=1,
        description="candidate unlabelled rules; a tie goes to the one listed first",
    )
    conflict_factors: tuple[float, ...] = Field(
        (1.0, 0.01),
        min_length=1,
        description="candidate factors on every member's conflict weight, each at every "
        "density (the chosen one replaces the density schedule); a tie goes to the first",
    )
    default_rule: UnlabelledRule = Field(
        "similarity", description="the rule kept unless another candidate clearly beats it"
    )
    default_conflict_factor: float = Field(
        1.0, description="the conflict factor kept with default_rule (1: the members' weights)"
    )
    switch_margin: float = Field(
        2.0,
        ge=0,
        description="a candidate replaces the default only if its held-out accuracy leads the "
        "default's by at least this many standard errors of the lead (paired on the same "
        "points, images as clusters): with 10-25 points per image the best score is mostly luck",
    )
    folds: int = Field(
        4,
        ge=2,
        description="each sampled image's points are dealt into this many seeded folds, each "
        "held out in turn, so every point is scored once",
    )
    max_images: int = Field(
        16,
        ge=1,
        description="images (seeded sample of those with two points or more) propagated per "
        "candidate factor and fold: bounds auto's cost per survey; 16 rather than 8 narrows "
        "the estimate's scatter from 4.9 to 3.4 points at 10 points per image "
        "(bench/auto_estimate.py), at twice the cost",
    )
    classifier_images: int = Field(
        64,
        ge=0,
        description="'survey' candidate: images outside the sample whose points also fit its "
        "classifier (the run's own classifier uses every image)",
    )
    seed: int = 0

    @model_validator(mode="after")
    def _default_is_a_candidate(self) -> AutoConfig:
        if self.default_rule not in self.rules:
            raise ValueError(f"default_rule {self.default_rule!r} is not among rules {self.rules}")
        if self.default_conflict_factor not in self.conflict_factors:
            raise ValueError(
                f"default_conflict_factor {self.default_conflict_factor:g} is not among "
                f"conflict_factors {self.conflict_factors}"
            )
        return self


class PropagationConfig(Strict):
    """What :func:`plas.propagate` needs: engine settings plus the ensemble members."""

    engine: EngineConfig = EngineConfig()
    auto: AutoConfig = AutoConfig()
    ensemble: bool = True
    members: tuple[MemberConfig, ...] = PAPER_ENSEMBLE
    single: MemberConfig = MemberConfig()
    tie_break: Literal["last_member", "lowest_class"] = Field(
        "last_member",
        description="three-way disagreement goes to the member configured last (the paper's "
        "single-classifier setting), so a tie is never a silent lowest-index pick",
    )

    @model_validator(mode="after")
    def _members_present(self) -> PropagationConfig:
        if self.ensemble and not self.members:
            raise ValueError("ensemble=True needs at least one member")
        return self

    @property
    def active_members(self) -> tuple[MemberConfig, ...]:
        return self.members if self.ensemble else (self.single,)


class TrainConfig(Strict):
    """Stage Two (DeepLabv3+) settings; the paper trains with Adam at 1e-3 for 500 epochs from
    an ImageNet-pretrained encoder."""

    encoder: Literal["efficientnet-lite0", "resnet18", "resnet34", "resnet50", "resnet101"] = Field(
        "efficientnet-lite0",
        description="efficientnet-lite0: 4.7 M parameters, made for CPUs, ImageNet weights "
        "from an installed package; the ResNets take ImageNet weights from a local file",
    )
    pretrained: Literal["imagenet", "none"] = Field(
        "imagenet",
        description="'imagenet': the encoder starts from ImageNet weights (efficientnet-lite0: "
        "the installed package; ResNets: encoder_weights); 'none': a seeded random init",
    )
    encoder_weights: Path | None = Field(
        None, description="local encoder weights (a torchvision ResNet file); replaces the package"
    )
    model_weights: Path | None = Field(None, description="local full-model weights to start from")
    epochs: int = Field(500, ge=1)
    batch_size: int = Field(4, ge=2, description="crops per step; >= 2 for batch norm")
    crop_size: int = Field(256, ge=32, description="square training crop side, a multiple of 32")
    crops_per_image: int = Field(1, ge=1, description="random crops drawn per image per epoch")
    scale: float = Field(
        1.0, gt=0, le=1, description="images (and masks, nearest) are resized by this first"
    )
    learning_rate: float = Field(1e-3, gt=0, description="Adam, decoder and head (the paper's)")
    encoder_learning_rate: float | None = Field(
        None,
        gt=0,
        description="Adam, encoder; None: learning_rate / 10 for a pretrained encoder (small "
        "steps keep what ImageNet taught it), learning_rate for a random one",
    )
    warmup_epochs: float = Field(
        1.0, ge=0, description="learning rates rise linearly from 0 over this many epochs"
    )
    schedule: Literal["cosine", "constant"] = Field(
        "cosine", description="after warm-up: cosine decay to 0 at the last epoch, or constant"
    )
    encoder_frozen_epochs: int = Field(
        0,
        ge=0,
        description="a pretrained encoder does not learn for this many epochs at the start: "
        "the decoder and head learn on ImageNet features first, and a step costs about a third "
        "on a CPU (no gradients through the encoder)",
    )
    encoder_batchnorm: Literal["auto", "frozen", "train"] = Field(
        "auto",
        description="'frozen': the encoder's batch-norm layers keep their ImageNet running "
        "statistics (a batch of a few crops estimates them badly); 'train': updated every step; "
        "'auto': frozen for a pretrained encoder, train for a random one",
    )
    channel_gain_jitter: float = Field(
        0.0,
        ge=0,
        lt=1,
        description="training crops only: each colour channel is multiplied by a gain drawn "
        "from [1 - this, 1 + this] (a white-balance shift: photos of one survey differ in it); "
        "0: off",
    )
    channel_offset_jitter: float = Field(
        0.0,
        ge=0,
        lt=1,
        description="training crops only: each colour channel (in [0, 1]) is shifted by an "
        "offset drawn from [-this, this]; 0: off",
    )
    class_weighting: Literal["none", "inverse-frequency", "median-frequency"] = Field(
        "none",
        description="cross-entropy weight per class from its share f_c of the training masks' "
        "labelled pixels: mean share / f_c ('inverse-frequency') or median share / f_c "
        "('median-frequency'), capped at class_weight_max, so that the large classes do not "
        "decide the loss alone; 'none': every pixel counts the same",
    )
    class_weight_max: float = Field(
        10.0,
        ge=1,
        description="cap on a class's loss weight, so a class of a few pixels cannot dominate",
    )
    early_stopping_patience: int | None = Field(
        None, ge=1, description="stop after this many epochs without a better validation mIoU"
    )
    num_workers: int = Field(0, ge=0, description="DataLoader worker processes")
    precision: Literal["auto", "fp32", "bf16"] = Field(
        "auto", description="'auto': fp16 AMP on CUDA, fp32 on CPU; 'bf16': bf16 autocast anywhere"
    )
    tile_size: int = Field(512, ge=32, description="inference tile side (scaled pixels), x32")
    tile_overlap: int = Field(64, ge=0, description="overlap of neighbouring inference tiles")
    seed: int = 0
    device: str = "auto"

    @model_validator(mode="after")
    def _weights_named(self) -> TrainConfig:
        if self.pretrained == "none" and self.encoder_weights is not None:
            raise ValueError(
                "pretrained: none starts from random weights, but encoder_weights is set; "
                "drop one of the two"
            )
        if self.pretrained == "none" and self.encoder_frozen_epochs:
            raise ValueError(
                "encoder_frozen_epochs keeps a pretrained encoder fixed; with pretrained: none "
                "the random encoder must learn: set it to 0"
            )
        if (
            self.pretrained == "imagenet"
            and self.encoder_weights is None
            and self.encoder != "efficientnet-lite0"
        ):
            raise ValueError(
                f"encoder {self.encoder} has no installed ImageNet weights: set encoder_weights "
                "to a local torchvision file, use encoder: efficientnet-lite0, or pretrained: none"
            )
        return self

    @model_validator(mode="after")
    def _sizes_fit_the_network(self) -> TrainConfig:
        for name in ("crop_size", "tile_size"):
            if getattr(self, name) % 32:
                raise ValueError(f"{name} must be a multiple of 32, got {getattr(self, name)}")
        if self.tile_overlap >= self.tile_size // 2:
            raise ValueError(
                f"tile_overlap ({self.tile_overlap}) must be under half of tile_size "
                f"({self.tile_size})"
            )
        return self


class EncoderTrainConfig(Strict):
    """Training the SSN encoder (issue 9) with the Superpixel Sampling Network objective
    (Jampani et al., ECCV 2018): soft superpixel iterations, label reconstruction through the soft
    assignment, and compactness. Defaults train in about five minutes on one CPU thread on the
    EilatMixx tiles at half resolution; SSN itself trains 500k iterations on a GPU."""

    labels: Literal["dense", "points"] = Field(
        "dense",
        description="'dense': dense masks; 'points': only sparse points, scored at "
        "points held out of the assignment",
    )
    scale: float = Field(0.5, gt=0, le=1, description="images are resized by this first")
    crop_size: int = Field(128, ge=16, description="square random crop side (scaled pixels)")
    batch_size: int = Field(4, ge=1, description="crops per iteration")
    iterations: int = Field(
        150,
        ge=1,
        description="optimiser steps; 150 of 4 crops of 128 px take about 5 minutes "
        "of one CPU core (2.1 s each)",
    )
    learning_rate: float = Field(
        3e-4, gt=0, description="Adam; SSN uses 1e-4 over 500k steps, a short refinement needs more"
    )
    num_superpixels: int = Field(16, ge=1, description="superpixels per crop (grid_for)")
    ssn_iterations: int = Field(5, ge=1, description="soft k-means iterations; SSN trains with 5")
    compactness_weight: float = Field(
        0.1, ge=0, description="weight of the compactness loss against label reconstruction"
    )
    held_out_fraction: float = Field(
        0.5,
        gt=0,
        le=0.5,
        description="points only: share of a crop's points held out; "
        "floor(1 / share) disjoint parts are held out in turn (0.5: each half from the other)",
    )
    monitor_crops: int = Field(
        16, ge=1, description="fixed crops whose loss is reported before and after training"
    )
    checkpoint_interval: int = Field(25, ge=1, description="iterations between checkpoints")
    log_interval: int = Field(10, ge=1, description="iterations between loss log lines")
    seed: int = 0
    device: str = "auto"
    precision: Literal["auto", "fp32", "bf16"] = Field(
        "auto", description="'auto': fp16 AMP on CUDA, fp32 on CPU; 'bf16': bf16 autocast anywhere"
    )


def refuse_changed_settings(
    checkpoint: str | Path,
    saved: Mapping[str, Any],
    current: Mapping[str, Any],
    resumable: Collection[str],
    other_changes: Sequence[str] = (),
) -> None:
    """Raise if a training would resume from ``checkpoint`` under other settings than it was
    started with (any key of ``current`` outside ``resumable``, or ``other_changes``): a run
    that silently mixed two configurations would describe neither."""
    changed = [
        f"{key}: {saved.get(key)!r} -> {current[key]!r}"
        for key in sorted(current)
        if key not in resumable and saved.get(key) != current[key]
    ]
    changed += other_changes
    if changed:
        raise ValueError(
            f"{checkpoint}: cannot resume, the settings differ ({'; '.join(changed)}); "
            "use another output folder or resume=False"
        )
