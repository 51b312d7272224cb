"""Simulated scenarios with ground truth, as dataset kind ``sim``.

``sim:thesis`` (the thesis's ch. 5 experiment, :mod:`fgfusion.sim.thesis`), ``sim:rest`` (the
same sensors at rest only, for characterisation), ``sim:random`` (the same sensors and SLAM, a
smooth rotation about all three axes at once). Options: every field of
:class:`~fgfusion.sim.thesis.ThesisScenario` (``seed=3``, ``duration_s=3600``, ``rate_hz=100`` …),
``seeds=0-4`` for several seeds at once, and ``camera=1`` with ``width``, ``height``,
``camera_rate_hz``, ``fov_deg``, ``noise_sigma``, ``blur``, ``scene``, ``k1`` to add a rendered
image stream (:mod:`fgfusion.sim.render`).
"""

from __future__ import annotations

from ..types import Sequence
from .thesis import ThesisScenario, simulate_thesis

__all__ = ["load", "simulate_thesis", "ThesisScenario", "SCENARIOS"]

SCENARIOS = {
    "thesis": "the thesis's ch. 5 experiment: 20 s rest, then roll, pitch and yaw motions (NED)",
    "rest": "the thesis's sensors at rest (60 s by default), for characterisation",
    "random": "the thesis's sensors and SLAM, smooth rotation about all axes at once after the rest",
}

_CAMERA_OPTIONS = {"width", "height", "camera_rate_hz", "fov_deg", "noise_sigma", "blur", "scene", "k1"}


def parse_seeds(text) -> list[int]:
    """``3`` -> [3]; ``"0-4"`` -> [0..4]; ``"1+3+5"`` -> [1, 3, 5]."""
    if isinstance(text, int):
        return [text]
    s = str(text)
    if "-" in s:
        a, b = s.split("-", 1)
        lo, hi = int(a), int(b)
        if hi < lo:
            raise ValueError(f"seeds={s!r}: the range is empty")
        return list(range(lo, hi + 1))
    return [int(x) for x in s.replace("+", " ").split()]


def load(path: str, *, seed: int = 0, seeds=None, camera: bool = False, **options) -> list[Sequence]:
    if path not in SCENARIOS:
        raise ValueError(f"sim:{path}: unknown scenario; known: {', '.join(SCENARIOS)}")
    cam_opts = {k: options.pop(k) for k in list(options) if k in _CAMERA_OPTIONS}
    if cam_opts and not camera:
        raise ValueError(f"sim:{path}: camera option(s) {', '.join(sorted(cam_opts))} need camera=1")
    if path == "random":
        options.setdefault("motion", "random")
    if path == "rest":
        duration = options.pop("duration_s", 60.0)
        options.update(rest_s=duration, duration_s=duration, slam_losses=0)
    out = []
    for s in (parse_seeds(seeds) if seeds is not None else [seed]):
        seq = simulate_thesis(seed=s, **options)
        seq.name = f"sim:{path}:seed={s}"
        if camera:
            from .render import add_camera  # OpenCV: extra "camera"
            if "camera_rate_hz" in cam_opts:
                cam_opts["rate_hz"] = cam_opts.pop("camera_rate_hz")
            if "k1" in cam_opts:
                cam_opts["dist"] = (float(cam_opts.pop("k1")), 0.0, 0.0, 0.0)
            seq = add_camera(seq, seed=s, **cam_opts)
        out.append(seq)
    return out
