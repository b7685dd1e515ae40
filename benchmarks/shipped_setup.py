"""The shipped closed-loop setup beside ``reference/mural_pp_drive.safetensors``: the latency
profile and the tracker's detector-velocity noise its tables were measured and judged with.

One place for the benchmarks that run it (a ship changes them here); imported as a sibling
module, as ``provenance``.
"""

from __future__ import annotations

from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
#: ``mural calibrate --samples 100 --passes 3`` of the previous model at the same eight sizes;
#: the weights differ, so it is used with ``--force-latency``.
PROFILE = RESULTS / "stage_mix_recal" / "profile_b_eight_slots.json"
#: The previous model's measured mAVE (m/s), which every candidate was judged with.
VEL_SIGMA = 2.567545307631307
