"""Deciding what goes: criteria, the usage backtrace, the planner (thresholds, rounding, budgets), the plan as
data, MAC and parameter counts, explain. Imports lit.graph.channel_graph, lit.rules, lit.formats and the basics; never
builds a model.
"""
