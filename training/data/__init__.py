"""Datasets of resp: synthetic corridor data, recorded scenes, batching."""
