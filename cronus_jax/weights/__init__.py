"""Importers that turn published checkpoints into cronus_jax parameter trees."""
