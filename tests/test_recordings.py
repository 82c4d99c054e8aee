"""Loader and validator: both file formats, gzip, every validation error, skip-bad-rows, real data."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

import numpy as np
import pytest

from risk_labels.recordings import (
    DEFAULT_VRU_SIZE_M,
    RecordingError,
    case_scenario,
    load_recording,
    load_recordings,
    states_at_frames,
)

FIXTURE = Path(__file__).parent / "fixtures" / "synthetic_tracks.csv"
HEADER = FIXTURE.read_text().splitlines()[0]
ROWS = FIXTURE.read_text().splitlines()[1:]


def write(
    tmp_path: Path, lines: list[str], name: str = "SCEN_A/vehicle_tracks_000.csv", header: str = HEADER
) -> Path:
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    text = header + "\n" + "\n".join(lines) + "\n"
    if name.endswith(".gz"):
        with gzip.open(path, "wt") as fh:
            fh.write(text)
    else:
        path.write_text(text)
    return path


def fields(line: str) -> list[str]:
    return line.split(",")


def replace_field(line: str, column: str, value: str) -> str:
    f = fields(line)
    f[HEADER.split(",").index(column)] = value
    return ",".join(f)


def test_plain_fixture_is_dense_and_named_after_folder_and_stem(tmp_path):
    path = write(tmp_path, ROWS)
    rec = load_recording(path)
    assert rec.name == "SCEN_A/vehicle_tracks_000"
    assert rec.scenario == "SCEN_A"
    assert list(rec.track_ids) == [1, 2, 3, 5, 7]
    assert list(rec.frame_ids) == list(range(1, 61))
    assert rec.x.shape == rec.valid.shape == (5, 60)
    assert rec.valid.sum() == len(ROWS)
    assert list(rec.valid.sum(axis=1)) == [60, 60, 40, 31, 40]
    assert list(rec.agent_type) == ["car", "car", "car", "car", "bicycle"]
    assert rec.skipped_rows == 0
    # one value checked against its csv row: track 3, frame 10 is its first row
    row = next(r for r in ROWS if r.startswith("3,10,"))
    f = fields(row)
    a, t = 2, 9
    assert rec.valid[a, t] and not rec.valid[a, t - 1]
    assert rec.x[a, t] == float(f[4]) and rec.vy[a, t] == float(f[7]) and rec.psi[a, t] == float(f[8])
    assert rec.length[a] == float(f[9]) and rec.width[a] == float(f[10])
    assert np.all(rec.x[~rec.valid] == 0.0)


def test_pedestrian_without_heading_or_size_gets_velocity_heading_and_default_size(tmp_path):
    rec = load_recording(write(tmp_path, ROWS))
    a = int(np.flatnonzero(rec.track_ids == 7)[0])
    assert (rec.length[a], rec.width[a]) == DEFAULT_VRU_SIZE_M["bicycle"]
    assert np.allclose(rec.psi[a, rec.valid[a]], -np.pi / 2)  # it walks towards -y


def test_vru_heading_is_causal(tmp_path):
    """A pedestrian standing still (no usable velocity direction) before walking off: its heading
    at a frame must not depend on later frames, or window histories would see the future."""
    header = "track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"
    rows = []
    for f in range(1, 21):
        v = 0.0 if f <= 8 else 1.2  # still for 8 frames, then walks towards +y (heading pi/2)
        rows.append(f"9,{f},{f * 100},pedestrian/bicycle,5.0,{0.12 * max(f - 8, 0):.3f},0.0,{v},,,")
    full = load_recording(write(tmp_path, rows, "S/vehicle_tracks_000.csv", header))
    for cut in (4, 8, 12):
        early = load_recording(write(tmp_path, rows[:cut], f"S/vehicle_tracks_{cut:03d}.csv", header))
        np.testing.assert_array_equal(early.psi[0], full.psi[0, :cut])
    assert np.all(full.psi[0, 8:] == pytest.approx(np.pi / 2))  # walking: velocity direction
    assert np.all(full.psi[0, :8] == 0.0)  # never moved yet: no direction known


def test_gzip_equals_plain(tmp_path):
    plain = load_recording(write(tmp_path, ROWS))
    gz = load_recording(write(tmp_path, ROWS, "SCEN_A/vehicle_tracks_000.csv.gz"))
    assert gz.name == plain.name
    for k in ("x", "y", "vx", "vy", "psi", "valid", "track_ids", "frame_ids", "length", "width"):
        np.testing.assert_array_equal(getattr(gz, k), getattr(plain, k))


def test_row_order_in_file_does_not_matter_across_tracks(tmp_path):
    by_frame = sorted(ROWS, key=lambda r: (int(fields(r)[1]), int(fields(r)[0])))
    a = load_recording(write(tmp_path, ROWS))
    b = load_recording(write(tmp_path, by_frame, "SCEN_A/vehicle_tracks_001.csv"))
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.valid, b.valid)


def case_lines() -> tuple[str, list[str]]:
    lines = []
    for case in (2, 1, 10):  # deliberately unsorted case ids
        for r in ROWS:
            if int(fields(r)[1]) <= 20 + case:
                lines.append(f"{case},{r}")
    return "case_id," + HEADER, lines


def test_case_format_gives_one_recording_per_case(tmp_path):
    header, lines = case_lines()
    path = write(tmp_path, lines, "cases/DR_TEST_Scene_train.csv.gz", header=header)
    assert case_scenario(path) == "DR_TEST_Scene"
    recs = load_recordings(path)
    assert [r.case_id for r in recs] == [1, 2, 10]
    assert [r.name for r in recs] == [f"DR_TEST_Scene/DR_TEST_Scene_train/case_{c}" for c in (1, 2, 10)]
    assert all(r.scenario == "DR_TEST_Scene" for r in recs)
    assert [r.num_frames for r in recs] == [21, 22, 30]
    plain = load_recording(write(tmp_path, ROWS))
    np.testing.assert_array_equal(recs[2].x, plain.x[:, :30])
    with pytest.raises(RecordingError, match="3 cases"):
        load_recording(path)


def test_folder_is_searched_recursively_and_sorted(tmp_path):
    write(tmp_path, ROWS, "B/vehicle_tracks_001.csv")
    write(tmp_path, ROWS, "A/vehicle_tracks_002.csv.gz")
    write(tmp_path, ROWS, "A/sub/vehicle_tracks_000.csv")
    (tmp_path / "A" / "notes.txt").write_text("not a recording")
    names = [r.name for r in load_recordings(tmp_path)]
    assert names == ["sub/vehicle_tracks_000", "A/vehicle_tracks_002", "B/vehicle_tracks_001"]


# ---------- validation: every error names file, line and column ----------

BAD_CASES = [
    ("non-numeric", lambda r: replace_field(r, "vx", "fast"), "vx", "not a number"),
    ("non-integer id", lambda r: replace_field(r, "track_id", "P1"), "track_id", "not an integer"),
    ("nan", lambda r: replace_field(r, "y", "nan"), "y", "missing or NaN"),
    ("empty", lambda r: replace_field(r, "x", ""), "x", "missing or NaN"),
    ("car without heading", lambda r: replace_field(r, "psi_rad", ""), "psi_rad", "missing or NaN"),
    ("inf", lambda r: replace_field(r, "vy", "inf"), "vy", "infinite"),
    ("zero length", lambda r: replace_field(r, "length", "0"), "length", "must be positive"),
    ("negative width", lambda r: replace_field(r, "width", "-1.8"), "width", "must be positive"),
    (
        "unknown type",
        lambda r: replace_field(r, "agent_type", "spaceship"),
        "agent_type",
        "unknown agent type",
    ),
]


@pytest.mark.parametrize(("label", "corrupt", "column", "reason"), BAD_CASES, ids=[c[0] for c in BAD_CASES])
def test_each_bad_value_is_reported_with_file_line_and_column(tmp_path, label, corrupt, column, reason):
    lines = list(ROWS)
    k = 41  # a car row (track 1); the file line is k + 2
    lines[k] = corrupt(lines[k])
    path = write(tmp_path, lines)
    with pytest.raises(RecordingError) as info:
        load_recording(path)
    err = info.value
    assert (err.path, err.line, err.column) == (str(path), k + 2, column)
    assert reason in str(err) and str(path) in str(err) and f"line {k + 2}" in str(err)
    rec = load_recording(path, skip_bad_rows=True)
    assert rec.skipped_rows == 1
    assert rec.valid.sum() == len(ROWS) - 1


def test_duplicate_track_frame_is_reported_at_the_second_occurrence(tmp_path):
    lines = list(ROWS)
    lines.insert(11, lines[10])
    path = write(tmp_path, lines)
    with pytest.raises(RecordingError, match="duplicate") as info:
        load_recording(path)
    assert (info.value.line, info.value.column) == (13, "frame_id")
    assert "lines 12 and 13" in str(info.value)
    assert load_recording(path, skip_bad_rows=True).skipped_rows == 1


def test_duplicate_after_later_frames_is_a_duplicate_naming_both_lines(tmp_path):
    """A repeated (track_id, frame_id) further down the track is a duplicate, not "out of order"."""
    lines = list(ROWS)
    lines.insert(20, lines[3])  # track 1, frame 4 again after frames 5..20
    path = write(tmp_path, lines)
    with pytest.raises(RecordingError, match=r"duplicate row for \(track_id=1, frame_id=4\): lines 5 and 22"):
        load_recording(path)
    rec = load_recording(path, skip_bad_rows=True)
    assert rec.skipped_rows == 1 and rec.valid.sum() == len(ROWS)


def test_frames_out_of_order_within_a_track(tmp_path):
    lines = list(ROWS)
    lines[5], lines[6] = lines[6], lines[5]  # frames 6, 7 of track 1 swapped
    path = write(tmp_path, lines)
    with pytest.raises(RecordingError, match="out of order") as info:
        load_recording(path)
    assert (info.value.line, info.value.column) == (8, "frame_id")
    rec = load_recording(path, skip_bad_rows=True)
    assert rec.skipped_rows == 1 and not rec.valid[0, 5] and rec.valid[0, 6]


def test_wrong_field_count_names_the_line(tmp_path):
    lines = list(ROWS)
    lines[3] = ",".join(fields(lines[3])[:-2])
    path = write(tmp_path, lines)
    with pytest.raises(RecordingError, match="expected 11 fields, got 9") as info:
        load_recording(path)
    assert info.value.line == 5
    assert load_recording(path, skip_bad_rows=True).skipped_rows == 1


def test_blank_lines_are_ignored_and_do_not_shift_line_numbers(tmp_path):
    lines = list(ROWS)
    lines.insert(3, "")
    lines[10] = replace_field(lines[10], "x", "inf")
    path = write(tmp_path, lines)
    with pytest.raises(RecordingError) as info:
        load_recording(path)
    assert (info.value.line, info.value.column) == (12, "x")
    rec = load_recording(path, skip_bad_rows=True)
    assert rec.skipped_rows == 1 and rec.valid.sum() == len(ROWS) - 1


def test_first_error_in_file_order_is_reported_and_all_bad_rows_are_counted(tmp_path):
    lines = list(ROWS)
    lines[100] = replace_field(lines[100], "x", "abc")
    lines[20] = replace_field(lines[20], "width", "0")
    lines[150] = replace_field(lines[150], "agent_type", "ufo")
    path = write(tmp_path, lines)
    with pytest.raises(RecordingError) as info:
        load_recording(path)
    assert (info.value.line, info.value.column) == (22, "width")
    assert load_recording(path, skip_bad_rows=True).skipped_rows == 3


def test_missing_column_empty_file_and_missing_file(tmp_path):
    header = HEADER.replace(",vy", "")
    lines = [",".join(f for i, f in enumerate(fields(r)) if i != 7) for r in ROWS]
    path = write(tmp_path, lines, header=header)
    with pytest.raises(RecordingError, match="missing column") as info:
        load_recording(path)
    assert (info.value.line, info.value.column) == (1, "vy")
    empty = tmp_path / "X" / "empty.csv"
    empty.parent.mkdir()
    empty.write_text("")
    with pytest.raises(RecordingError, match="empty file"):
        load_recording(empty)
    only_header = write(tmp_path, [], "X/header_only.csv")
    with pytest.raises(RecordingError, match="no valid data rows"):
        load_recording(only_header)
    with pytest.raises(RecordingError, match="does not exist"):
        load_recording(tmp_path / "nope.csv")


def test_recording_error_is_a_value_error():
    assert issubclass(RecordingError, ValueError)


def test_states_at_frames_flattens_valid_agents_with_frame_groups(tmp_path):
    rec = load_recording(write(tmp_path, ROWS))
    frames = np.array([0, 9, 35])
    curv = np.arange(rec.valid.size, dtype=float).reshape(rec.valid.shape)
    states, a, t = states_at_frames(rec, frames, curv)
    assert states.n == int(rec.valid[:, frames].sum())
    assert np.all(rec.valid[a, t])
    np.testing.assert_array_equal(states.group, t)
    np.testing.assert_array_equal(states.x, rec.x[a, t])
    np.testing.assert_array_equal(states.curvature, curv[a, t])
    np.testing.assert_array_equal(states.length, rec.length[a])
    assert list(np.unique(t)) == [0, 9, 35]
    assert np.all(np.diff(t) >= 0)  # frame by frame


# ---------- real data ----------


def test_real_recording_loads_sanely(gl_recording_path):
    rec = load_recording(gl_recording_path)
    assert rec.name == "DR_USA_Intersection_GL/vehicle_tracks_000"
    assert rec.valid.shape == (rec.num_agents, rec.num_frames) and rec.num_agents > 50
    assert np.all(np.diff(rec.frame_ids) == 1)
    for k in ("x", "y", "vx", "vy", "psi"):
        assert np.all(np.isfinite(getattr(rec, k)[rec.valid]))
    assert np.all(rec.length > 0) and np.all(rec.width > 0)
    assert np.all(rec.valid.any(axis=1))  # every track has at least one frame
    speed = np.hypot(rec.vx, rec.vy)[rec.valid]
    assert 0 < np.median(speed) < 30


def test_real_case_file_loads(data_root, tmp_path):
    src = data_root / "cases" / "DR_USA_Intersection_GL_train.csv.gz"
    if not src.is_file():
        pytest.skip(f"{src} not present")
    recs = load_recordings(src)
    assert len(recs) > 10
    assert all(r.scenario == "DR_USA_Intersection_GL" for r in recs)
    assert all(r.num_frames <= 40 for r in recs)
    assert all(np.all(np.isfinite(r.psi[r.valid])) for r in recs)  # pedestrians get a heading
    shutil.copy(src, tmp_path / "copy.csv.gz")
    assert len(load_recordings(tmp_path)) == len(recs)


def corrupt_gzip(tmp_path: Path, name: str = "SCEN_A/vehicle_tracks_000.csv.gz") -> Path:
    """A gzip recording whose deflate stream is damaged a few hundred bytes in (past the header
    line): zlib fails mid-file with e.g. 'invalid distance too far back'."""
    path = write(tmp_path, ROWS * 4, name=name)
    data = bytearray(path.read_bytes())
    for k in range(300, 308):
        data[k] ^= 0xFF
    path.write_bytes(bytes(data))
    return path


def test_corrupt_gzip_is_a_recording_error_naming_the_file(tmp_path):
    path = corrupt_gzip(tmp_path)
    with pytest.raises(RecordingError, match="corrupt or truncated gzip") as info:
        load_recording(path)
    assert info.value.path == str(path) and str(path) in str(info.value)


def test_truncated_gzip_is_a_recording_error(tmp_path):
    path = write(tmp_path, ROWS, name="SCEN_A/vehicle_tracks_001.csv.gz")
    path.write_bytes(path.read_bytes()[:-40])
    with pytest.raises(RecordingError, match="cannot read file"):
        load_recording(path)


def test_messages_print_plain_numbers(tmp_path):
    lines = list(ROWS)
    lines[4] = replace_field(lines[4], "width", "-4.2")
    path = write(tmp_path, lines)
    with pytest.raises(RecordingError, match=r"must be positive, got -4\.2 ") as info:
        load_recording(path)
    assert "np." not in str(info.value)


def test_recording_error_survives_pickling():
    """Labelling workers send it through a process pool."""
    import pickle

    err = pickle.loads(pickle.dumps(RecordingError("a/b.csv", 7, "x", "not a number: 'abc'")))
    assert (err.path, err.line, err.column, err.reason) == ("a/b.csv", 7, "x", "not a number: 'abc'")
    assert str(err) == "a/b.csv, line 7, column 'x': not a number: 'abc'"


def test_a_folder_is_not_a_recording_file(tmp_path):
    with pytest.raises(RecordingError, match="is a folder"):
        load_recording(tmp_path)
