"""Experiments: the default prediction study (``stgpao demo`` / ``stgpao run``) and the paper's sections 5.2–5.4."""
