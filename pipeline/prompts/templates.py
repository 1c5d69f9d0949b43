"""The prompt templates' phrases and field groups (the module docstring of `pipeline.prompts` shows
the templates). Changing any template string must bump TEMPLATE_VERSION (the rebuild fingerprint)."""
from __future__ import annotations

from vlp.core.contracts import PROMPT_KINDS


TEMPLATE_VERSION = 2  # 2: compact foreground template (no commas, no unit on the size)
DROPS = {"full": None, "no-label": "label", "no-bbox": "bbox", "no-traj": "traj", "no-command": "command"}
# field groups each prompt kind holds (a variant dropping any other group equals `full`)
GROUPS = {
    ("alp", "ego"): ("label", "bbox", "traj"),
    ("alp", "fg"): ("label", "bbox", "traj"),
    ("alp", "lane"): ("label", "bbox"),
    ("slp", "ego"): ("command", "traj"),
}
KINDS = PROMPT_KINDS  # build order: alp/ego, alp/fg, alp/lane, slp/ego (vlp/core/contracts.py)
LABEL_PHRASES = {  # detection class -> noun phrase
    "barrier": "a barrier",
    "bicycle": "a bicycle",
    "bus": "a bus",
    "car": "a car",
    "construction_vehicle": "a construction vehicle",
    "motorcycle": "a motorcycle",
    "pedestrian": "a pedestrian",
    "traffic_cone": "a traffic cone",
    "trailer": "a trailer",
    "truck": "a truck",
}
LANE_PHRASES = {
    "lane_divider": "a lane divider",
    "road_divider": "a road divider",
    "ped_crossing": "a pedestrian crossing",
    "boundary": "a road boundary",
}
COMMAND_PHRASES = {"left": " will turn left", "right": " will turn right", "straight": " will go straight"}
NO_LABEL_AGENT = "an object"
NO_LABEL_LANE = "a map element"
EGO_LABEL = "the ego car"
SLP_SUBJECT = "the ego car"
