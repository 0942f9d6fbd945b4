"""Motion round trip (trajectory -> actions -> bicycle rollout) on recorded vehicles."""

from __future__ import annotations

import numpy as np
import pytest

from _realdata import recording
from diffusearch.data.roundtrip import roundtrip_errors, summarize
from diffusearch.data.scenes import draw_scenes

# SinD is recorded at 0.5 s and its headings deviate from the direction of motion by up to
# ~0.1 rad (p90), so its share within 0.2 m is lower; docs/DATA.md reports the full data set.
MIN_SHARE = {"highD": 0.95, "SinD": 0.8}


@pytest.mark.parametrize("ds", ["highD", "SinD"])
def test_recorded_vehicles_round_trip_within_20cm(data_dir, ds):
    scenes = draw_scenes(recording(data_dir, ds), max_future_steps=80, stride_s=2.0)
    assert len(scenes) >= 20
    s = summarize(roundtrip_errors(scenes))
    assert s["median_m"] < 0.2
    assert s["share_within"] >= MIN_SHARE[ds], s
    assert np.isfinite(s["max_m"])
