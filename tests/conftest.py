import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")  # a hub call would otherwise retry for ~47 s
