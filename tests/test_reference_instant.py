"""The instant a cloud represents (docs/reconstruction.md "Which instant a cloud represents").

A cloud is the surface at the mean exposure of its codec's output phase frames (the frames its
geometry comes from): stats ``reference_frame`` (fractional frame index), ``reference_s`` and,
in the stream header, ``reference_frame`` and ``reference_device_us`` (the mean of those frames'
device timestamps).  The rule follows the frames wherever the sequence puts them.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from hil_sim.render import simulate_capture
from hil_sim.rig import default_rig, scaled_rig
from scanner.codecs import reference_timestamp
from scanner.codecs.heterodyne import heterodyne_sequence
from scanner.codecs.stereo_phase import stereo_phase_sequence
from scanner.patterns import Sequence, default_pattern_set
from scanner.reconstruct import Reconstructor, ReconstructParams


def _phase_first(seq: Sequence) -> Sequence:
    """The default phase + Gray set with its 8 phase frames moved to the front (frames 0..7)."""
    doc = copy.deepcopy(seq.doc)
    frames = doc["frames"]
    doc["frames"] = [f for f in frames if f["kind"] == "phase"] + [f for f in frames if f["kind"] != "phase"]
    return Sequence.from_dict(doc)


def test_reference_frames_are_the_output_phase_frames_of_each_codec() -> None:
    seq = default_pattern_set(1280, 800).sequence()  # white, black, 8 Gray, 8 phase frames
    assert len(seq) == 18 and seq.codec.reference_frames(seq) == tuple(range(10, 18))
    assert seq.codec.reference_frame(seq) == 13.5
    moved = _phase_first(seq)
    assert moved.codec.reference_frames(moved) == tuple(range(8))
    assert moved.codec.reference_frame(moved) == 3.5
    het = heterodyne_sequence(1280, 800)
    assert het.codec.reference_frames(het) == tuple(range(12))  # all three sets are output
    st = stereo_phase_sequence(1280, 800)
    assert st.codec.reference_frame(st) == pytest.approx((len(st) - 1) / 2.0)
    # the sequence's middle, when asked for, is the mean of every frame
    rig = default_rig()
    r = Reconstructor(rig, seq, params=ReconstructParams(motion_reference="middle"))
    assert r.reference_frame == 8.5 and r.reference_frames == tuple(range(18))
    with pytest.raises(Exception, match="motion_reference"):
        ReconstructParams(motion_reference="first")


def test_reference_timestamp_is_the_mean_of_the_reference_frames_stamps() -> None:
    ts = [1000 + 8333 * i + (i * i) % 7 for i in range(18)]  # a jittered 120 fps clock, us
    assert reference_timestamp(tuple(range(10, 18)), ts) == round(float(np.mean(ts[10:18])))
    assert reference_timestamp((0, 1), None) is None
    assert reference_timestamp((0, 17), ts[:10]) is None  # not one stamp per frame
    assert reference_timestamp((0, 1), ["a", "b"]) is None
    assert reference_timestamp((0, 1), [float("nan"), 1.0]) is None


def test_a_capture_whose_phase_frames_are_at_a_known_time_states_that_instant() -> None:
    """A still plane captured with the phase frames first, device stamps on an uneven clock:
    the cloud and the stream header state the phase frames' mean (frame 3.5, their stamps'
    mean), not the sequence's middle."""
    from daemon.processing import default_processor

    rig = scaled_rig(default_rig(), 0.25)
    assert rig.projector is not None
    seq = _phase_first(default_pattern_set(rig.projector.width, rig.projector.height).sequence())
    res = simulate_capture("plane", 400, seed=2, rig=rig, pattern_set=seq)
    ts = [5_000_000 + 8333 * i + (3000 if i >= 4 else 0) for i in range(len(seq))]  # a late frame 4..
    res.capture.metadata["device_timestamps_us"] = ts
    res.capture.metadata["fps"] = 100.0

    class _Unit:
        calibration = res.capture.calibration

        def reconstructor(self, calib, s, bit_depth, params=None):
            return Reconstructor(calib, s, bit_depth, params)

    cloud, info = default_processor(_Unit(), res.capture)
    assert len(cloud) > 1000
    assert info["reference_frame"] == 3.5 == info["stats"]["reference_frame"]
    assert info["stats"]["reference_s"] == pytest.approx(0.035)  # at the capture's 100 fps
    assert info["reference_device_us"] == round(float(np.mean(ts[:8])))
    assert info["reference_device_us"] != round(float(np.mean(ts)))
