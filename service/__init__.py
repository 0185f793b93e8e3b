"""The GDN grasp service (see service/README.md)."""

import os

# Idle OpenMP workers sleep instead of spinning: on a shared or oversubscribed CPU a spinning
# worker holds the core the next inference needs (4-5x slower detections measured on a busy
# 2-core machine). Set here, before any service module imports torch; OMP_WAIT_POLICY=ACTIVE overrides.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# numpy's BLAS (the post-processing's matrix products) on one thread, as torch: its own thread pool
# would compete with torch's and with the machine's other work. Set before anything imports numpy.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
