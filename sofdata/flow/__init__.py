"""Optical-flow estimators and the flow stage."""

from sofdata.flow.base import Estimator, available_estimators, load_estimator

__all__ = ["Estimator", "available_estimators", "load_estimator"]
