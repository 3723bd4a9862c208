"""Supervised training, evaluation and inference (the active loop builds on them)."""
