"""The camera-rate regime resolved in one place (graph.params.resolve_slam_regime): the SLAM
heading walk, the gyro bias walk and the SLAM factors' follow decided together, from the rule,
the stream's A chain and its pose rate."""

from __future__ import annotations

import numpy as np
import pytest

from fgfusion.graph.params import (
    DEG,
    SLAM_CAMERA_RATE_HZ,
    SLAM_HEADING_WALK_CAMERA_RATE,
    SmootherParams,
    at_camera_rate,
    median_pose_interval_s,
    resolve_slam_regime,
)


def _real(**kw) -> SmootherParams:
    return SmootherParams(profile="real", **kw).resolved(None, online=True)


def test_camera_rate_poses_turn_the_three_on_together():
    p = _real()
    assert p.slam_heading_walk_rad_per_sqrt_s == "camera-rate"
    r = resolve_slam_regime(p, online=True, windowed=False, links=90, pose_interval_s=0.05)
    assert r.camera_rate and "20.0 Hz" in r.why
    assert r.heading_walk_rad_per_sqrt_s == SLAM_HEADING_WALK_CAMERA_RATE
    assert r.bias_walk_rad_s_per_sqrt_s == p.bias_walk_camera_rate_rad_s_per_sqrt_s == 1e-3 * DEG
    assert r.follow_rad == p.isam2_relinearize_threshold


@pytest.mark.parametrize("links, interval", [(90, 0.65), (0, 0.05), (90, None)])
def test_keyframe_rate_no_chain_or_too_few_poses_leave_the_three_off(links, interval):
    """A keyframe-rate stream (~1.5 Hz), no A chain, fewer than three poses known: stiff walk,
    the mode's bias walk (the real profile's 1e-2°/s/√s), no follow."""
    p = _real()
    r = resolve_slam_regime(p, online=True, windowed=False, links=links, pose_interval_s=interval)
    assert not r.camera_rate and r.why
    assert r.heading_walk_rad_per_sqrt_s == 0.0
    assert r.bias_walk_rad_s_per_sqrt_s == p.bias_walk_rad_s_per_sqrt_s == 1e-2 * DEG
    assert r.follow_rad == 0.0


def test_follow_only_in_full_history_isam2_and_explicit_values_win():
    p = _real()
    assert resolve_slam_regime(p, online=True, windowed=True, links=90, pose_interval_s=0.05).follow_rad == 0.0
    assert resolve_slam_regime(p, online=False, windowed=False, links=90, pose_interval_s=0.05).follow_rad == 0.0
    given = _real(online_slam_follow_rad=0.003, bias_walk_camera_rate_rad_s_per_sqrt_s=None,
                  bias_walk_online_rad_s_per_sqrt_s=2e-3 * DEG)
    r = resolve_slam_regime(given, online=True, windowed=False, links=90, pose_interval_s=0.05)
    assert r.camera_rate and r.follow_rad == 0.003 and r.bias_walk_rad_s_per_sqrt_s == 2e-3 * DEG
    off = resolve_slam_regime(given, online=True, windowed=False, links=90, pose_interval_s=0.65)
    assert off.follow_rad == 0.003  # (an explicit threshold: on anywhere)


def test_other_rules_are_not_the_regime_and_keep_their_walk():
    """fg-batch's "estimate" (and a number) is Problem's own walk: the regime leaves it (None),
    the bias walk is the mode's."""
    p = SmootherParams(profile="real").resolved(None, online=False)
    assert p.slam_heading_walk_rad_per_sqrt_s == "estimate"
    r = resolve_slam_regime(p, online=False, windowed=False, links=90, pose_interval_s=0.05)
    assert not r.camera_rate and r.heading_walk_rad_per_sqrt_s is None
    assert r.bias_walk_rad_s_per_sqrt_s == p.bias_walk_rad_s_per_sqrt_s
    assert "slam_heading_walk_rad_per_sqrt_s" not in r.as_params(online=False)


def test_as_params_give_the_regime_explicitly():
    """The parameters as used (SmootherResult.params) say the regime's values, the rule applied:
    resolved again from them, the same values (and no camera-rate swap left to apply)."""
    p = _real()
    r = resolve_slam_regime(p, online=True, windowed=False, links=90, pose_interval_s=0.05)
    used = SmootherParams(**{**p.__dict__, **r.as_params(online=True)})
    assert used.slam_heading_walk_rad_per_sqrt_s == SLAM_HEADING_WALK_CAMERA_RATE
    again = resolve_slam_regime(used, online=True, windowed=False, links=90, pose_interval_s=0.05)
    assert not again.camera_rate  # (the rule is a number now)
    assert (again.bias_walk_rad_s_per_sqrt_s, again.follow_rad) == (r.bias_walk_rad_s_per_sqrt_s, r.follow_rad)


def _check_value_reference(name, annotation, value):
    """registry.check_value as it was written before its annotation parse was memoised."""
    from fgfusion.registry import _KINDS

    kinds = [k.strip() for k in annotation.split("|")]
    if not all(k in _KINDS or k == "None" for k in kinds):
        return
    if value is None:
        if "None" in kinds:
            return
    elif any(k in _KINDS and isinstance(value, _KINDS[k][0])
             and (k == "bool" or not isinstance(value, bool)) for k in kinds):
        return
    want = " or ".join(_KINDS[k][1] if k in _KINDS else "unset (none)" for k in kinds)
    raise ValueError(f"{name}: expected {want}, got {value!r}")


def test_check_value_accepts_and_refuses_as_before():
    """The memoised annotation parse: every annotation x value accepted or refused (with the same
    message) as by the parse per call."""
    import numpy as np

    from fgfusion.registry import check_value

    annotations = ["int", "float", "str", "bool", "float | None", "int | None", "str | None", "bool | None",
                   "float | str | None", "Path | None", "dict", "tuple[float, float] | None"]
    values = [None, 0, 3, 2.5, np.float64(1.5), np.int64(2), True, False, "x", [1.0], {"a": 1}]

    def outcome(f, a, v):
        try:
            f("field", a, v)
            return "ok"
        except ValueError as exc:
            return str(exc)

    for a in annotations:
        for v in values:
            assert outcome(check_value, a, v) == outcome(_check_value_reference, a, v), (a, v)


def test_resolved_sets_extra_fields_in_the_one_copy():
    """``resolved(**changes)``: the same params as resolving then replacing (the online modes' rest
    window, smoother.mode_params), and a copy whatever the profile had resolved already."""
    from dataclasses import replace

    p = SmootherParams(profile="real")
    assert p.resolved(None, online=True, rest_s=2.5) == replace(p.resolved(None, online=True), rest_s=2.5)
    done = p.resolved(None, online=True)
    assert done.resolved(None, online=True) is done
    assert done.resolved(None, online=True, rest_s=1.0).rest_s == 1.0
    with pytest.raises(ValueError, match="rest_s"):
        p.resolved(None, online=True, rest_s=-1.0)


def test_the_camera_rate_rule_is_one_median_interval_against_the_one_rate():
    """At a camera's rate: the poses' median interval at most 1 / SLAM_CAMERA_RATE_HZ (the regime and the
    windowed join read the same rule); fewer than three poses: not decided, not camera rate."""
    dt = 1.0 / SLAM_CAMERA_RATE_HZ
    t = np.cumsum([0.0, dt, dt, 3 * dt])  # intervals dt, dt, 3 dt: median dt
    assert median_pose_interval_s(t) == pytest.approx(dt) and at_camera_rate(median_pose_interval_s(t))
    assert not at_camera_rate(median_pose_interval_s(np.cumsum([0.0, 1.5 * dt, 1.5 * dt, dt])))
    assert median_pose_interval_s(t[:2]) is None and not at_camera_rate(None)
