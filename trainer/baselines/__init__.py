"""Continual-learning baselines that need their own state: EWC and PackNet."""
