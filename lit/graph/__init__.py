"""The model as a graph: torch.fx tracing at the example input (tracing, example_tracer), the channel graph
(channel_graph, channels: ids, classes, frozen reasons), the layer kinds and channels dead at their producer.
Imports lit.formats and the basics; the op rules (lit.rules) sit beside it.
"""
