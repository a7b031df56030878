"""Real time under load: a model slower than the frame rate, a subscriber that never reads.

The daemon must drop work, not fall behind: when inference cannot keep up it runs the newest frame
and counts (and marks) the frames it skipped, so the added latency stays bounded; a slow subscriber
never slows the publisher. The injected slow inference sleeps in place of ONNX Runtime's call: the
CPU starvation a busy machine causes, made deterministic.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import truth_support
import zmq
from truth_support import LivePipeline, mock_calibration

from prosip.daemon.config import DaemonConfig, DeviceConfig
from prosip.daemon.pipeline import Pipeline
from prosip.drivers import base


class SlowSession:
    """An ONNX Runtime session whose every call takes at least `seconds` (a starved CPU)."""

    def __init__(self, session, seconds: float) -> None:
        self.session = session
        self.seconds = seconds
        self.calls = 0

    def run(self, *args, **kwargs):
        self.calls += 1
        time.sleep(self.seconds)
        return self.session.run(*args, **kwargs)

    def run_with_iobinding(self, *args, **kwargs):  # streaming graphs' calls (prosip.poser.KeptStateCall)
        self.calls += 1
        time.sleep(self.seconds)
        return self.session.run_with_iobinding(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.session, name)


@pytest.fixture
def gated(monkeypatch):
    monkeypatch.setitem(base.DEVICE_FACTORIES, "gated", "truth_support:open_gated")
    truth_support.GATED.clear()
    yield truth_support.GATED


def _config(model, tmp_path, **overrides) -> DaemonConfig:
    cal = tmp_path / "cal.json"
    mock_calibration(cal)
    return DaemonConfig(devices=[DeviceConfig("gated")], model=model, calibration=cal, **overrides)


def _stream_with_slow_inference(cfg: DaemonConfig, seconds: float) -> tuple[list[dict], dict, Pipeline]:
    pipeline = Pipeline(cfg)
    pipeline.poser.session = SlowSession(pipeline.poser.session, 0.045)  # 45 ms per pose, 16.7 ms per frame
    with LivePipeline(cfg, pipeline) as live:
        assert live.wait_for(lambda lp: len(lp.poses) > 5, 10.0)
        time.sleep(seconds)
        poses, status = list(live.poses), live.status()
    assert not live.errors
    return poses, status, pipeline


def assert_latency_bounded(poses: list[dict]) -> None:
    """Skipping keeps the latency to a few inference times: it does not grow with the run. Without skipping
    (the baseline test below) the same load puts the stream over a second behind, so the bounds are loose enough
    for a busy machine and still far from what falling behind gives."""
    t = np.array([p["t"] for p in poses])
    latency = np.array([p["latency_ms"] for p in poses])
    assert t[-1] - t[0] >= 2.0, (t[0], t[-1])
    first, last = np.median(latency[t <= t[0] + 1.0]), np.median(latency[t >= t[-1] - 1.0])
    assert last <= 2 * first + 100, (first, last)  # it does not grow without bound
    assert np.percentile(latency, 95) < 800, np.percentile(latency, 95)  # inference times, not seconds behind


def test_slow_inference_skips_to_the_newest_frame_and_latency_stays_bounded(tiny_model_path, tmp_path,
                                                                           gated) -> None:
    poses, status, pipeline = _stream_with_slow_inference(_config(tiny_model_path, tmp_path), 3.0)
    assert_latency_bounded(poses[5:])
    skipped = np.array([p["skipped"] for p in poses])
    assert status["skipped"] >= 60 and skipped.sum() <= pipeline.skipped and skipped.max() >= 1  # marked
    seqs = [p["seq"] for p in poses]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # seq counts published poses: no gaps
    assert status["frames"] >= status["poses"] + status["skipped"] - 10


def test_without_skipping_the_same_load_falls_behind(tiny_model_path, tmp_path, gated) -> None:
    """The baseline of the test above: inferring every frame, latency grows with the backlog."""
    poses, status, _ = _stream_with_slow_inference(_config(tiny_model_path, tmp_path, skip_frames=False), 3.0)
    assert status["skipped"] == 0 and all(p["skipped"] == 0 for p in poses)
    assert poses[-1]["latency_ms"] > 1000  # over a second behind after three seconds


def test_a_subscriber_that_never_reads_does_not_slow_the_publisher(tiny_model_path, tmp_path, gated) -> None:
    cfg = _config(tiny_model_path, tmp_path, sndhwm=10, wait_subscriber=10.0)  # the reader gets seq 0 on
    with LivePipeline(cfg) as live:
        stuck = live.ctx.socket(zmq.SUB)  # subscribes, then never calls recv
        stuck.setsockopt(zmq.RCVHWM, 1)
        stuck.setsockopt(zmq.RCVBUF, 4096)
        stuck.setsockopt(zmq.SUBSCRIBE, b"")
        stuck.connect(live.endpoint)
        try:
            assert live.wait_for(lambda lp: len(lp.poses) > 10, 10.0)
            start, t0 = len(live.poses), time.monotonic()
            time.sleep(3.0)
            rate = (len(live.poses) - start) / (time.monotonic() - t0)
            latency = np.array([p["latency_ms"] for p in live.poses[start:]])
            subscribers = live.status()["publisher"]["subscriptions"]
        finally:
            stuck.close(linger=0)
    assert subscribers == 2
    assert rate > 30, rate  # the reading subscriber still gets the stream (60 Hz; a busy machine may skip)
    assert np.percentile(latency, 95) < 50, np.percentile(latency, 95)
    seqs = [p["seq"] for p in live.poses]
    assert seqs == list(range(0, len(seqs)))  # and loses nothing: gap-free from the first pose,
    published = live.status()["poses"]  # statuses follow the poses they count on the same socket
    assert published > 0 and len(seqs) >= published, (len(seqs), published)  # every published pose received
    assert not live.errors


def test_skipped_poses_still_move_the_root_their_frames_worth(tiny_model_path, tmp_path, gated) -> None:
    """Behind real time the daemon skips poses, not frames: every frame after the window's warm-up is covered by
    exactly one root step (the one at the next pose), so the body's path is not shortened by the skips."""
    from prosip.models.translation import build_tiny_translation_onnx

    translation = tmp_path / "translation.onnx"
    build_tiny_translation_onnx(translation, seed=0)
    cfg = _config(tiny_model_path, tmp_path, translation=translation)
    pipeline = Pipeline(cfg)
    covered: list[int] = []
    step = pipeline.fuser.step

    def counting_step(joints, contact, velocity, frames=1):
        covered.append(frames)
        return step(joints, contact, velocity, frames=frames)

    pipeline.fuser.step = counting_step
    pipeline.poser.session = SlowSession(pipeline.poser.session, 0.045)  # 45 ms per pose, 16.7 ms per frame
    with LivePipeline(cfg, pipeline) as live:
        assert live.wait_for(lambda lp: len(lp.poses) > 5, 10.0)
        time.sleep(2.0)
        pipeline.stop()
    assert not live.errors
    assert pipeline.skipped >= 30 and max(covered) > 1  # it was behind, and steps spanned the skipped frames
    owed = len(covered) + pipeline.skipped - sum(covered)  # frames skipped after the last pose: its next step's
    assert 0 <= owed <= 5, owed
