"""What a model costs: per-layer MACs, parameters and activations counted (counting), ONNX Runtime time per
layer measured (ort_profile), paired timing of files (timing), the narrowing ceiling (ceiling), and the inspect
report that presents significance and cost side by side (inspection).
A job: imports lit.onnx.io, lit.apply and below.
"""
