"""Datasets. ``synthetic`` renders the built-in procedural driving world;
``synthetic_tfds`` wraps it as a TFDS builder (imported on demand, so that
TFDS is only loaded by those who need it)."""
