"""rfusion_jax.env"""
