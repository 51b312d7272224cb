"""The rosbag kind next to the native loaders, on the bags of tests/test_io_byo.py.

    python benchmarks/bench_byo_bags.py [--out DIR] [--methods vqf,fg-batch]

Writes (with rosbags' own writers) the first 32 s of BROAD trial 07 as a ROS 1 bag and a ROS 2
mcap bag, and the first 30 s of EuRoC V1_01 with the real VI-SLAM run
``rpg_euroc_v101_vislam_ba/stamped_ba_estimate0.txt`` as ``PoseStamped`` (ROS 2 sqlite3), then
runs the methods on each bag and on the native loader's sequence cut the same way (same
characterisation window ``rest_s``; a bag carries no BROAD movement mask, so both are scored on
every valid truth sample). Prints the two rows of each method and the largest angle between the
two estimates. The bags stay in DIR for ``fgfusion bench --dataset rosbag:DIR/NAME``.

On the EuRoC bag the SLAM stream is read identically (tests/test_io_byo.py checks stamps, quaternions
and positions), but fg-batch drops its SLAM factors there ("too little rotation to initialise the
camera-to-IMU rotation", natively too): the estimates compared are IMU-only (6D, heading free).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from fgfusion import bench, datapath, datasets, estimators
from fgfusion import rotations as rot
from fgfusion.io import broad, euroc, rosbag, trajectory


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", help="folder for the bags (default: a new temporary folder)")
    ap.add_argument("--methods", default="vqf,fg-batch")
    args = ap.parse_args()
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="fgfusion-bags-"))
    out.mkdir(parents=True, exist_ok=True)
    b07 = rosbag.head(broad.load_trial(datapath.data_path("broad", "07_undisturbed_fast_rotation_B.hdf5")), 32.0)
    ev = euroc.load(datapath.data_path("euroc_v101_micro"), camera=False)[0]
    ev.slam = trajectory.read_trajectory(datapath.data_path("trajectories", "rpg_euroc_v101_vislam_ba",
                                                            "stamped_ba_estimate0.txt"),
                                         frame="slam", name="slam", on_duplicate="drop")
    ev = rosbag.head(ev, 30.0)
    jobs = [(b07, out / "broad07_ros1.bag", dict(version=1)),
            (b07, out / "broad07_ros2_mcap", dict(version=2, storage="mcap")),
            (ev, out / "euroc_v101_vislam_ros2", dict(version=2, storage="sqlite3"))]
    methods = estimators.parse_method_list(args.methods)
    for native, path, how in jobs:
        if not path.exists():
            rosbag.write_sequence(path, native, **how)
        bag = datasets.load(f"rosbag:{path}")[0]
        native = dataclasses.replace(native, name=f"native:{native.name}",
                                     meta={"rest_s": bag.meta["rest_s"], "rest_mask": bag.meta["rest_mask"]})
        bag.name = f"rosbag:{path.name}"
        res = bench.run_bench([native, bag], methods, keep_tracks=True, progress=False)
        print(f"\n{path}  ({len(bag.imu)} IMU samples, {how})")
        print(bench.format_table(res.rows, extra=[("samples", "scored", "str")]))
        for m, _ in methods:
            a, b = res.tracks[native.name][m], res.tracks[bag.name][m]
            print(f"  {m}: largest angle between the native and the bag estimate "
                  f"{float(np.degrees(rot.angle_between(a.quat_wxyz, b.quat_wxyz)).max()):.2e} deg")
    print(f"\nbags in {out}")


if __name__ == "__main__":
    main()
