"""FrameAssembler: the 60 Hz grid, interpolation, staleness, counters and site mapping."""

from __future__ import annotations

import numpy as np

from prosip.daemon.assembler import FrameAssembler, SiteMapping
from prosip.rotations import axis_angle_to_quat
from prosip.types import Sample

RATE = 1.0  # rad/s about y: the orientation at time t is Rot_y(t), the acceleration (t, 0, 0)


def sample(slot: int, t: float, sensor_id: str | None = None, site: int | None = -1) -> Sample:
    return Sample(sensor_id=sensor_id or f"s:{slot}", site=slot if site == -1 else site, device_time=t,
                  host_time=t + 0.002, quat=axis_angle_to_quat(np.array([0.0, RATE * t, 0.0])),
                  acc=np.array([t, 0.0, 0.0]))


def feed(asm: FrameAssembler, events, device: int = 0):
    frames = []
    for t, slot in sorted(events):
        frames += asm.add(sample(slot, t), device)
    return frames


def angle_y(quat: np.ndarray) -> float:
    return float(2 * np.arctan2(quat[2], quat[0]))


def test_mixed_rates_are_interpolated_onto_the_grid():
    events = [(k / 100, 0) for k in range(200)] + [(k / 60 + 0.004, s) for k in range(120) for s in range(1, 5)]
    events += [(k / 30 + 0.0025, 5) for k in range(60)]  # a 30 Hz pelvis sensor
    asm = FrameAssembler()
    frames = feed(asm, events)
    assert len(frames) >= 115 and [f.index for f in frames] == list(range(len(frames)))
    assert np.allclose(np.diff([f.time for f in frames]), 1 / 60, atol=1e-6)
    for f in frames[2:]:
        assert not f.stale.any()
        for slot in range(6):  # slerp/lerp of a constant-rate rotation is exact
            assert abs(angle_y(f.quat[slot]) - RATE * f.time) < 1e-9
            assert abs(f.acc[slot, 0] - f.time) < 1e-9
    status = asm.status()
    assert [s["rate_hz"] for s in status["sensors"]] == [100.0, 60.0, 60.0, 60.0, 60.0, 30.0]


def test_silent_sensor_is_held_and_flagged_then_recovers():
    events = [(k / 60, s) for k in range(240) for s in range(6) if not (s == 3 and 60 <= k < 180)]
    asm = FrameAssembler()
    frames = feed(asm, events)
    assert len(frames) == 240  # frames keep flowing while the right leg is silent
    stale = np.array([f.stale[3] for f in frames])
    assert not stale[:60].any() and stale[60:180].all() and not stale[180:].any()
    held = frames[100].quat[3]
    assert abs(angle_y(held) - RATE * 59 / 60) < 1e-9  # held: the last value, not extrapolated
    assert asm.status()["sensors"][3]["stale_frames"] == 120
    assert not np.array([f.stale[[0, 1, 2, 4, 5]] for f in frames]).any()


def test_late_and_dropped_samples_are_counted():
    asm = FrameAssembler(late_tolerance=0.02)
    frames = feed(asm, [(k / 60, s) for k in range(30) for s in range(6)])
    n = len(frames)
    asm.add(sample(2, 29 / 60))  # duplicate timestamp
    asm.add(sample(2, 10 / 60))  # out of order
    assert asm.dropped[2] == 2
    # slot 4 falls behind: the others move on, its samples arrive after their ticks went out
    for k in range(30, 40):
        for s in (0, 1, 2, 3, 5):
            frames += asm.add(sample(s, k / 60))
    frames += asm.add(sample(4, 31 / 60))
    assert asm.late[4] == 1 and len(frames) > n


def test_site_mapping_by_device_and_sensor_id():
    mapping = SiteMapping(device_sites={1: 4}, sensor_sites={"imu-a": 0})
    asm = FrameAssembler(mapping)
    asm.add(sample(0, 0.0, sensor_id="imu-a", site=None))  # by sensor id
    asm.add(sample(0, 0.0, sensor_id="x", site=None), device=1)  # by device: head
    asm.add(sample(0, 0.0, sensor_id="nobody", site=None))  # unmapped
    assert asm.sensor_ids()[0] == "imu-a" and asm.sensor_ids()[4] == "x" and asm.unmapped == 1


def test_clock_jump_resyncs_the_grid():
    asm = FrameAssembler()
    frames = feed(asm, [(k / 60, s) for k in range(30) for s in range(6)])
    frames += feed(asm, [(100 + k / 60, s) for k in range(30) for s in range(6)])  # device clock jumped 100 s
    assert asm.resyncs == 1 and len(frames) == 60  # no 6000 filler frames
    assert frames[30].time == 100.0 and not frames[30].stale.any()


def test_absurd_values_are_rejected_not_assembled():
    asm = FrameAssembler()
    bad = [Sample("s:1", 1, 0.0, 0.0, np.array([np.nan, 0, 0, 0]), np.zeros(3)),
           Sample("s:1", 1, 0.0, 0.0, np.array([3.0, 0, 0, 0]), np.zeros(3)),
           Sample("s:1", 1, 0.0, 0.0, np.array([1.0, 0, 0, 0]), np.array([np.inf, 0, 0]))]
    for s in bad:
        assert asm.add(s) == []
    assert asm.rejected[1] == 3 and asm.samples[1] == 0 and asm.status()["sensors"][1]["rejected"] == 3


def test_a_second_sensor_for_a_site_is_refused_until_the_first_goes_quiet():
    """Two sensors feeding one site would interleave two bodies: the second one's samples are refused and
    counted (status 'conflicts'), the first stays; after TAKEOVER_AFTER s of silence the second takes over."""
    from prosip.daemon.assembler import TAKEOVER_AFTER

    asm = FrameAssembler()
    for k in range(30):
        t = k / 60
        for slot in range(6):
            asm.add(sample(slot, t), 0)
        asm.add(sample(4, t + 0.001, sensor_id="other:head"), 1)  # a second device says it is the head too
    assert asm.conflicts.tolist() == [0, 0, 0, 0, 30, 0] and asm.samples[4] == 30
    assert asm.conflict(4) == ((0, "s:4"), (1, "other:head")) and asm.conflict(3) is None
    assert asm.status()["sensors"][4]["conflicts"] == 30 and asm.sensor_ids()[4] == "s:4"
    late = 29 / 60 + TAKEOVER_AFTER + 0.1  # the first head sensor went quiet: the other one takes the site
    asm.add(sample(4, late, sensor_id="other:head"), 1)
    assert asm.sensor_ids()[4] == "other:head" and asm.conflicts[4] == 30 and asm.samples[4] == 31


def test_each_frame_carries_the_flags_of_the_samples_it_is_made_of():
    """Frames assembled in one batch each say which of their own samples the sensor flagged (the pipeline used
    to give every frame of a batch the flags of the batch's last sample)."""
    from dataclasses import replace

    asm = FrameAssembler()
    frames = []
    for k in range(60):  # every sensor on the grid; slot 2's sample of tick 10 clipped (SampleFlag.CLIPPED)
        for s in range(6):
            item = sample(s, k / 60)
            frames += asm.add(replace(item, flags=2) if (s, k) == (2, 10) else item)
    flagged = {f.index: f.flags.tolist() for f in frames if f.flags.any()}
    assert flagged == {10: [0, 0, 2, 0, 0, 0]}


def test_frames_say_which_grid_they_belong_to_across_a_clock_jump():
    """A resync (the clock jumped 10 s) starts a new epoch; frames of one batch from both sides of the jump say
    which side they are on, so the pipeline restarts its window at the first frame after the jump."""
    asm = FrameAssembler()
    events = [(t0 + k / 60, s) for t0 in (0.0, 10.0) for k in range(30) for s in range(6)]
    frames = feed(asm, events)
    epochs = [f.epoch for f in frames]
    assert asm.resyncs == 1 and epochs == sorted(epochs) and set(epochs) == {0, 1}
    first_after = epochs.index(1)
    assert frames[first_after].time >= 10 and all(f.time < 10 for f in frames[:first_after])
