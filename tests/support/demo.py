"""The generated demo survey as a catalogue entry, for tests that need a small real survey."""

# Format with demo=<folder for the generated files>; the survey writes them on first ingest.
DEMO_SURVEY = """
  - id: demo
    demo: {{n_images: 6, seed: 0}}
    images: {demo}/images
    points: {{format: coralnet, path: {demo}/points.csv}}
    labelset: {{format: coralnet, path: {demo}/labelset.csv}}
    masks: {{format: index_png, path: {demo}/masks, ignore: 255}}
"""
