"""Metrics of a processed scene against a synthetic capture's ``ground_truth.json``."""

from insitu.evaluation.report import EvalReport, evaluate

__all__ = ["EvalReport", "evaluate"]
