"""Simulation utilities: a pure-JAX ray caster for MuJoCo / MJX scenes (``cronus_jax.sim.render``)."""
