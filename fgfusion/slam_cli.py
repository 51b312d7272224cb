"""``fgfusion slam-track``: run the thesis's MonoSLAM on a sequence's images and write its raw
track (the camera in the SLAM's own world, with its covariance) — and, with ``--truth-out``, the
camera's truth — so that the ``slamfile`` kind can take them as a real camera's SLAM stream
(with an IMU synthesised from the truth). Parsing and printing only: the work is in
:mod:`fgfusion.methods.monoslam` and :mod:`fgfusion.io.trajectory`."""

from __future__ import annotations

from . import datasets
from .commands import add_command, output_file
from .registry import parse_options


def register(subparsers) -> None:
    s = add_command(subparsers, "slam-track", cmd_slam_track,
                    "run MonoSLAM on a sequence's images; write its raw track (for slamfile:)")
    s.add_argument("--dataset", required=True, metavar="SPEC", help="a sequence with a camera stream")
    s.add_argument("--out", required=True, metavar="FILE", type=output_file, help="the SLAM track (OpenVINS format)")
    s.add_argument("--truth-out", metavar="FILE", type=output_file,
                   help="the camera's truth, TUM order (the truth's world must be z-up, as slamfile assumes)")
    s.add_argument("--options", default="", metavar="KEY=VALUE,...",
                   help="MonoSLAM parameters (MonoSLAMParams fields, max_frames)")


def cmd_slam_track(args) -> int:
    """Run the thesis's MonoSLAM on the images of one sequence and write the camera's orientation
    and position in the SLAM's own world with the 3x3 rotation covariance (OpenVINS order: TUM +
    12 covariance columns); --truth-out also writes the camera's truth (TUM). Both feed
    `slamfile:SLAM.txt:truth=TRUTH.txt`."""
    from .io.trajectory import write_openvins, write_tum
    from .methods.monoslam import camera_truth, monoslam_track

    seqs = datasets.load(args.dataset)
    if len(seqs) != 1:
        raise ValueError(f"{args.dataset} holds {len(seqs)} sequences; slam-track takes one")
    seq = seqs[0]
    opts = parse_options(args.options)
    opts.setdefault("record", False)
    if args.truth_out and seq.nav_frame != "ENU":
        raise ValueError(f"--truth-out: {seq.name}'s truth is in {seq.nav_frame}; slamfile takes a z-up "
                         "(ENU-like) truth world")
    track = monoslam_track(seq, **opts)
    track.extras["position"] = track.extras["position_slam"]
    write_openvins(args.out, track)
    print(f"wrote {args.out} ({len(track)} images, camera in the SLAM world, OpenVINS order with covariance; "
          f"{100.0 * track.valid.mean():.0f} % with ≥ 3 inliers)")
    if args.truth_out:
        ct = camera_truth(seq)
        write_tum(args.truth_out, ct)
        print(f"wrote {args.truth_out} ({len(ct)} poses, the camera's truth, TUM order)")
    return 0
