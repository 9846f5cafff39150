"""rfusion_jax.agents"""
