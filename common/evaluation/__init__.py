"""Evaluations of trained agents: the thesis protocols (zero-shot success; fine-tuning transfer)."""
