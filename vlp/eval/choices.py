"""The evaluation's named choices, one list each: the protocols and the reference baselines. Standard
library only, so the commands' --help lists them without loading numpy."""
from __future__ import annotations

PROTOCOLS = ("stp3", "uniad", "vad")  # evaluate --protocol (vlp/eval/evaluate.py; vad: vlp/eval/vad_metric.py)
BASELINES = ("const-vel", "const-vel-yaw", "ego-mlp", "ego-mlp-full")  # evaluate --baseline (vlp/eval/baselines.py)
