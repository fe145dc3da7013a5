"""Acting on a plan: slicing the model (surgery), the proof (self_check, outputs), lit.prune's pipeline
(pruning) and the BatchNorm merge. Imports lit.plan.prune_plan and below.
"""
