"""rfusion_jax.eval"""
