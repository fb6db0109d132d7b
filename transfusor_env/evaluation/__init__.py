"""Evaluation: coverage c1/c2 (the paper's Table 2), realism, controllability, figures."""

from transfusor_env.evaluation.coverage import coverage_by_class, nearest_ade, pairwise_ade
from transfusor_env.evaluation.protocol import Protocol, data_ceiling, evaluate, evaluate_sampler
from transfusor_env.evaluation.realism import controllability, feasibility, features, memorisation
from transfusor_env.evaluation.report import format_csv, format_markdown
from transfusor_env.evaluation.results import EvaluationReport

__all__ = [
    "EvaluationReport",
    "Protocol",
    "controllability",
    "coverage_by_class",
    "data_ceiling",
    "evaluate",
    "evaluate_sampler",
    "feasibility",
    "features",
    "format_csv",
    "format_markdown",
    "memorisation",
    "nearest_ade",
    "pairwise_ade",
]
