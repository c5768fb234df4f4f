import os

# Faster XLA CPU code for vmapped MJX and the closed loop; must precede the jax import.
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")
