"""rfusion_jax.bench"""
