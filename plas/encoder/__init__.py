"""Training the SSN encoder that Stage One uses (beside plas.engine, sharing its encoder).

- :mod:`plas.encoder.ssn`: differentiable soft superpixel iterations and the SSN losses, shared
  by the trainer and the ``ssn`` baseline
- :mod:`plas.encoder.data`: in-memory samples (image + dense mask or points), seeded crops
- :mod:`plas.encoder.train`: :func:`~plas.encoder.train.fit_encoder` (resumable, cached)
- :mod:`plas.encoder.catalog`: :func:`~plas.encoder.catalog.train_encoder` over a catalogue
"""
