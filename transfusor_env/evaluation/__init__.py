"""Evaluation: coverage c1/c2 (the paper's Table 2), realism, controllability, figures."""

from transfusor_env.evaluation.coverage import coverage_by_class, nearest_ade, pairwise_ade
from transfusor_env.evaluation.protocol import Protocol, data_ceiling, evaluate, evaluate_sampler
from transfusor_env.evaluation.realism import controllability, feasibility, features, memorisation

__all__ = [
    "Protocol",
    "controllability",
    "coverage_by_class",
    "data_ceiling",
    "evaluate",
    "evaluate_sampler",
    "feasibility",
    "features",
    "memorisation",
    "nearest_ade",
    "pairwise_ade",
]
