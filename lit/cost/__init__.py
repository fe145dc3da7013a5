"""What a model costs: per-layer MACs, parameters and activations counted (counting), ONNX Runtime time per
layer measured (ort_profile), timing in alternating blocks and named regimes (timing), the narrowing ceiling (ceiling), and the inspect
report that presents significance and cost side by side (inspection).
A job: imports lit.onnx.io, lit.apply and below.
"""
