"""What a model costs: per-layer MACs, parameters, activations and ONNX Runtime time (layer_cost), paired
timing of files (timing), and the inspect report that puts significance and cost side by side (inspection).
A job: imports lit.onnx.io, lit.apply and below.
"""
