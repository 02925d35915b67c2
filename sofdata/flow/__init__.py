"""Optical-flow estimators and the flow stage."""

from sofdata.flow.base import (
    Estimator,
    available_estimators,
    estimator_options,
    load_estimator,
    needs_gpu,
    resolve_estimator,
    worker_options,
)

__all__ = ["Estimator", "available_estimators", "estimator_options", "load_estimator", "needs_gpu",
           "resolve_estimator", "worker_options"]
