"""rfusion_jax.radio"""
