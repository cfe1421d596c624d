"""The landmark interface shared by the template, the generated heads and the detection:
the 18 names (landmarks.json, templates/hm08_landmarks.json and the analysis use them)
and the definition of neck_start. One home, so the template's landmarks and a target's
are defined alike."""

from __future__ import annotations

LANDMARK_NAMES = (
    "head_top", "nose_bridge", "nose_tip", "subnasale", "upper_lip", "lower_lip", "chin",
    "neck_start", "side_extreme_left", "side_extreme_right", "eye_inner_left",
    "eye_inner_right", "eye_outer_left", "eye_outer_right", "mouth_corner_left",
    "mouth_corner_right", "alar_left", "alar_right",
)

#: neck_start: the front-most profile point this far below the chin (canonical metres, paper)
NECK_DROP_M = 0.02
