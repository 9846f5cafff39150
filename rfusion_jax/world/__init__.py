"""rfusion_jax.world"""
