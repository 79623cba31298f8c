"""Noise models: LoCoBot actuation noise, independent / cumulative pose noise, sensor noise."""
