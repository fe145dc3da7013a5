"""LIT, the Layer Inspection Tool: weight significance, pruning and BatchNorm merging for CNNs."""

__version__ = "0.1.0"
