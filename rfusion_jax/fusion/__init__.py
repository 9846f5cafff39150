"""rfusion_jax.fusion"""
