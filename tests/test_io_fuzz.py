"""Fuzz over every IMU loader: damaged copies of real recordings (slices, in tmp dirs).

Each case must either load with its repairs counted (``meta["repairs"]``, unit warnings) or be
refused with a one-line error naming the file (and, for a defect in a row, the row) — and the CLI
must never show a traceback. The figures (cases, loaded with repairs, refused, tracebacks) are
printed with ``pytest -s`` and kept in docs/byo-data.md.
"""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import numpy as np
import pytest

from fgfusion import cli, datapath, datasets

pytestmark = pytest.mark.needs_data("broad/10_undisturbed_slow_translation_A.hdf5",
                                    "euroc_v101_micro/mav0/imu0/data.csv", "repoimu/ahrs_tstick/repoIMU.csv",
                                    "no_groundtruth_samples/xio_fusion/sensor_data.csv")

DATA = datapath.data_root()
N_ROWS = 1500


# ------------------------------------------------------------------------------------------ text files

def _text_mutations(header_lines: int, sep: str, t_col_scale: float):
    """name -> f(lines) -> lines, for files of ``header_lines`` header lines then one row per line
    (time in column 0, gyro in columns 1-3 for csv/euroc; repoimu overrides the gyro columns)."""
    def cells(line):
        return line.split(sep)

    def nan_run(k, col, token="nan"):
        def f(lines):
            out = list(lines)
            for i in range(header_lines + 400, header_lines + 400 + k):
                c = cells(out[i])
                c[col] = token
                out[i] = sep.join(c)
            return out
        return f

    def dup_every(lines):
        out = lines[:header_lines]
        for i, ln in enumerate(lines[header_lines:]):
            out.append(ln)
            if i % 10 == 5:
                out.append(ln)
        return out

    def swap(lines):
        out = list(lines)
        i = header_lines + 300
        out[i], out[i + 1] = out[i + 1], out[i]
        return out

    def reverse(lines):
        return lines[:header_lines] + lines[header_lines:][::-1]

    def gap(lines):
        out = list(lines)
        for i in range(header_lines + 700, len(out)):
            c = cells(out[i])
            v = c[0].strip()
            c[0] = str(int(v) + int(3e9)) if v.isdigit() else repr(float(v) + 3.0 * t_col_scale)
            out[i] = sep.join(c)
        return out

    def drop_col(lines):
        return lines[:header_lines] + [sep.join(cells(ln)[:-1]) for ln in lines[header_lines:]]

    def extra_col(lines):
        return lines[:header_lines] + [ln + sep + "1.0" for ln in lines[header_lines:]]

    def garble(lines):
        out = list(lines)
        out[header_lines + 200] = "\x00\xff garbage ;;,, \x13"
        return out

    def cut_line(lines):
        return lines[:-1] + [lines[-1][: len(lines[-1]) // 2]]

    return {
        "nan_run_3": nan_run(3, 2), "inf_value": nan_run(1, 3, "inf"), "nan_run_200": nan_run(200, 1),
        "repeated_stamps": dup_every, "swapped_rows": swap, "reversed_file": reverse, "gap_3s": gap,
        "missing_column": drop_col, "extra_column": extra_col, "garbled_line": garble, "cut_last_line": cut_line,
        "header_only": lambda lines: lines[:header_lines], "empty": lambda lines: [],
    }


def _byte_mutations():
    rng = np.random.default_rng(14)
    return {
        "truncated_bytes": lambda b: b[: int(len(b) * 0.61)],
        "truncated_early": lambda b: b[: int(len(b) * 0.05)],
        "random_bytes": lambda b: rng.integers(0, 256, size=len(b) // 4, dtype=np.uint8).tobytes(),
        "random_block": lambda b: b[: len(b) // 2] + rng.integers(0, 256, 4096, dtype=np.uint8).tobytes()
        + b[len(b) // 2 + 4096:],
    }


def _write_lines(path: Path, lines: list[str]) -> None:
    path.write_text("\n".join(lines) + ("\n" if lines else ""), encoding="utf-8", errors="surrogateescape")


# ------------------------------------------------------------------------------------------ the cases

def _cases(tmp: Path):
    """(loader, case name, spec, path named in errors)."""
    out = []
    # csv (x-io Fusion's sensor_data.csv, deg/s g uT)
    xio = (DATA / "no_groundtruth_samples" / "xio_fusion" / "sensor_data.csv").read_text().splitlines()[:N_ROWS + 1]
    muts = _text_mutations(1, ",", 1.0)
    muts["wrong_units"] = lambda lines: [lines[0].replace("(deg/s)", "(rad/s)").replace("(g)", "(m/s^2)")] + lines[1:]
    for name, f in muts.items():
        p = tmp / f"csv_{name}.csv"
        _write_lines(p, f(xio))
        out.append(("csv", name, f"csv:{p}", p))
    # EuRoC imu0/data.csv (ns stamps)
    eu = (DATA / "euroc_v101_micro" / "mav0" / "imu0" / "data.csv").read_text().splitlines()[:N_ROWS + 1]
    muts = _text_mutations(1, ",", 1e9)
    muts["wrong_units"] = lambda lines: lines[:1] + [",".join([c.split(",")[0]] + [
        repr(float(v) * 57.29578 * 10) for v in c.split(",")[1:4]] + c.split(",")[4:]) for c in lines[1:]]
    for name, f in muts.items():
        d = tmp / f"euroc_{name}" / "mav0" / "imu0"
        d.mkdir(parents=True)
        _write_lines(d / "data.csv", f(eu))
        out.append(("euroc", name, f"euroc:{d.parent.parent}", d / "data.csv"))
    # RepoIMU (two header lines, ';', gyro in columns 8-10)
    rp = (DATA / "repoimu" / "ahrs_tstick" / "repoIMU.csv").read_text().splitlines()[:N_ROWS + 2]
    muts = _text_mutations(2, ";", 1.0)
    muts["nan_run_3"] = _text_mutations(2, ";", 1.0)["nan_run_3"]
    for name, f in muts.items():
        if name in ("nan_run_3", "inf_value", "nan_run_200"):
            # put the damage into IMU columns (5-13), not the truth quaternion
            col = {"nan_run_3": 8, "inf_value": 6, "nan_run_200": 9}[name]
            k = {"nan_run_3": 3, "inf_value": 1, "nan_run_200": 200}[name]
            tok = "inf" if name == "inf_value" else "nan"

            def f(lines, col=col, k=k, tok=tok):
                o = list(lines)
                for i in range(402, 402 + k):
                    c = o[i].split(";")
                    c[col] = tok
                    o[i] = ";".join(c)
                return o
        p = tmp / f"repoimu_{name}.csv"
        _write_lines(p, f(rp))
        out.append(("repoimu", name, f"repoimu:{p}", p))
    # byte-level damage of the text files
    for name, f in _byte_mutations().items():
        for kind, src, fname in (("csv", "\n".join(xio).encode(), "x.csv"), ("repoimu", "\n".join(rp).encode(), "r.csv")):
            p = tmp / f"{kind}_{name}_{fname}"
            p.write_bytes(f(src))
            out.append((kind, name, f"{kind}:{p}", p))
    # BROAD (HDF5 slice written with h5py)
    import h5py

    src = DATA / "broad" / "10_undisturbed_slow_translation_A.hdf5"
    with h5py.File(src, "r") as fh:
        raw = {k: fh[k][()] for k in ("imu_gyr", "imu_acc", "imu_mag", "opt_quat", "movement")}
        rate = float(fh.attrs["sampling_rate"])
    n = 3000
    raw = {k: np.asarray(v)[:n] for k, v in raw.items()}

    def bmut(name, **changes):
        d = {k: v.copy() for k, v in raw.items()}
        for k, v in changes.items():
            if v is None:
                d.pop(k)
            else:
                d[k] = v(d[k]) if callable(v) else v
        p = tmp / f"broad_{name}.hdf5"
        with h5py.File(p, "w") as fh:
            for k, v in d.items():
                fh[k] = v
            fh.attrs["sampling_rate"] = rate
        return p

    def nan_at(a, start, k, val=np.nan):
        a = a.copy()
        a[start:start + k] = val
        return a

    bcases = {
        "nan_run_3": bmut("nan_run_3", imu_gyr=lambda a: nan_at(a, 500, 3)),
        "nan_50_rows": bmut("nan_50_rows", imu_gyr=lambda a: nan_at(a, 500, 50)),
        "inf_value": bmut("inf_value", imu_acc=lambda a: nan_at(a, 900, 1, np.inf)),
        "missing_field": bmut("missing_field", imu_mag=None),
        "extra_column": bmut("extra_column", imu_gyr=lambda a: np.column_stack([a, a[:, :1]])),
        "short_field": bmut("short_field", imu_acc=lambda a: a[:-10]),
        "wrong_units": bmut("wrong_units", imu_mag=lambda a: a * 1e-6, imu_acc=lambda a: a / 9.81),
    }
    for name, p in bcases.items():
        out.append(("broad", name, f"broad:{p}", p))
    clean = bmut("clean")
    for name, f in _byte_mutations().items():
        p = tmp / f"broad_{name}.hdf5"
        p.write_bytes(f(clean.read_bytes()))
        out.append(("broad", name, f"broad:{p}", p))
    out += _inemo_cases(tmp)
    out += _bag_cases(tmp)
    return out


_INEMO_SESSION = ('{"mode": {"acc": true, "ahrs": false, "gyro": true, "mag": true, "n_samples": 0, '
                  '"pressure": false, "rate_hz": 50, "raw": false, "temperature": false}, "note": "", "scale": '
                  '{"acc_m_s2_per_unit": [0.00980665, 0.00980665, 0.00980665], "gyr_rad_s_per_unit": '
                  '[0.0002, 0.0002, 0.0002], "mag_uT_per_unit": [0.1, 0.1, 0.1]}}')


def _inemo_cases(tmp: Path):
    """Logs in the format `fgfusion record` writes (docs/device.md), from a BROAD slice in board units."""
    from fgfusion.io import broad

    seq = broad.load_trial(DATA / "broad" / "10_undisturbed_slow_translation_A.hdf5")
    n = 600
    acc = np.round(seq.imu.acc[:n] / 0.00980665).astype(int)
    gyr = np.round(seq.imu.gyr[:n] / 0.0002).astype(int)
    mag = np.round(seq.imu.mag[:n] / 0.1).astype(int)
    head = ["#fgfusion-inemo-log 1", "#meta {}", "S,1,100.0," + _INEMO_SESSION]
    rows = ["D," + ",".join(str(v) for v in [1, k, k % 65536, f"{100.0 + k / 50:.3f}", *acc[k], *gyr[k], *mag[k]]) + ",,"
            for k in range(n)]

    def nan_gyro(r):
        o = list(r)
        c = o[300].split(",")
        c[8] = "nan"
        o[300] = ",".join(c)
        return o

    def dup(r):
        return [x for i, x in enumerate(r) for _ in range(2 if i % 50 == 7 else 1)]

    def swap(r):
        o = list(r)
        o[200], o[201] = o[201], o[200]
        return o

    muts = {"nan_gyro": nan_gyro, "repeated_rows": dup, "swapped_rows": swap, "reversed_file": lambda r: r[::-1],
            "cut_last_line": lambda r: r[:-1] + [r[-1][:9]], "garbled_line": lambda r: r[:100] + ["D,1,x,\x00"] + r[101:]}
    out = []
    for name, f in muts.items():
        p = tmp / f"inemo_{name}.log"
        p.write_text("\n".join(head + f(rows)) + ("" if name == "cut_last_line" else "\n"))
        out.append(("inemo", name, f"inemo:{p}", p))
    clean = ("\n".join(head + rows) + "\n").encode()
    for name, f in _byte_mutations().items():
        p = tmp / f"inemo_{name}.log"
        p.write_bytes(f(clean))
        out.append(("inemo", name, f"inemo:{p}", p))
    return out


def _bag_cases(tmp: Path):
    try:
        from fgfusion.io import rosbag
    except ModuleNotFoundError:
        return []
    import importlib.util

    if importlib.util.find_spec("rosbags") is None:
        return []
    from fgfusion.io import broad
    from fgfusion.types import ImuData, Sequence

    seq = broad.load_trial(DATA / "broad" / "10_undisturbed_slow_translation_A.hdf5")
    base = seq.imu.slice(0, N_ROWS)

    def mk(name, t=None, gyr=None, acc=None, version=1):
        # ImuData validates at construction only: damage its arrays afterwards to write bad messages
        imu = ImuData(base.t, base.gyr, base.acc, base.mag, frame=base.frame)
        for k, v in (("t", t), ("gyr", gyr), ("acc", acc)):
            if v is not None:
                setattr(imu, k, v)
        p = tmp / (f"bag_{name}.bag" if version == 1 else f"bag_{name}")
        # messages arrive in the recording's order: receive times increase whatever the stamps say
        rosbag.write_sequence(p, Sequence(imu=imu, name=name, nav_frame="ENU", meta={}), version=version,
                              receive_t=base.t)
        return p

    t = base.t.copy()
    g = base.gyr.copy()
    cases = {}
    g1 = g.copy()
    g1[400:403] = np.nan
    cases["nan_run_3"] = mk("nan_run_3", gyr=g1)
    g2 = g.copy()
    g2[400:600] = np.nan
    cases["nan_run_200"] = mk("nan_run_200", gyr=g2, version=2)
    tr = t.copy()
    tr[300], tr[301] = tr[301], tr[300]
    cases["swapped_stamps"] = mk("swapped_stamps", t=tr)
    td = t.copy()
    td[10::10] = td[9::10][: len(td[10::10])]
    cases["repeated_stamps"] = mk("repeated_stamps", t=td, version=2)
    cases["reversed_stamps"] = mk("reversed_stamps", t=t[::-1].copy())
    tg = t.copy()
    tg[700:] += 3.0
    cases["gap_3s"] = mk("gap_3s", t=tg)
    cases["wrong_units"] = mk("wrong_units", gyr=g * 57.29578 * 10, acc=base.acc / 9.81)
    out = [("rosbag", k, f"rosbag:{p}", p) for k, p in cases.items()]
    clean = mk("clean")
    for name, f in _byte_mutations().items():
        p = tmp / f"bag_{name}.bag"
        p.write_bytes(f(clean.read_bytes()))
        out.append(("rosbag", name, f"rosbag:{p}", p))
    return out


# ------------------------------------------------------------------------------------------ the test

_ROW_DEFECTS = ("nan_run_200", "nan_50_rows", "reversed_file", "reversed_stamps", "nan_gyro")


def _repairs_counted(seq) -> int:
    rep = seq.meta.get("repairs", {}).get("imu", {})
    counted = sum(rep.get(k, 0) for k in ("masked", "dropped_invalid", "dropped_repeated", "reordered",
                                             "bad_stamps", "gaps")) + sum(rep.get("not_measured", {}).values())
    return (counted + len(seq.meta.get("unit_warnings", [])) + int(seq.meta.get("malformed", 0))
            + int(seq.meta.get("skipped_lines", 0)))


def test_fuzz_every_loader(tmp_path, capsys):
    cases = _cases(tmp_path)
    tally = {"cases": 0, "loaded_with_repairs": 0, "loaded_clean": 0, "refused": 0, "tracebacks": 0}
    problems = []
    for loader, name, spec, path in cases:
        tally["cases"] += 1
        try:
            seq = datasets.load(spec)[0]
        except (ValueError, FileNotFoundError, RuntimeError) as exc:
            msg = str(exc)
            tally["refused"] += 1
            if "\n" in msg or str(path.name) not in msg and str(path.parent.name) not in msg:
                problems.append(f"{loader}/{name}: error does not name the file in one line: {msg!r}")
            if name in _ROW_DEFECTS and not re.search(r"(row|line|sample|message)s? \d+", msg):
                problems.append(f"{loader}/{name}: error does not name the row: {msg!r}")
        except Exception as exc:  # noqa: BLE001 - the point of the test
            tally["tracebacks"] += 1
            problems.append(f"{loader}/{name}: {type(exc).__name__} escaped: {exc}")
            continue
        else:
            if _repairs_counted(seq):
                tally["loaded_with_repairs"] += 1
            elif name in ("cut_last_line", "truncated_bytes", "truncated_early", "header_only") or name == "clean":
                tally["loaded_clean"] += 1  # a cut at a row boundary leaves nothing to count
            else:
                problems.append(f"{loader}/{name}: loaded with no repair counted")
                tally["loaded_clean"] += 1
        # the CLI: exit 0/1 or a one-line error, never a traceback
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            try:
                rc = cli.main(["run", "--dataset", spec, "--method", "madgwick"])
            except BaseException as exc:  # noqa: BLE001
                rc = None
                problems.append(f"{loader}/{name}: CLI traceback {type(exc).__name__}: {exc}")
                tally["tracebacks"] += 1
        lines = [ln for ln in err.getvalue().splitlines() if ln.startswith("fgfusion: error")]
        if rc == 2 and len(lines) != 1:
            problems.append(f"{loader}/{name}: CLI exit 2 without one error line: {err.getvalue()!r}")
    with capsys.disabled():
        print(f"\nfuzz: {tally}")
    assert not problems, "\n".join(problems)
    assert tally["tracebacks"] == 0
    assert tally["cases"] >= 60 and tally["loaded_with_repairs"] >= 20 and tally["refused"] >= 15
