"""Windows loaded from a shard as ValidatedSegment (`training.cache.windows_pass_validation`):
the array-wide checks agree with `validate_segment` window by window, on synthetic and real
windows, and every kind of bad value leaves the window to `validate_segment`'s own error."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from synthetic_windows import synthetic_windows

from model.features import FeatureConfig, SegmentError, ValidatedSegment, validate_segment
from training.cache import arrays_to_windows, windows_pass_validation, windows_to_arrays

CFG = FeatureConfig()


def assert_same_segment(fast, ref) -> None:
    for field in dataclasses.fields(ref):
        a, b = getattr(fast, field.name), getattr(ref, field.name)
        if isinstance(b, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b), field.name
        elif field.name == "polylines":
            assert [p.type for p in a] == [p.type for p in b]
            for p, q in zip(a, b, strict=True):
                assert p.points.dtype == q.points.dtype and np.array_equal(p.points, q.points)
        else:
            assert a == b, field.name


def check_against_validate_segment(arrays: dict[str, np.ndarray]) -> None:
    fast = arrays_to_windows(arrays, validate=CFG)
    plain = arrays_to_windows(arrays)
    for f, p in zip(fast, plain, strict=True):
        assert type(f.segment) is ValidatedSegment
        assert_same_segment(f.segment, validate_segment(p.segment, CFG))


def test_synthetic_windows_load_as_validate_segment_makes_them():
    windows = synthetic_windows(24, seed=5)
    assert any(not w.segment.valid.all() for w in windows)  # some unobserved frames (zeroed)
    check_against_validate_segment(windows_to_arrays(windows, CFG))


def test_real_windows_load_as_validate_segment_makes_them(gl_recording_path):
    from model.maps import find_map, load_map
    from risk_labels.recordings import load_recording
    from training.windows import windows_from_recording

    rec = load_recording(gl_recording_path)
    cut = {k: getattr(rec, k)[:, :300] for k in ("x", "y", "vx", "vy", "psi", "valid")}
    short = dataclasses.replace(rec, frame_ids=rec.frame_ids[:300], **cut)
    windows = windows_from_recording(short, {"risk": np.where(short.valid, 1.0, np.nan)}, CFG,
                                     load_map(find_map(rec.scenario, gl_recording_path)))
    assert len(windows) > 10 and all(w.segment.polylines for w in windows)
    check_against_validate_segment(windows_to_arrays(windows, CFG))


def _observed(a, name):
    """The first observed (window, agent, frame): window 0's."""
    return tuple(np.argwhere(a["hist_valid"])[0])


def _windows(seed: int):
    """Six synthetic windows, the first with two or more agents and a polyline (what the
    corruptions below change)."""
    return [w for w in synthetic_windows(40, seed=seed) if w.num_agents >= 2 and w.segment.polylines][:6]


CORRUPTIONS = {
    "nan_x": lambda a: a["hist_x"].__setitem__(_observed(a, "x"), np.nan),
    "inf_vy": lambda a: a["hist_vy"].__setitem__(_observed(a, "vy"), np.inf),
    "nan_heading": lambda a: a["hist_heading"].__setitem__(_observed(a, "heading"), np.nan),
    "far_y": lambda a: a["hist_y"].__setitem__(_observed(a, "y"), 2 * CFG.max_coordinate_m),
    "zero_length": lambda a: a["length"].__setitem__((0, 0), 0.0),
    "nan_width": lambda a: a["width"].__setitem__((0, 0), np.nan),
    "dt": lambda a: a["dt"].__setitem__(0, 2 * CFG.dt),
    "duplicate_id": lambda a: a["track_ids"].__setitem__((0, 1), a["track_ids"][0, 0]),
    "never_observed": lambda a: a["hist_valid"].__setitem__((0, 0), False),
    "polyline_nan": lambda a: a["poly_points"].__setitem__((0, 1), np.nan),
    "polyline_far": lambda a: a["poly_points"].__setitem__((0, 0), -2 * CFG.max_coordinate_m),
}


@pytest.mark.parametrize("kind", sorted(CORRUPTIONS))
def test_a_bad_window_is_left_to_validate_segment_and_the_others_pass(kind):
    arrays = windows_to_arrays(_windows(1), CFG)
    CORRUPTIONS[kind](arrays)
    ok = windows_pass_validation(arrays, np.arange(len(arrays["start_frame"])), CFG)
    assert not ok[0] and ok[1:].all()
    windows = arrays_to_windows(arrays, validate=CFG)
    assert type(windows[0].segment) is not ValidatedSegment
    with pytest.raises(SegmentError):
        validate_segment(windows[0].segment, CFG)
    assert all(type(w.segment) is ValidatedSegment for w in windows[1:])


def test_unobserved_values_are_not_checked_and_come_back_zero():
    arrays = windows_to_arrays(_windows(2), CFG)
    w, i, t = np.argwhere(~arrays["hist_valid"] & (np.arange(arrays["track_ids"].shape[1])
                                                    < arrays["num_agents"][:, None])[..., None])[0]
    arrays["hist_x"][w, i, t] = np.nan  # ignored by validate_segment, zeroed in its copy
    windows = arrays_to_windows(arrays, validate=CFG)
    assert type(windows[w].segment) is ValidatedSegment and windows[w].segment.x[i, t] == 0.0


def test_only_the_requested_windows_are_built_in_the_requested_order():
    windows = synthetic_windows(8, seed=4)
    arrays = windows_to_arrays(windows, CFG)
    picked = arrays_to_windows(arrays, [5, 1, 6], validate=CFG)
    assert [w.start_frame for w in picked] == [windows[k].start_frame for k in (5, 1, 6)]
    assert [w.segment.id for w in picked] == [windows[k].segment.id for k in (5, 1, 6)]
