"""Replay of a recorded episode in its twin, and the gap it measures (motion, visual, interaction consistency):
``dostwins replay EPISODE.jsonl | DATASET_DIR`` (registered by :mod:`dostwins.replay.commands`)."""
