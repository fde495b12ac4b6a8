# PLAS survey catalogue: which surveys exist, where their files are, and how to process them.
#
# Run it with `plas ingest catalog.yaml` (load the surveys into the catalogue tables) or
# `plas run catalog.yaml` (the whole pipeline). Relative paths are relative to this file;
# anything with "://" (s3://, gs://, https://, zip://...) is read through fsspec.
# This copy describes the built-in demo survey and runs as is; the commented blocks below show
# real surveys to copy from.

storage:
  root: ./var                    # Parquet catalogues, the Zarr mask store, models and caches

ingest:
  max_pixels: 100000000          # refuse larger images: guards against decompression bombs
  max_member_bytes: 1073741824   # refuse archive members larger than 1 GiB once decompressed

surveys:
  - id: demo                     # letters, digits, '.', '_' or '-'; used as a folder name
    description: Generated reef-like photos with dense masks, so the pipeline runs anywhere.
    demo: {n_images: 6, seed: 0} # the files below are generated on first ingest if absent
    images: ./var/demo/images    # a folder, a .zip, a .tar / .tar.gz, or an fsspec URL
    points: {format: coralnet, path: ./var/demo/points.csv}      # CoralNet export: Name, Row, Column, Label
    labelset: {format: coralnet, path: ./var/demo/labelset.csv}  # class order = row order
    masks: {format: index_png, path: ./var/demo/masks, ignore: 255}  # dense ground truth, for scoring
    site: Demo reef
    date: 2024-01-01
    depth_m: 5
    labels:
      exclude: []                # codes whose points are dropped, e.g. [Off] for CoralNet's off-reef points
      merge: {}                  # e.g. {Monti: Porit} to fold Montipora into Porites
      fallback: null             # class code for superpixels without any point; null = most similar

  # A CoralNet export (images in a zip on an object store work the same way):
  # - id: moorea-2008
  #   images: ../shared/data/moorea-coralnet/images
  #   points: {format: coralnet, path: ../shared/data/moorea-coralnet/all_annotations.csv}
  #   labelset: {format: coralnet, path: ../shared/data/moorea-coralnet/labelset.csv}
  #   labels: {exclude: [Off]}
  #   site: Moorea LTER 1 fringing reef
  #   date: 2008-04-15
  #
  # Dense masks with points drawn from them (tiles of one photo share their first 10 characters):
  # - id: eilat-dense
  #   images: ../shared/data/eilatmixx/images
  #   masks: {format: index_png, path: ../shared/data/eilatmixx/labels, ignore: 255}
  #   sample_points: {n: 300, seed: 0}
  #   labelset: {format: index_names, path: ../shared/data/eilatmixx/legend.txt}
  #   source_photo: {prefix: 10}       # or {pattern: '^(.+)_tile\d+$'}
  #
  # Colour-coded masks (SUIM: RGB each 0 or 255, channels thresholded at 128):
  # - id: suim
  #   images: ../shared/data/suim/images
  #   masks: {format: colour, path: ../shared/data/suim/masks, threshold: 128,
  #           palette: [[0,0,0], [0,0,255], [0,255,0], [0,255,255], [255,0,0], [255,0,255], [255,255,0], [255,255,255]]}
  #   sample_points: {n: 300, seed: 0}
  #   labelset: {format: list, labels: [BW, HD, PF, WR, RO, RI, FV, SR]}
  #
  # Moorea-Labeled-Corals text files (<image>.txt beside each image): points: {format: mlc}
  # A plain CSV with columns image, row, column, label:                points: {format: csv, path: p.csv}

dataset:
  train: [demo]                  # surveys whose masks train Stage Two (empty = all)
  evaluate: [demo]               # surveys scored against their dense masks (empty = all with masks)
  split:
    by: source_photo             # source_photo | site | date | survey; never by tile
    fractions: {train: 0.67, validation: 0.33, test: 0.0}
    seed: 0

propagation:                     # Stage One; unset keys take plas/config.py's defaults (the paper's)
  ensemble: true
  engine:
    num_superpixels: 100
    unlabelled_rule: auto        # each survey picks its rule on held-out points of its own and
                                 # reports the accuracy to expect; similarity | features |
                                 # graph | survey fixes one (faster: no choice step)
    survey_features: imagenet    # what the survey rule's classifier (one of auto's candidates)
                                 # reads: ImageNet EfficientNet-Lite0 features; engine = the
                                 # engine's own (no ImageNet pass per photo)
    max_steps: 50

training:                        # Stage Two, DeepLabv3+
  encoder: efficientnet-lite0    # ImageNet weights from an installed package; pretrained: none = random init
  epochs: 10
  batch_size: 4
  crop_size: 128
  crops_per_image: 4

compute:
  scheduler_address: null        # a running Dask scheduler, e.g. tcp://10.0.0.5:8786; null = local cluster
  n_workers: 2
  batch_size: 4                  # images per Dask task (the unit the workers share out)
  device: auto                   # cpu, cuda, cuda:N or auto
