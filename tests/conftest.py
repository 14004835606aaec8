import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a hub call would otherwise retry for ~47 s
os.environ.setdefault(
    "OMP_NUM_THREADS", "1"
)  # one thread per pytest-xdist worker: no oversubscription
