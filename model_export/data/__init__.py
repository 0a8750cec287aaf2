"""Samples for training: the documented sample format, building samples from tracks (generated or a mine's own), degraded fleet feeds, input-quality classes and the real-geometry set."""
