"""The recorder against the emulated board with faults: nothing that survived the faults is lost
or written twice, every injected drop is reported as a gap, the recorder survives stalls and an
unplug, a crash loses at most a second, and the log loads as ``inemo:FILE`` in SI units."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from conftest import record_until

from fgfusion import datasets
from fgfusion.device import protocol as p
from fgfusion.device.emulator import R_FRD_SENSOR, Faults, InemoEmulator
from fgfusion.device.faultcheck import check
from fgfusion.io.inemo_log import read_log
from fgfusion.sim.thesis import simulate_thesis


@pytest.fixture(scope="module")
def sim():
    return simulate_thesis(3, duration_s=150.0, rate_hz=50.0)


@pytest.fixture(scope="module")
def faulty_run(sim, tmp_path_factory):
    """120 board seconds at 20x: garbage, drops, duplicates, cut frames, a short stall (a gap), a
    long stall (the recorder reopens), an unplug; the counter starts near the u16 wrap. (At 40x with
    a 0.2 s stall timeout a loaded CI machine once starved the reader long enough to look like a
    stall, so the recorder reopened mid-stream and lost 3 frames: a test artefact, not a 50 Hz one.)
    The long stall, 0.8 s here, is the recorder's stall timeout + backoff + a timed-out Stop +
    backoff: the retried Stop reaches the board a few frames after the stall ends, and under load
    once right after its first one (test_the_first_frame_after_a_hang_... makes that certain)."""
    path = str(tmp_path_factory.mktemp("rec") / "faulty.log")
    faults = Faults.parse("garbage=6,drop=0.01,dup=0.01,truncate=0.003,"
                          "stall=30:0.5;50:16,disconnect=80:4")
    emu = InemoEmulator(sim.imu, faults=faults, seed=5, speed=20, first_counter=65000)
    with emu:
        rec, summary = record_until(emu, path, 120.0, stall_timeout_s=0.4, cmd_timeout_s=0.3,
                                     reopen_backoff_s=0.05)
    return path, emu, summary


def test_every_surviving_frame_on_disk_once_and_every_drop_reported(faulty_run):
    path, emu, summary = faulty_run
    r = check(path, emu.sent)
    fates = r["fates"]
    # the run did exercise every fault
    for fate in ("ok", "dup", "dropped", "unverifiable", "truncated", "stalled"):
        assert fates.get(fate, 0) > 0, (fate, fates)
    assert r["ambiguous_payloads"] == 0, r
    assert r["foreign"] == 0, r
    assert r["written_twice"] == 0, (r, _twice(path, emu))
    # the missing frames and the events first: a long message is cut at its end
    assert r["missing_ok"] == 0 and r["must_be_on_disk"] > 4000, (_missing(path, emu), r)
    assert r["on_disk_but_faulted"] == 0, r
    assert r["gap_mismatch"] == 0, r
    assert r["drops_not_reported"] == 0 and r["drops_in_sessions"] >= fates["dropped"] - 5, r
    # the recorder saw and survived: a long stall (reopen) and the unplug; three sessions, or
    # more when a loaded machine delayed an ACK past the command timeout (the board then streams a
    # session the recorder did not see start: a counter discontinuity opens a session for it)
    assert summary.stalls >= 1 and summary.unplugs >= 1
    assert summary.sessions == 3 + summary.discontinuities + summary.late_starts, summary
    assert summary.duplicates >= fates["dup"] - 2
    assert summary.samples == r["samples_on_disk"]


def _twice(path, emu):
    from collections import Counter

    from fgfusion.device.faultcheck import _payload
    rows = read_log(path)["rows"]
    pls = [_payload(x, p.OutputMode()) for x in rows]
    by = {f.payload: f for f in emu.sent}
    return [(by[pl].slot, by[pl].fate, [tuple(rows[i, :4]) for i, q in enumerate(pls) if q == pl])
            for pl, n in Counter(pls).items() if n > 1 and pl in by]


def _missing(path, emu):
    from fgfusion.device.faultcheck import _payload
    on_disk = {_payload(x, p.OutputMode()) for x in read_log(path)["rows"]}
    lines = [ln[:90] for ln in open(path).read().splitlines() if ln.startswith(("E", "S"))]
    miss = [(f.slot, f.session, f.counter, f.fate) for f in emu.sent
            if f.fate in ("ok", "dup") and f.payload not in on_disk]
    return miss, emu.events, lines


class _FastBoard:
    """A port whose board answers each command at once and, on Start, has streamed its first
    frames before the host reads again: Start's ACK and frames 10, 11, … arrive in one read (what
    a loaded host sees; the emulator at 20x did it at load ~4)."""

    def __init__(self, first=10, burst=5, start_ack_delays_s=()):
        self.mode, self.first, self.counter, self.burst = p.OutputMode(), first, first, burst
        self.out, self.cmds = bytearray(), p.FrameParser(mode=None, accept_commands=True)
        self.streaming = False
        self.delays, self.start_at = list(start_ack_delays_s), None  # (a Start's ACK held back this long)
        self.held = bytearray()
        self.sent = []  # the counters streamed, per start

    def _frame(self):
        s = p.RawSample(self.counter, (1, 2, 3), (4, 5, 6), (7, 8, 9), pressure=10132, temperature=250)
        self.out += p.encode_data(self.mode, s)
        self.sent[-1].append(self.counter)
        self.counter += 1

    def _start(self):
        self.out += p.ack(p.MSG_START)
        self.streaming, self.counter, self.start_at = True, self.first, None
        self.sent.append([])
        for _ in range(self.burst):
            self._frame()

    def write(self, data, timeout=1.0):
        if self.start_at is not None:  # (what the host sends after it is read after the held ACK)
            self.held += data
            return
        for fr in self.cmds.feed(data):
            if fr.msg_id == p.MSG_START:
                delay = self.delays.pop(0) if self.delays else 0.0
                if delay:
                    self.start_at = time.monotonic() + delay
                else:
                    self._start()
                continue
            payload = {p.MSG_GET_OUTPUT: self.mode.encode(), p.MSG_FW_VERSION: b"fast board"}.get(fr.msg_id, b"")
            self.out += p.ack(fr.msg_id, payload)
            if fr.msg_id == p.MSG_STOP:
                self.streaming = False

    def read(self, n=4096, timeout=0.1):
        if self.start_at is not None and time.monotonic() >= self.start_at:
            self._start()
            held, self.held = bytes(self.held), bytearray()
            self.write(held)
        elif self.streaming:
            self._frame()
        else:
            time.sleep(0.001)
        data = bytes(self.out[:n])
        del self.out[:n]
        return data

    def close(self):
        pass


def test_frames_read_with_the_start_ack_are_the_sessions_first_samples(tmp_path):
    """A session opens at Start's ACK in stream order: the frames read with the ACK were ignored
    (counted as before the start; no gap could report them: lost silently — the faulty run's rare
    missing_ok 1-2 at a session's start under load)."""
    from fgfusion.device.recorder import Recorder

    path = str(tmp_path / "fast.log")
    rec = Recorder("fast", path, max_samples=20, open_port_fn=lambda _: _FastBoard(first=10))
    summary = rec.run()
    rows = read_log(path)["rows"]
    assert summary.ignored_before_start == 0 and summary.gaps == 0, summary
    assert rows[0, 2] == 10 and np.array_equal(rows[:, 2], 10 + np.arange(len(rows))), rows[:, 2]
    assert len(rows) == summary.samples >= 20


def test_a_start_ack_read_after_its_command_timed_out_starts_a_session(tmp_path):
    """A Start whose ACK the host reads only after the command's timeout (a loaded host): the board
    streams from then on, and the handshake is run again (whose Stop ends that stream). The frames
    in between are a session of their own, reported as a late start, not ignored (they were: lost
    with no gap, only counted as ignored before a start)."""
    from fgfusion.device.recorder import Recorder

    board = _FastBoard(first=10, start_ack_delays_s=(0.12,))
    path = str(tmp_path / "late.log")
    rec = Recorder("late", path, max_samples=40, cmd_timeout_s=0.05, reopen_backoff_s=0.01,
                   open_port_fn=lambda _: board)
    summary = rec.run()
    d = read_log(path)
    rows = d["rows"]
    assert summary.ignored_before_start == 0 and summary.gaps == 0 and summary.late_starts == 1, summary
    assert summary.sessions == len(board.sent) == 2 and [e[1] for e in d["events"]].count("late-start") == 1
    for sid, counters in zip((1, 2), board.sent):  # every frame streamed, in its session, once
        got = rows[rows[:, 0] == sid, 2].astype(int).tolist()
        assert got == counters[:len(got)] and len(got) >= len(counters) - 1, (sid, got, counters)


def test_counter_wrap_is_unwrapped(faulty_run):
    path, emu, _ = faulty_run
    d = read_log(path)
    rows = d["rows"]
    s1 = rows[rows[:, 0] == 1]
    assert s1[0, 2] >= 65000 and (s1[:, 2] < 1000).any()  # the u16 counter wrapped
    assert np.all(np.diff(s1[:, 1]) > 0) and s1[-1, 1] > 65536
    np.testing.assert_array_equal(s1[:, 1].astype(int) % 65536, s1[:, 2].astype(int))


def test_log_loads_in_si_and_matches_the_simulated_motion(faulty_run, sim):
    path, emu, _ = faulty_run
    seq = datasets.load(f"inemo:{path}:body=frd")[0]
    imu = seq.imu
    assert imu.frame == "FRD" and seq.nav_frame == "NED"
    assert np.all(np.diff(imu.t) > 0)
    # independent check of units, axes and the frame remap: back to the simulator's FRD samples
    by_payload = {f.payload: f for f in emu.sent}
    rows = read_log(path)["rows"]
    mode = p.OutputMode()
    from fgfusion.device.faultcheck import _payload
    slots = np.array([by_payload[_payload(r, mode)].slot for r in rows])
    k = slots % len(sim.imu)
    gyro_lsb = np.deg2rad(1 / 4.13)
    assert np.abs(imu.gyr - sim.imu.gyr[k]).max() <= 0.51 * gyro_lsb
    assert np.abs(imu.acc - sim.imu.acc[k]).max() <= 0.51 * 9.80665e-3
    # the magnetometer is held at its 30 Hz rate: within a frame or two of the output sample
    dm = np.min([np.abs(imu.mag - sim.imu.mag[np.maximum(k - j, 0)]).max(axis=1) for j in range(3)], axis=0)
    assert dm.max() <= 0.06  # µT: half an LSB of 1/1055 G or 1/950 G
    # the sensor frame as streamed: level at rest the accelerometer reads +g on z
    raw = datasets.load(f"inemo:{path}")[0]
    assert raw.imu.frame == "inemo-sensor"
    np.testing.assert_allclose(raw.imu.acc, imu.acc @ R_FRD_SENSOR.T, atol=1e-12)
    assert raw.imu.acc[:100, 2].mean() > 9.0
    # both time bases kept
    for key in ("host_t", "counter", "index", "session"):
        assert len(seq.meta[key]) == len(imu)
    assert len(seq.meta["gaps"]) > 10


def test_calibrated_mode_scales(sim, tmp_path):
    path = str(tmp_path / "cal.log")
    with InemoEmulator(sim.imu, seed=1, speed=20) as emu:
        _, summary = record_until(emu, path, 8.0, mode=p.OutputMode(raw=False), stall_timeout_s=1.0)
    assert summary.samples > 100
    seq = datasets.load(f"inemo:{path}:body=frd")[0]
    rows = read_log(path)["rows"]
    by_payload = {f.payload: f for f in emu.sent}
    from fgfusion.device.faultcheck import _payload
    k = np.array([by_payload[_payload(r, p.OutputMode(raw=False))].slot for r in rows]) % len(sim.imu)
    # whole °/s: the truncation to integers the manual warns about
    assert np.abs(seq.imu.gyr - sim.imu.gyr[k]).max() <= np.deg2rad(0.51)
    dm = np.min([np.abs(seq.imu.mag - sim.imu.mag[np.maximum(k - j, 0)]).max(axis=1) for j in range(3)], axis=0)
    assert dm.max() <= 0.051  # 1 mG = 0.1 µT: half an LSB, at the held 30 Hz sample


def test_appending_continues_the_session_numbering(sim, tmp_path):
    path = str(tmp_path / "two.log")
    with InemoEmulator(sim.imu, seed=6, speed=20) as emu:
        for _ in range(2):
            record_until(emu, path, emu.board_time_s + 3.0, stall_timeout_s=1.0)
    seqs = datasets.load(f"inemo:{path}:split_sessions=true")
    assert [s.name.rsplit("-s", 1)[1] for s in seqs] == ["1", "2"]
    assert all(len(s.imu) > 50 for s in seqs)
    assert check(path, emu.sent)["written_twice"] == 0


def test_crash_loses_at_most_one_second(sim, tmp_path):
    """SIGKILL the recording process: what reached the disk is all but the last second."""
    path = str(tmp_path / "crash.log")
    speed = 2.0  # the flush interval is wall time: "1 s" is 100 frames at 2x
    emu = InemoEmulator(sim.imu, seed=2, speed=speed)
    with emu:
        code = ("import sys; from fgfusion.device.recorder import Recorder; "
                f"Recorder({emu.port!r}, {path!r}).run()")
        proc = subprocess.Popen([sys.executable, "-c", code])
        deadline = time.monotonic() + 20
        while (not emu.sent or emu.board_time_s - emu.sent[0].slot / 50 < 3.0) and time.monotonic() < deadline:
            time.sleep(0.05)
        sent_before = len([f for f in emu.sent])
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    rows = read_log(path)["rows"]
    assert sent_before >= 100
    # ≤ 1 s of wall time at 50 Hz x speed (+ the frame held for look-ahead)
    assert len(rows) >= sent_before - 50 * speed - 2


def test_ctrl_c_leaves_a_complete_file(sim, tmp_path):
    path = str(tmp_path / "int.log")
    with InemoEmulator(sim.imu, seed=4, speed=2.0) as emu:
        proc = subprocess.Popen([sys.executable, "-m", "fgfusion.cli", "record", "--port", emu.port,
                                 "--out", path, "--quiet"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        deadline = time.monotonic() + 20
        while (not os.path.exists(path) or len(read_log(path)["rows"]) < 50) and time.monotonic() < deadline:
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err.decode()
    assert b"recorded" in out
    text = open(path, encoding="utf-8").read()
    assert text.endswith("\n") and text.rstrip("\n").splitlines()[-1].startswith("E,") \
        and ",end," in text.splitlines()[-1]
    r = check(path, emu.sent)
    assert r["foreign"] == 0 and r["written_twice"] == 0
    # everything the board sent before the Stop ACK is on disk
    assert r["missing_ok"] == 0


def test_the_emulator_removes_the_directory_it_made_and_keeps_a_given_one(tmp_path):
    """Each emulator without a ``link_dir`` makes a temporary directory for its port's link: closed,
    it leaves nothing behind (it left an empty fgfusion-inemo-* directory in the temporary directory per
    emulator); a directory the caller gave is the caller's and stays."""
    emu = InemoEmulator().open()
    made = os.path.dirname(emu.port)
    assert os.path.islink(emu.port)
    emu.close()
    assert not os.path.exists(made)
    given = InemoEmulator(link_dir=str(tmp_path)).open()
    given.close()
    assert tmp_path.is_dir() and not os.path.exists(given.port)


class _HangingBoard(_FastBoard):
    """A :class:`_FastBoard` that hangs after ``hang_after`` frames for ``hang_s`` (no frames, commands
    unread) while its counter runs on by ``jump``, and resumes when the first command after that
    reaches it: its first frame, then the command's reply. What the emulator does when the retried
    handshake's Stop reaches it one frame after a stall ends (the faulty run's 16 s stall at 20x is
    0.8 s, the recorder's stall timeout + backoff + command timeout + backoff: the Stop lands within
    a few frames of the stall's end, and under load once right after its first frame)."""

    def __init__(self, hang_after=10, hang_s=0.3, jump=100, **kw):
        super().__init__(**kw)
        self.hang_after, self.hang_s, self.jump = hang_after, hang_s, jump
        self.hang_until, self.hung = None, False

    def write(self, data, timeout=1.0):
        if self.hang_until is not None:
            if time.monotonic() < self.hang_until:
                return  # a hung board reads no commands
            self.hang_until = None
            self.counter += self.jump
            self._frame()  # its first frame after the hang, then the reply to the command
        super().write(data, timeout)

    def read(self, n=4096, timeout=0.1):
        if not self.hung and self.streaming and len(self.sent[-1]) == self.hang_after:
            self.hung, self.hang_until = True, time.monotonic() + self.hang_s
        if self.hang_until is not None:
            data = bytes(self.out[:n])  # what it sent before it hung, then nothing
            del self.out[:n]
            if not data:
                time.sleep(min(timeout, 0.005))
            return data
        return super().read(n, timeout)


def test_the_first_frame_after_a_hang_answered_by_the_retried_handshake_is_recorded(tmp_path):
    """A board resuming after a hang sends one frame (its counter run on past the look-ahead's
    64-step window) and then the reply to the Stop the recorder's retried handshake had just
    sent, so no frame follows to continue its counter. The parser dropped it: a whole frame the
    emulator counts "ok" (followed by an ACK) missing from disk with no gap to say so — the faulty
    run's rare missing_ok 1 next to a stall's close and reopen. It is the session's last sample,
    after a gap of the hang's slots."""
    from fgfusion.device.recorder import Recorder

    board = _HangingBoard(first=10, hang_after=10, hang_s=0.3, jump=100)
    path = str(tmp_path / "hang.log")
    rec = Recorder("hang", path, max_samples=30, stall_timeout_s=0.1, cmd_timeout_s=0.05,
                   reopen_backoff_s=0.01, open_port_fn=lambda _: board)
    summary = rec.run()
    d = read_log(path)
    rows = d["rows"]
    assert summary.stalls == 1 and summary.sessions == len(board.sent) == 2, summary
    first = board.sent[0]
    assert first[-1] == first[-2] + 1 + 100 and len(first) == 11, first
    got = rows[rows[:, 0] == 1, 2].astype(int).tolist()
    assert got == first, (got, first)  # every frame of the first session on disk, once
    assert [tuple(g[:3]) for g in d["gaps"]] == [(1, first[-2] + 1, 100)], d["gaps"]


def test_a_host_close_with_frames_in_flight_loses_none_of_them(sim):
    """What the accounting assumes: a frame the emulator wrote is either read by the host or, at the
    board's unplug, counted "lost". A host that closes the port with frames unread and reopens it
    finds them still there (the emulator holds the pty's slave open, so the host's close is not the
    tty's last: its input queue stays), so the emulator needs no word of the host's close."""
    from fgfusion.device.port import open_port

    with InemoEmulator(sim.imu, seed=7, speed=20) as emu:
        host = open_port(emu.port)
        for cmd in (p.cmd_connect(), p.cmd_set_output(p.OutputMode()), p.cmd_start()):
            host.write(cmd)
        got = bytearray()
        for _ in range(3):  # read a little, close with the board streaming on, wait, reopen
            t_end = time.monotonic() + 0.1
            while time.monotonic() < t_end:
                got += host.read(100, 0.01)
            host.close()
            time.sleep(0.2)  # ~200 frames written meanwhile
            host = open_port(emu.port)
        host.write(p.cmd_stop())
        par = p.FrameParser(mode=p.OutputMode())
        frames = par.feed(got)
        t_end = time.monotonic() + 5
        while not any(f.kind == "ack" and f.msg_id == p.MSG_STOP for f in frames) and time.monotonic() < t_end:
            frames += par.feed(host.read(4096, 0.05))
        host.close()
    data = [f.payload for f in frames + par.flush() if f.kind == "data"]
    sent = [f.payload for f in emu.sent]
    assert {f.fate for f in emu.sent} == {"ok"} and len(sent) > 500
    assert data == sent  # every frame the board wrote, in order, once


def test_the_emulators_first_frame_after_a_stall_followed_by_a_reply_reaches_the_host(sim):
    """The same crossing with the emulator itself, stepped slot by slot: a stall, its first frame
    after (the counter run on by 100), then the reply to a Stop the host sends just then. The
    emulator calls that frame "ok" (followed by a reply); the recorder's parser must yield it
    (it did not: the faulty run's "ok" frame missing from disk)."""
    from fgfusion.device.port import open_port

    emu = InemoEmulator(sim.imu, faults=Faults.parse("stall=1:2"), seed=3).open()
    try:
        host = open_port(emu.port)
        for cmd in (p.cmd_connect(), p.cmd_set_output(p.OutputMode()), p.cmd_start()):
            host.write(cmd)
            emu.step(0)
        emu.step(round((3.0 - emu.board_time_s) * emu.rate_hz) + 1)  # to the stall's end, and its first frame
        host.write(p.cmd_stop())
        emu.step(5)  # the Stop's ACK, then nothing (stopped)
        data, t_end = bytearray(), time.monotonic() + 5
        while not data.endswith(p.ack(p.MSG_STOP)) and time.monotonic() < t_end:
            data += host.read(4096, 0.05)
        host.close()
    finally:
        emu.close()
    after = [f for f in emu.sent if f.fate != "stalled" and f.slot >= 3.0 * emu.rate_hz]
    assert len(after) == 1 and after[0].fate == "ok" and data.endswith(p.ack(p.MSG_STOP)), (after, data[-6:])
    par = p.FrameParser(mode=p.OutputMode())
    got = [f.payload for f in par.feed(data) + par.flush() if f.kind == "data"]
    assert got == [f.payload for f in emu.sent if f.fate == "ok"], (len(got), emu.summary())
