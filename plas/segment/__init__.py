"""Stage Two: DeepLabv3+ trained on the propagated masks, evaluated, and run over surveys.

- :mod:`plas.segment.data` / :mod:`plas.segment.augment`: samples, crops, the paper's augmentation
- :mod:`plas.segment.catalog_data`: samples from the catalogue, the split rule and the mask store
- :mod:`plas.segment.model`: the smp model built offline, local weights, checkpoint files
- :mod:`plas.segment.train`: :func:`~plas.segment.train.train_segmenter` (resumable)
- :mod:`plas.segment.evaluate`: :func:`~plas.segment.evaluate.evaluate_segmenter`, figure, tables
- :mod:`plas.segment.predict`: tiled inference, :func:`~plas.segment.predict.predict_survey`
- :mod:`plas.segment.card`: the model card beside every checkpoint
"""
