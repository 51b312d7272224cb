"""Compare a recorder log with the emulator's ground truth (used by the tests and the benchmark).

The emulator logs every streaming slot with its fate (:class:`~fgfusion.device.emulator.SentFrame`);
the log holds every sample the recorder wrote and the gaps it reported. :func:`check` matches
logged samples to sent frames by their exact payload (counter and values) and reports:

* ``foreign``: logged samples the emulator never sent whole (must be 0);
* ``written_twice``: payloads on disk more than once (must be 0);
* ``missing_ok``: frames the host could verify (fates ``ok``/``dup``) that are not on disk (must be 0);
* ``on_disk_but_faulted``: dropped/stalled/truncated/lost frames on disk (must be 0);
* ``drops_not_reported``: injected drops (and stalled slots) lying inside a recorded session that
  no ``G`` record covers (must be 0);
* ``gap_mismatch``: indices absent between logged samples of a session vs the reported gaps
  (must be 0: the recorder reports exactly what is absent).
"""

from __future__ import annotations

from collections import Counter, defaultdict

import numpy as np

from ..io.inemo_log import read_log
from . import protocol as p


def _payload(row: np.ndarray, mode: p.OutputMode) -> bytes:
    ints = [int(v) for v in row[:13]]
    s = p.RawSample(ints[2], tuple(ints[4:7]), tuple(ints[7:10]), tuple(ints[10:13]),
                    None if np.isnan(row[13]) else int(row[13]), None if np.isnan(row[14]) else int(row[14]))
    return p.encode_data(mode, s)[3:]


def check(log_path: str, sent: list, mode: p.OutputMode | None = None) -> dict:
    mode = mode or p.OutputMode()
    d = read_log(log_path)
    rows = d["rows"]
    by_payload: dict[bytes, list] = defaultdict(list)
    for f in sent:
        by_payload[f.payload].append(f)
    ambiguous = sum(1 for v in by_payload.values() if len(v) > 1)
    logged = [_payload(r, mode) for r in rows]
    counts = Counter(logged)
    out = {"samples_on_disk": len(rows), "sent_slots": len(sent), "ambiguous_payloads": ambiguous,
           "fates": dict(Counter(f.fate for f in sent))}
    out["foreign"] = sum(1 for pl in logged if pl not in by_payload)
    out["written_twice"] = sum(1 for c in counts.values() if c > 1)
    must = [f for f in sent if f.fate in ("ok", "dup")]
    out["must_be_on_disk"] = len(must)
    out["missing_ok"] = sum(1 for f in must if f.payload not in counts)
    pos = {id(f): i for i, f in enumerate(sent)}
    out["missing_ok_detail"] = [
        {"slot": f.slot, "session": f.session, "counter": f.counter, "fate": f.fate,
         "neighbours": [(g.slot, g.counter, g.fate) for g in sent[max(0, pos[id(f)] - 2):pos[id(f)] + 3]]}
        for f in must if f.payload not in counts][:20]
    out["on_disk_but_faulted"] = sum(
        1 for f in sent if f.fate in ("dropped", "stalled", "truncated", "lost") and f.payload in counts)
    out["unverifiable_kept"] = sum(1 for f in sent if f.fate == "unverifiable" and f.payload in counts)
    out["unverifiable"] = sum(1 for f in sent if f.fate == "unverifiable")

    # gaps: reported vs absent, per recorder session
    covered: dict[int, set] = defaultdict(set)
    for sid, first, n, _ in d["gaps"]:
        covered[sid].update(range(first, first + n))
    absent: dict[int, set] = defaultdict(set)
    sid_col, idx_col = rows[:, 0].astype(int), rows[:, 1].astype(np.int64)
    for s in set(sid_col):
        idx = idx_col[sid_col == s]
        for a, b in zip(idx[:-1], idx[1:], strict=False):
            if b - a > 1:
                absent[s].update(range(int(a) + 1, int(b)))
    out["gap_mismatch"] = sum(len(covered[s] ^ absent[s]) for s in set(covered) | set(absent))
    out["reported_gaps"] = len(d["gaps"])
    out["reported_missing"] = sum(g[2] for g in d["gaps"])

    # every injected drop inside a recorded stretch of a session must be covered by a gap
    sent_by_key = {f.payload: f for f in sent}
    # recorder session -> (emulator session, [(slot, index)]) from the logged samples
    anchors: dict[int, list] = defaultdict(list)
    emu_of: dict[int, int] = {}
    for r, pl in zip(rows, logged, strict=False):
        f = sent_by_key.get(pl)
        if f is None:
            continue
        s = int(r[0])
        emu_of.setdefault(s, f.session)
        anchors[s].append((f.slot, int(r[1])))
    not_reported = 0
    drops_checked = 0
    for s, pts in anchors.items():
        e = emu_of[s]
        slots = np.array([a for a, _ in pts])
        lo, hi = slots.min(), slots.max()
        slot0, idx0 = pts[0]
        for f in sent:
            if f.session != e or f.fate not in ("dropped", "stalled") or not lo < f.slot < hi:
                continue
            drops_checked += 1
            if idx0 + (f.slot - slot0) not in covered[s]:
                not_reported += 1
    out["drops_in_sessions"] = drops_checked
    out["drops_not_reported"] = not_reported
    out["injected_drops"] = out["fates"].get("dropped", 0)
    out["sessions"] = len(d["sessions"])
    ok = (out["foreign"] == 0 and out["written_twice"] == 0 and out["missing_ok"] == 0
          and out["on_disk_but_faulted"] == 0 and out["drops_not_reported"] == 0
          and out["gap_mismatch"] == 0)
    out["ok"] = bool(ok)
    return out
