"""ONNX files: one home for everything LIT does with them (docs/design.md, "ONNX").

- ``graph``: the graph-access layer (constants in every form, producers, uses, the graph input) and the
  normalization every command starts from (constant subgraphs folded, rewrite rules applied);
- ``io``: export, ONNX Runtime sessions, the parity check;
- ``importer`` + ``ops``: ONNX -> torch.fx, so the pruner plans an ONNX file like a torch model;
- ``prune``, ``merge``: the two jobs on a file, each proved in ONNX Runtime.
"""
