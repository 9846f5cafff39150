"""rfusion_jax.runtime"""
