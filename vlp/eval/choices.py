"""The evaluation's named choices, one list each: the protocols and the reference baselines. Standard
library only, so the commands' --help lists them without loading numpy."""
from __future__ import annotations

PROTOCOLS = ("stp3", "uniad", "vad", "pdms")  # evaluate --protocol (vlp/eval/evaluate.py; vad: vlp/eval/vad_metric.py;
#                                              pdms: NAVSIM's PDM score, vlp/eval/pdms.py, its own columns)
L2_PROTOCOLS = PROTOCOLS[:3]  # the open-loop L2 / collision ones: experiment --protocol (PDMS there: experiment --pdms)
BASELINES = ("const-vel", "const-vel-yaw", "ego-mlp", "ego-mlp-full")  # evaluate --baseline (vlp/eval/baselines.py)
PDMS_BASELINES = ("gt", "pdm-ref")  # evaluate --baseline too: the GT future, the PDM score's reference (vlp/eval/pdms.py)
DRIVE_PLANNERS = ("expert", "const-vel", "ego-mlp", "ego-mlp-full")  # drive --baseline (vlp/eval/drive.py)
