"""Every decoder survives malformed, non-finite, out-of-range and oversized input (a few
thousand cases here; `./run.sh bench fuzz_decoders` runs 100,000+ per decoder)."""

import numpy as np
from helpers import fuzz
from hypothesis import given, settings
from hypothesis import strategies as st

seeds = st.integers(min_value=0, max_value=2**32 - 1)


@settings(max_examples=60)
@given(seeds)
def test_tello_state_packets(seed):
    rng = np.random.default_rng(seed)
    for _ in range(50):  # 3,000 packets
        fuzz.check_tello_packet(fuzz.tello_packet(rng))


@given(st.binary(max_size=2048))
def test_tello_state_arbitrary_bytes(data):
    fuzz.check_tello_packet(data)


@settings(max_examples=40)
@given(seeds)
def test_mission_files(seed):
    rng = np.random.default_rng(seed)
    for _ in range(25):  # 1,000 mutated mission files
        fuzz.check_mission_text(fuzz.mission_text(rng))


@given(st.text(max_size=400))
def test_mission_arbitrary_text(text):
    fuzz.check_mission_text(text)


@settings(max_examples=30)
@given(seeds)
def test_mocap_frames(seed):
    rng = np.random.default_rng(seed)
    fz = fuzz.MocapFuzzer()
    for _ in range(60):  # 1,800 frames
        fz.check(fz.frame(rng))
    assert fz.adapter.rejected() > 0  # the bad ones were counted, not passed on


@settings(max_examples=20)
@given(seeds)
def test_no_setpoint_with_a_nan_ever_leaves(seed):
    rng = np.random.default_rng(seed)
    fz = fuzz.PipelineFuzzer()
    for _ in range(60):  # 1,200 steps
        fz.check(fz.case(rng))
