"""ViewBridge: the science side (geometry, model, losses, metrics). Imports nothing from pipeline."""
