"""The one content hash (fgfusion.fingerprints.feed) and the one loopback check (fgfusion.network)."""

from dataclasses import replace

import numpy as np
import pytest

from fgfusion.fingerprints import Unhashable, content_digest, file_stamps
from fgfusion.network import is_loopback
from fgfusion.sim.thesis import simulate_thesis
from fgfusion.store import sequence_digest


def _nested(depth: int, leaf):
    v = leaf
    for _ in range(depth):
        v = {"x": v}
    return v


@pytest.fixture(scope="module")
def seq():
    return simulate_thesis(0, rest_s=2.0, segment_s=2.0)


def test_a_difference_deep_in_the_meta_changes_the_digest(seq):
    """The store's data digest followed nesting to depth 8 only: two sequences whose metadata
    differed deeper had one digest (a stale row served on --resume). Failed before the fix."""
    a = replace(seq, meta={**seq.meta, "deep": _nested(12, 1.0)})
    b = replace(seq, meta={**seq.meta, "deep": _nested(12, 2.0)})
    assert sequence_digest(a) != sequence_digest(b)


def test_the_content_hash_reads_files_and_is_strict_where_asked(tmp_path):
    f = tmp_path / "slam.txt"
    f.write_text("1 2 3\n")
    before = content_digest({"slam": f})
    f.write_text("1 2 4\n")
    assert content_digest({"slam": f}) != before  # a named file's content, not its name
    assert content_digest([np.arange(3.0), "a"]) == content_digest([np.arange(3.0), "a"])
    assert content_digest(np.arange(3.0)) != content_digest(np.arange(3.0).astype(np.float32))
    with pytest.raises(Unhashable):
        content_digest({"reader": print}, strict=True)
    loop: list = []
    loop.append(loop)
    with pytest.raises(Unhashable):
        content_digest(loop, strict=True)
    assert content_digest(loop) == content_digest(loop)  # named, not followed forever
    assert file_stamps(tmp_path) == file_stamps(f) and file_stamps(tmp_path / "missing") == ()


@pytest.mark.parametrize("address, local", [
    ("127.0.0.1", True), ("127.1.2.3", True), ("::1", True), ("[::1]", True), ("localhost", True),
    ("tcp://127.0.0.1:8786", True), ("tls://[::1]:8786", True), ("127.0.0.2:1", True), ("inproc://x", True),
    ("0.0.0.0", False), ("::", False), ("192.168.1.10", False), ("10.1.2.3:8786", False), ("", False),
    ("tcp://:8786", False), ("no-such-host.invalid", False)])
def test_is_loopback(address, local):
    assert is_loopback(address) is local
