"""Analysis layer: identification, diagnosis, tuning, frequency estimators, metrics."""

__all__ = []
