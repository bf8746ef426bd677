"""Data sources: the RLDS pipeline and an in-memory synthetic source."""
