"""transfer: pretrain an ObjectNav agent in one simulator, adapt it to another, compare agents."""

import os

# Before torch is imported anywhere: OpenMP's default busy-wait keeps idle torch threads
# spinning, which on a 2-core machine starves the CPU renderers (lavapipe for SAPIEN in the same
# process, TinyRenderer in sampler workers). Measured: an in-process smoke adapt in sapien-scenes
# took 25-30 s with spinning threads, 2.2-2.8 s with PASSIVE. A user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
