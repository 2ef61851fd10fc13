"""The shipped model files (see mono3r.checkpoints.registry and docs/model_card.md)."""
