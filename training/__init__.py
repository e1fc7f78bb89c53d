"""Training side of usv-edge: torch models, losses, trainer, export. May import edge_runtime."""
