"""Lanelet2 maps (INTERACTION `.osm`) -> polylines in the recordings' metric frame. numpy only.

INTERACTION projects lat/lon with a UTM projector whose origin is (0, 0): x = easting - easting(0, 0),
y = northing - northing(0, 0), zone 31N. Recorded track coordinates fall on the lanes with exactly
this projection (tests/test_maps.py checks it on a real recording).
"""

from __future__ import annotations

import dataclasses
import functools
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from model.features import POLYLINE_TYPES, Polyline, crop_polyline_list
from model.polylines import resample_polyline

UTM_ZONE: int = 31
UTM_LETTER: str = "N"
CENTERLINE_SPACING_M: float = 1.0  # bounds are resampled at least this densely before averaging
SKIPPED_WAY_TYPES: frozenset[str] = frozenset({"traffic_sign", "traffic_light"})  # sign geometry, not road

MAP_SUFFIX = ".osm"


@dataclasses.dataclass(frozen=True)
class MapData:
    """All polylines of one map: lanelet centerlines and every drawn way (bounds, stop lines, ...)."""

    name: str  # the map file's stem, e.g. "DR_USA_Intersection_GL"
    polylines: tuple[Polyline, ...]
    num_lanelets: int

    def types(self) -> list[str]:
        return [p.type for p in self.polylines]


def project_latlon(lat: np.ndarray, lon: np.ndarray) -> np.ndarray:
    """lat/lon (degrees) -> INTERACTION metres (UTM zone 31N relative to the projection of (0, 0))."""
    import utm

    lat = np.asarray(lat, dtype=np.float64)
    lon = np.asarray(lon, dtype=np.float64)
    e, n, _, _ = utm.from_latlon(lat, lon, force_zone_number=UTM_ZONE, force_zone_letter=UTM_LETTER)
    e0, n0, _, _ = utm.from_latlon(0.0, 0.0, force_zone_number=UTM_ZONE, force_zone_letter=UTM_LETTER)
    return np.stack([np.asarray(e) - e0, np.asarray(n) - n0], axis=-1)


def way_polyline_type(tags: dict[str, str]) -> str:
    """Lanelet2 line-string tags -> one of POLYLINE_TYPES."""
    kind, sub = tags.get("type", ""), tags.get("subtype", "")
    if kind in ("line_thin", "line_thick"):
        return "lane_dashed" if "dashed" in sub else "lane_solid"
    if kind == "virtual":
        return "virtual"
    if kind in ("curbstone", "road_border", "guard_rail", "fence", "wall"):
        return "road_border"
    if kind == "stop_line":
        return "stop_line"
    if kind in ("pedestrian_marking", "zebra_marking"):
        return "crosswalk"
    return "other"


def centerline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Mean of the two bounds resampled to the same count by arc length (bounds already aligned)."""

    def length(p: np.ndarray) -> float:
        return float(np.hypot(*np.diff(p, axis=0).T).sum())

    n = max(
        len(left), len(right), int(np.ceil(max(length(left), length(right)) / CENTERLINE_SPACING_M)) + 1, 2
    )
    return 0.5 * (resample_polyline(left, n) + resample_polyline(right, n))


def align_bounds(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Orient both bounds the same way, along the driving direction (left bound on the left).

    The `.osm` file stores each way once, in whatever direction it was drawn, so a bound shared by
    two lanelets is inverted for one of them.
    """
    same = np.hypot(*(left[0] - right[0])) + np.hypot(*(left[-1] - right[-1]))
    flipped = np.hypot(*(left[0] - right[-1])) + np.hypot(*(left[-1] - right[0]))
    if flipped < same:
        right = right[::-1]
    mid = centerline(left, right)
    direction = mid[-1] - mid[0]
    offset = (resample_polyline(left, 16) - resample_polyline(right, 16)).mean(axis=0)  # right -> left
    if direction[0] * offset[1] - direction[1] * offset[0] < 0:  # left bound on the right: reversed
        left, right = left[::-1], right[::-1]
    return left, right


class MapParseError(ValueError):
    """A map file cannot be read; the message names the file and element."""


def _parse(path: Path) -> MapData:
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise MapParseError(f"map {path}: {exc}") from None
    node_ids, lats, lons = [], [], []
    for nd in root.iter("node"):
        try:
            node_ids.append(int(nd.attrib["id"]))
            lats.append(float(nd.attrib["lat"]))
            lons.append(float(nd.attrib["lon"]))
        except (KeyError, ValueError):
            raise MapParseError(
                f"map {path}: node {nd.attrib.get('id', '?')} lacks a valid id/lat/lon"
            ) from None
    xy = project_latlon(np.array(lats), np.array(lons)) if node_ids else np.zeros((0, 2))
    node_xy = dict(zip(node_ids, xy, strict=True))
    ways: dict[int, tuple[np.ndarray, dict[str, str]]] = {}
    for w in root.iter("way"):
        try:
            wid = int(w.attrib["id"])
            tags = {t.attrib["k"]: t.attrib["v"] for t in w.iter("tag")}
            refs = [int(r.attrib["ref"]) for r in w.iter("nd")]
        except (KeyError, ValueError):
            raise MapParseError(
                f"map {path}: way {w.attrib.get('id', '?')} lacks a valid id, node ref or tag k/v"
            ) from None
        missing = [r for r in refs if r not in node_xy]
        if missing:
            raise MapParseError(f"map {path}: way {wid} refers to missing node {missing[0]}")
        pts = np.array([node_xy[r] for r in refs], dtype=np.float64)
        ways[wid] = (pts.reshape(-1, 2), tags)
    polylines: list[Polyline] = []
    lanelets = 0
    for rel in root.iter("relation"):
        try:
            tags = {t.attrib["k"]: t.attrib["v"] for t in rel.iter("tag")}
            if tags.get("type") != "lanelet":
                continue
            roles = {
                m.attrib.get("role"): int(m.attrib["ref"])
                for m in rel.iter("member")
                if m.attrib.get("type") == "way"
            }
        except (KeyError, ValueError):
            raise MapParseError(
                f"map {path}: relation {rel.attrib.get('id', '?')} lacks a valid member ref or tag k/v"
            ) from None
        if (
            "left" not in roles
            or "right" not in roles
            or roles["left"] not in ways
            or roles["right"] not in ways
        ):
            raise MapParseError(f"map {path}: lanelet {rel.attrib.get('id')} lacks a left or right bound way")
        left, right = ways[roles["left"]][0], ways[roles["right"]][0]
        if len(left) < 2 or len(right) < 2:
            continue
        left, right = align_bounds(left, right)
        polylines.append(Polyline("centerline", centerline(left, right)))
        lanelets += 1
    for _wid, (pts, tags) in sorted(ways.items()):
        if tags.get("type") in SKIPPED_WAY_TYPES or len(pts) < 2:
            continue
        polylines.append(Polyline(way_polyline_type(tags), pts))
    unknown = sorted({p.type for p in polylines} - set(POLYLINE_TYPES))
    if unknown:  # way_polyline_type maps every tag combination onto POLYLINE_TYPES
        raise MapParseError(f"map {path}: polyline types {unknown} are not in POLYLINE_TYPES")
    return MapData(name=path.name.removesuffix(MAP_SUFFIX), polylines=tuple(polylines), num_lanelets=lanelets)


@functools.lru_cache(maxsize=16)
def _load_cached(resolved: str, mtime_ns: int, size: int) -> MapData:
    del mtime_ns, size  # part of the cache key only: an edited file is parsed again
    return _parse(Path(resolved))


def load_map(path: str | Path) -> MapData:
    """Parse a Lanelet2 `.osm` map (cached per file in this process; about 0.1 s uncached)."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        raise MapParseError(f"map {p} does not exist") from None
    return _load_cached(str(p.resolve()), st.st_mtime_ns, st.st_size)


def find_map(
    scenario: str, recording_path: str | Path | None = None, maps_dir: str | Path | None = None
) -> Path | None:
    """The map of `scenario`: `maps_dir/<scenario>.osm` when a maps dir is given, else the `maps/`
    folder of the INTERACTION layout found upwards from the recording file (beside
    `recorded_trackfiles/` or `cases/`). None when there is none (callers then run without a map)."""
    if maps_dir is not None:
        cand = Path(maps_dir) / f"{scenario}{MAP_SUFFIX}"
        return cand if cand.is_file() else None
    if recording_path is None:
        return None
    for parent in list(Path(recording_path).resolve().parents)[:5]:
        cand = parent / "maps" / f"{scenario}{MAP_SUFFIX}"
        if cand.is_file():
            return cand
    return None


def crop_polylines(map_data: MapData | None, center_xy: np.ndarray, radius: float) -> list[Polyline]:
    """The parts of the map's polylines inside the disk (boundary crossings interpolated)."""
    if map_data is None:
        return []
    return crop_polyline_list(map_data.polylines, np.asarray(center_xy, dtype=np.float64), float(radius))
