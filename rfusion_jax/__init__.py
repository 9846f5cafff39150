"""rfusion_jax: RF-visual robotic retrieval (RFusion, SenSys 2021) in JAX and MuJoCo MJX.

Importing the package imports nothing heavy: no JAX, no MuJoCo. Subpackages that need JAX
(``world.piles``, ``sensors``' batched code, ``env``, ``agents``) import it themselves; ``fusion``,
``radio`` and ``runtime`` never do.
"""

__version__ = "0.1.0"
