"""The front-end bench times the tracked region and the tag path beside their bare references."""
import pytest

from vservo.bench import frontend


def test_frontend_bench_reports_tracking_and_tags_side_by_side():
    result, text = frontend.run(quick=True)
    for name, reference in (("tracking", "extract_features"), ("tags", "detectMarkers (bare)")):
        rows = result[name]["rows"]
        assert list(rows)[0] == reference and rows[reference]["ratio"] == 1.0
        assert all(r["median_us"] > 0 for r in rows.values()) and isinstance(result[name]["meets_target"], bool)
        assert f"{name} per 640×480 frame" in text
    rows, parts = result["tags"]["rows"], result["tags"]["parts_us"]
    assert list(parts) == ["detection bookkeeping", "edge fit", "pose", "tag_features"]
    whole = rows["tag: found, pose, moments"]["median_us"] - rows["detectMarkers (bare)"]["median_us"]
    assert sum(parts.values()) == pytest.approx(whole)   # the stages add up to the whole path's extra
