"""qrainbow_jax."""
