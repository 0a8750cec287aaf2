"""Scoring predictions: the metrics, the physics baselines, places on a map, stability, the evaluation CLI and its report."""
