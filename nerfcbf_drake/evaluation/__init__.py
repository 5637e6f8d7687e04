"""Ground truth: the swept-path collision check, the evaluator, the step log and a run's metrics."""
