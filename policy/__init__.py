"""The DP3 and Simple DP3 policy, trainer, evaluation and deployment API. Not implemented yet (issue #6)."""
