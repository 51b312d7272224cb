"""iNEMO V2 protocol: encoding pinned to the protocol manual's examples, scaling, counter unwrap,
and a seeded fuzz of the resynchronising parser (never raises, never yields a corrupt sample)."""

from __future__ import annotations

import random
import struct

import numpy as np
import pytest

from fgfusion.device import protocol as p


def test_command_bytes_match_the_manual_session():
    # UM1017 / INEMO.md session: connect, set mode (acc+gyro+mag, calibrated, 50 Hz), start, stop
    assert p.cmd_connect() == bytes.fromhex("200100")
    mode = p.OutputMode(raw=False)
    assert p.cmd_set_output(mode) == bytes.fromhex("2005501c180000")
    assert p.cmd_start() == bytes.fromhex("200152")
    assert p.cmd_stop() == bytes.fromhex("200153")
    assert p.ack(p.MSG_CONNECT) == bytes.fromhex("800100")
    assert mode.data_len == 0x15  # "40 15 52 ..." : a 23-byte frame
    assert p.OutputMode.decode(mode.encode()) == mode
    raw = p.OutputMode(raw=True, pressure=True, temperature=True, rate_hz=100, n_samples=300)
    assert raw.sel == 0x3F and raw.freq == 5 << 3
    assert p.OutputMode.decode(raw.encode()) == raw
    assert p.OutputMode(acc=True, gyro=True, mag=True, pressure=True, temperature=True, raw=False).sel == 0x1F


def test_output_mode_rejects_bad_values():
    with pytest.raises(ValueError, match="rate_hz"):
        p.OutputMode(rate_hz=60)
    with pytest.raises(ValueError, match="FREQ"):
        p.OutputMode.decode(bytes([0x1C, 7 << 3, 0, 0]))


def test_data_frame_big_endian_layout():
    mode = p.OutputMode(raw=False)
    s = p.RawSample(counter=0x0102, acc=(-1000, 2, 3), gyr=(4, -5, 6), mag=(7, 8, -9))
    fr = p.encode_data(mode, s)
    assert fr[:3] == bytes([0x40, 0x15, 0x52])
    assert fr[3:5] == b"\x01\x02"
    assert fr[5:7] == struct.pack(">h", -1000) == b"\xfc\x18"
    assert p.decode_data(mode, fr[3:]) == s


def test_scale_factors_to_si():
    cal = p.Scale.for_mode(p.OutputMode(raw=False))
    np.testing.assert_allclose(cal.acc_si([0, 0, -1000]), [0, 0, -9.80665])
    np.testing.assert_allclose(cal.gyr_si([180, 0, 0]), [np.pi, 0, 0])
    np.testing.assert_allclose(cal.mag_si([450, 0, 0]), [45.0, 0, 0])  # 450 mG = 45 µT
    raw = p.Scale.for_mode(p.OutputMode(raw=True))
    # 4.13 LSB/(°/s) on x, y and 4.62 on z: 413 counts = 100 °/s
    np.testing.assert_allclose(raw.gyr_si([413, 413, 462]), np.deg2rad([100, 100, 100]))
    # 1055 LSB/G x, y; 950 LSB/G z; 1 G = 100 µT
    np.testing.assert_allclose(raw.mag_si([1055, 0, 950]), [100.0, 0, 100.0])
    v = np.array([0.3, -0.2, 0.1])
    np.testing.assert_allclose(raw.gyr_si(raw.gyr_units(v)), v)


def test_counter_unwrap_gaps_and_duplicates():
    u = p.CounterUnwrapper()
    seq = [65533, 65534, 65535, 0, 0, 1, 4, 5]
    out = [u.push(c) for c in seq]
    assert out == [(65533, 0), (65534, 0), (65535, 0), (65536, 0), (None, 0), (65537, 0),
                   (65540, 2), (65541, 0)]


def test_parser_handles_a_plain_session_and_acks_immediately():
    mode = p.OutputMode()
    par = p.FrameParser(mode=mode)
    # an ACK is returned at once (the host is waiting for it), with nothing after it
    assert par.feed(p.ack(p.MSG_CONNECT)) == [p.Frame(p.CTRL_ACK, p.MSG_CONNECT)]
    assert par.feed(p.nack(p.MSG_START, 5)) == [p.Frame(p.CTRL_NACK, p.MSG_START, b"\x05")]
    frames = [p.encode_data(mode, p.RawSample(i, (i, 0, -1000), (1, 2, 3), (4, 5, 6)))
              for i in range(1, 4)]
    got = par.feed(b"".join(frames))
    assert [f.payload for f in got] == [fr[3:] for fr in frames[:2]]  # the last one is held
    got = par.feed(p.ack(p.MSG_STOP))
    assert [f.kind for f in got] == ["data", "ack"] and got[0].payload == frames[2][3:]
    # a held frame is released by flush (port closed)
    par.feed(frames[0][:0] + p.encode_data(mode, p.RawSample(4, (0, 0, 0), (0, 0, 0), (0, 0, 0))))
    assert [f.payload[:2] for f in par.flush()] == [b"\x00\x04"]


def test_truncated_frame_followed_by_a_whole_one_is_not_merged():
    mode = p.OutputMode()
    par = p.FrameParser(mode=mode)
    f = [p.encode_data(mode, p.RawSample(i, (i, i, i), (2 * i, 0, 0), (0, 0, 3 * i))) for i in range(1, 6)]
    stream = f[0] + f[1] + f[2][:9] + f[3] + f[4] + p.ack(p.MSG_STOP)
    got = [fr.payload for fr in par.feed(stream) if fr.kind == "data"]
    assert got == [f[0][3:], f[1][3:], f[3][3:], f[4][3:]]


def test_ack_lookalike_inside_a_sample_is_not_mistaken_for_a_cut():
    # acc x = 0x1280, acc y = 0x0152 puts "80 01 52" (an ACK of Start) inside the payload; this
    # occurs about once in 10^4 real frames and must not cost the sample
    mode = p.OutputMode()
    par = p.FrameParser(mode=mode)
    f = [p.encode_data(mode, p.RawSample(i, (0x1280, 0x0152, -1000), (1, 2, 3), (4, 5, 6))) for i in (1, 2, 3)]
    assert bytes.fromhex("800152") in f[1]
    got = [fr.payload for fr in par.feed(b"".join(f) + p.ack(p.MSG_STOP)) if fr.kind == "data"]
    assert got == [x[3:] for x in f]


def test_frame_followed_by_garbage_is_dropped_as_unverifiable():
    # without a checksum, "whole frame + 4 garbage bytes" is "frame cut 4 bytes early + 4 bytes of
    # another": the parser must not yield it; the frames around it survive
    mode = p.OutputMode()
    par = p.FrameParser(mode=mode)
    f = [p.encode_data(mode, p.RawSample(i, (i, i, i), (2 * i, 0, 0), (0, 0, 3 * i))) for i in range(1, 4)]
    stream = f[0] + f[1] + bytes([0x13, 0x77, 0xEE, 0x01]) + f[2] + p.ack(p.MSG_STOP)
    got = [fr.payload for fr in par.feed(stream) if fr.kind == "data"]
    assert got == [f[0][3:], f[2][3:]]
    assert par.stats.dropped_bytes == 23 + 4


def _fuzz_stream(rng: random.Random, mode: p.OutputMode):
    """Segments: whole frames, truncated frames, garbage, duplicates, dropped frames, ACKs.

    Returns the bytes, the set of whole data frames' payloads, the payloads a correct parser must
    recover, and the offsets where truncated
    frames start."""
    segs: list[tuple[str, bytes]] = []
    counter = rng.randrange(65536)
    for _ in range(rng.randrange(5, 120)):
        r = rng.random()
        if r < 0.55:
            counter = (counter + 1) & 0xFFFF
            s = p.RawSample(counter, tuple(rng.randrange(-2000, 2000) for _ in range(3)),
                            tuple(rng.randrange(-4000, 4000) for _ in range(3)),
                            tuple(rng.randrange(-1300, 1300) for _ in range(3)))
            segs.append(("frame", p.encode_data(mode, s)))
        elif r < 0.62 and segs and segs[-1][0] == "frame":
            segs.append(("frame", segs[-1][1]))  # duplicated frame
        elif r < 0.72:
            counter = (counter + 1) & 0xFFFF
            s = p.RawSample(counter, (rng.randrange(-99, 99),) * 3, (1, 2, 3), (4, 5, 6))
            fr = p.encode_data(mode, s)
            segs.append(("trunc", fr[:rng.randrange(1, len(fr))]))
        elif r < 0.78:
            segs.append(("ack", p.ack(rng.choice([p.MSG_START, p.MSG_STOP, p.MSG_CONNECT]))))
        elif r < 0.83:
            counter = (counter + rng.randrange(2, 40)) & 0xFFFF  # dropped frames
        else:
            n = rng.randrange(1, 60)
            g = bytes(rng.randrange(256) for _ in range(n))
            if rng.random() < 0.3:  # garbage rich in header-looking bytes
                g = bytes(rng.choice([0x40, 0x41, 0x15, 0x52, 0x80, 0x01, 0xC0, 0x02, 0x20, b])
                          for b in g)
            segs.append(("garbage", g))
    segs.append(("ack", p.ack(p.MSG_STOP)))
    whole = {b[3:] for k, b in segs if k == "frame"}
    # must: followed by a whole frame continuing its counter (look-ahead and counter chain hold),
    # or by a reply whatever its counter did (a board resuming after a hang, answering a command)
    must = {segs[i][1][3:] for i in range(len(segs) - 1)
            if segs[i][0] == "frame" and (segs[i + 1][0] == "ack" or segs[i + 1][0] == "frame"
            and (int.from_bytes(segs[i + 1][1][3:5], "big") - int.from_bytes(segs[i][1][3:5], "big"))
            % 65536 <= 64)}
    trunc_at, off = set(), 0
    for k, b in segs:
        if k == "trunc":
            trunc_at.add(off)
        off += len(b)
    return b"".join(b for _, b in segs), whole, must, trunc_at


def _completed_truncation(data: bytes, frame: bytes, trunc_at: set[int]) -> bool:
    """Is ``frame`` a truncated frame followed by exactly as many bytes as it lacks? Without a
    checksum that is indistinguishable from a whole frame (documented limit)."""
    i = data.find(frame)
    while i >= 0:
        if i in trunc_at:
            return True
        i = data.find(frame, i + 1)
    return False


def test_parser_fuzz_never_raises_never_corrupts():
    rng = random.Random(20120601)
    mode = p.OutputMode()
    n_streams, recovered, required, undetectable, truncations = 400, 0, 0, 0, 0
    for _ in range(n_streams):
        data, whole, must, trunc_at = _fuzz_stream(rng, mode)
        par = p.FrameParser(mode=mode)
        got = []
        i = 0
        while i < len(data):  # random chunking, as reads return
            k = rng.randrange(1, 70)
            got.extend(par.feed(data[i:i + k]))
            i += k
        got.extend(par.flush())
        payloads = [f.payload for f in got if f.kind == "data"]
        for pl in payloads:
            assert len(pl) + 1 == mode.data_len
            if pl not in whole:
                # the only admissible foreign sample: a cut frame completed by exactly the
                # missing number of bytes (no checksum can exist to catch it)
                assert _completed_truncation(data, bytes([0x40, mode.data_len, 0x52]) + pl, trunc_at), \
                    "parser yielded a data frame that was never sent whole"
                undetectable += 1
        missing = must - set(payloads)
        assert not missing, f"{len(missing)} cleanly framed frames lost"
        recovered += len(set(payloads) & whole)
        required += len(must)
        truncations += len(trunc_at)
    assert recovered >= required > 1000
    # the undetectable case needs the filler length to match exactly: rare even in this hostile mix
    assert undetectable < 0.1 * truncations


def test_parser_never_yields_foreign_samples_without_truncations():
    """Garbage, duplicates and drops alone (no cut frames): not a single foreign sample."""
    rng = random.Random(99)
    mode = p.OutputMode()
    for _ in range(200):
        data, whole, must, trunc_at = _fuzz_stream(rng, mode)
        if trunc_at:
            continue
        par = p.FrameParser(mode=mode)
        payloads = [f.payload for f in par.feed(data) + par.flush() if f.kind == "data"]
        assert set(payloads) <= whole and must <= set(payloads)


def test_parser_pure_random_bytes():
    rng = random.Random(7)
    for mode in (p.OutputMode(), p.OutputMode(raw=False, pressure=True, temperature=True)):
        par = p.FrameParser(mode=mode)
        data = bytes(rng.randrange(256) for _ in range(200_000))
        frames = par.feed(data) + par.flush()
        assert not [f for f in frames if f.kind == "data"]
        assert par.stats.dropped_bytes + sum(len(f.encode()) for f in frames) == len(data)
        assert len(frames) < 5  # random ACK/NACK headers: ~12 per 2^24 positions
