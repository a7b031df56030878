"""A malformed pose message is skipped alone: by the capture reader (and so the exporter) and by prosip-vmc.

The daemon never sends such messages, but a capture copied from elsewhere or another publisher on the port
may: one bad record must not cost the whole export (or stop the relay) with a traceback.
"""

from __future__ import annotations

import logging
import socket

import msgpack
import numpy as np
import pytest
from clients_support import FakeDaemon, pose_message, wave_pose

from prosip.clients.export_motion import main as export_main
from prosip.clients.posestream import CaptureWriter, decode_pose, read_capture
from prosip.clients.vmc import VmcSender, relay
from prosip.errors import ContractError
from prosip.motion.bvh import read_bvh

FRAMES, BAD_SEQ = 30, 15

#: (change to one pose message, what the skip report names)
BAD_MESSAGES = [
    ({"trans": ["a", "b", "c"]}, "'trans'"),
    ({"trans": "abc"}, "'trans'"),
    ({"trans": [[0.1], [0.9, 0.0]]}, "'trans'"),  # ragged
    ({"seq": float("nan")}, "'seq'"),
    ({"seq": float("inf")}, "'seq'"),
    ({"seq": 15.5}, "'seq'"),
    ({"t": float("nan")}, "'t'"),
    ({"stale": [[False], [True, False]]}, "'stale'"),
    ({"pose": [1e300] * 72}, "'pose'"),  # finite, but no rotation
]
IDS = ["trans-strings", "trans-string", "trans-ragged", "seq-nan", "seq-inf", "seq-fraction", "t-nan",
       "stale-ragged", "pose-huge"]


def walking(seq: int) -> dict:
    """A good pose message whose pelvis walks along x, so a skipped frame is filled back exactly."""
    return pose_message(seq, seq / 60, wave_pose(seq / 60), trans=np.array([0.01 * seq, 0.9, 0.0]))


@pytest.mark.parametrize(("change", "field"), BAD_MESSAGES, ids=IDS)
def test_decode_pose_refuses_it_with_a_contract_error(change, field):
    with pytest.raises(ContractError, match=field):
        decode_pose({**walking(BAD_SEQ), **change})


@pytest.mark.parametrize(("change", "field"), BAD_MESSAGES, ids=IDS)
def test_export_skips_the_bad_record_and_reports_it(tmp_path, caplog, change, field):
    capture, out = tmp_path / "take.posestream", tmp_path / "take.bvh"
    with CaptureWriter(capture, "test") as writer:
        for seq in range(FRAMES):
            writer.write("pose", {**walking(seq), **change} if seq == BAD_SEQ else walking(seq))
    stream = read_capture(capture)
    assert [p.seq for p in stream.poses] == [s for s in range(FRAMES) if s != BAD_SEQ]
    with caplog.at_level(logging.WARNING):
        assert export_main([str(capture), "-o", str(out)]) == 0
    report = [r.getMessage() for r in caplog.records if "exported the intact part" in r.getMessage()]
    assert len(report) == 1 and "1 damaged region(s) skipped" in report[0], caplog.text
    assert f"record {BAD_SEQ + 1}: pose message field {field}" in report[0]
    motion = read_bvh(out)
    assert len(motion) == FRAMES  # the skipped frame is filled in on the seq grid, from its neighbours
    np.testing.assert_allclose(motion.root_pos[:, 0], 0.01 * np.arange(FRAMES), atol=1e-6)


def test_a_seq_far_from_the_others_is_refused_in_one_line(tmp_path, capsys):
    """A valid but absurd seq (10^15 among 0..29) would ask the gap filling for 10^15 frames: the export names
    the jump instead of running out of memory."""
    capture, out = tmp_path / "take.posestream", tmp_path / "take.bvh"
    with CaptureWriter(capture, "test") as writer:
        for seq in range(FRAMES):
            writer.write("pose", {**walking(seq), "seq": 10**15} if seq == BAD_SEQ else walking(seq))
    assert export_main([str(capture), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(capture) in err[0] and "pose seq jumps from 29 to 1000000000000000" in err[0]
    assert not out.exists()


class Publisher(FakeDaemon):
    """The fake daemon's socket and thread, sending over and over one bad pose message and then a good one."""

    def __init__(self, bad: dict) -> None:
        super().__init__()
        self._bad = msgpack.packb(bad)

    def _run(self) -> None:
        seq = 0
        while not self._stop.is_set():
            self._sock.send_multipart([b"pose", self._bad])
            self._sock.send_multipart([b"pose", msgpack.packb(walking(seq))])
            seq += 1
            self._stop.wait(0.01)


@pytest.mark.parametrize(("change", "field"), BAD_MESSAGES[:5], ids=IDS[:5])
def test_vmc_relay_drops_the_bad_messages_and_sends_the_good(caplog, change, field):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as receiver, Publisher({**walking(BAD_SEQ), **change}) \
            as publisher, caplog.at_level(logging.WARNING):
        receiver.bind(("127.0.0.1", 0))
        receiver.settimeout(5.0)
        sender = VmcSender("127.0.0.1", receiver.getsockname()[1])
        assert relay(publisher.endpoint, sender, max_frames=5, idle_timeout_s=10) == 5
        assert receiver.recv(65536).startswith(b"#bundle")  # the good frames went out
    assert f"pose message field {field}" in caplog.text
