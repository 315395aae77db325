"""Analysis layer: identification, diagnosis, tuning, frequency estimators, metrics."""
