"""rfusion_jax.sensors"""
