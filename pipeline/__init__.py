"""ViewBridge data pipeline: raw datasets -> verified WebDataset shards -> streams."""

__version__ = "0.1.0"
