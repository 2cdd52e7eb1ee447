"""DeepCollide's RQ worker: job functions (`worker.jobs`), entry point (`python -m worker`).

Thin by design: the work is `deepcollide_core.pipeline`; this package only moves it through
the queue. Nothing here imports torch at import time, because RQ forks a work horse per job
from this process and a parent that initialised torch/CUDA breaks its forked children.
"""
