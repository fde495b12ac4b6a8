"""Validated parameters of every flow (Prefect shows them as forms and checks deployment runs)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from plas.config import EncoderTrainConfig


class FlowParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    catalog: str = Field("catalog.yaml", description="path or URL of the catalog.yaml to run")


class SurveyParams(FlowParams):
    survey: str = Field(..., description="survey id from the catalog")


class PropagateParams(SurveyParams):
    batch_size: int | None = Field(
        None, ge=1, description="images per Dask task; None = the catalog's compute.batch_size"
    )
    refresh_cache: bool = Field(
        False, description="recompute every shard and image even where a cached result exists"
    )


class ReprocessParams(FlowParams):
    surveys: list[str] | None = Field(None, description="survey ids; None = every survey")
    train: bool = Field(True, description="train and evaluate a segmenter after propagation")
    batch_size: int | None = Field(None, ge=1)


class TrainParams(FlowParams):
    out: str | None = Field(None, description="model folder; None = <storage root>/models")


class TrainEncoderParams(FlowParams):
    surveys: list[str] | None = Field(None, description="survey ids; None = the training surveys")
    out: str | None = Field(
        None, description="weights file; None = <storage root>/models/encoder-<labels>-<key>.pt"
    )
    config: EncoderTrainConfig = Field(
        EncoderTrainConfig(), description="labels (dense | points), iterations, crops, ..."
    )
