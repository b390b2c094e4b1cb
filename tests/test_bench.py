"""`crowd bench` runs and reports what it promises (correctness of the report, not speed)."""

import json
import subprocess
import sys

FIELDS = {"instances", "frame_ms", "pose_ms", "skin_ms", "draw_ms", "skin_verts_per_s",
          "numpy_verts_per_s", "torch_lbs_verts_per_s", "max_abs_err_m"}


def test_bench_json_report():
    res = subprocess.run([sys.executable, "-m", "crowd.app.cli", "bench", "--instances", "2,3",
                          "--frames", "1", "--size", "64x48", "--json"],
                         capture_output=True, text=True, check=True, timeout=300)
    report = json.loads(res.stdout)
    assert report["renderer"] and report["template_vertices"] > 8000
    assert [r["instances"] for r in report["runs"]] == [2, 3]
    for run in report["runs"]:
        assert FIELDS <= set(run)
        assert run["max_abs_err_m"] < 1e-4  # GPU vertices within 0.1 mm of numpy
        assert run["skin_verts_per_s"] > 0 and run["numpy_verts_per_s"] > 0
    assert "N=2:" in res.stderr  # progress goes to stderr when --json owns stdout


def test_bench_scene_reports_each_frame_per_level(tmp_path):
    """`crowd bench --scene` with both paths: per frame the people, those in view per level
    and the vertices skinned add up (everyone at level 0 with --lod off, only those in view
    with it on), and each mode's first frame is written."""
    res = subprocess.run([sys.executable, "-m", "crowd.app.cli", "bench", "--scene",
                          "scenes/small.toml", "--instances", "6", "--lod", "both",
                          "--frames", "2", "--size", "160x90", "--json", "--out",
                          str(tmp_path)], capture_output=True, text=True, check=True,
                         timeout=300)
    report = json.loads(res.stdout)
    assert [m["name"] for m in report["modes"]] == ["off", "on"]
    assert "MSAA" in report["antialiasing"]
    frames = report["frames"]
    assert [(f["mode"], f["frame"]) for f in frames] == [("off", 0), ("off", 1), ("on", 0),
                                                          ("on", 1)]
    for f in frames:
        assert f["people"] == 6 and sum(f["per_level"]) == f["in_view"] > 0
        assert min(f[k] for k in ("pose_ms", "cull_ms", "skin_ms", "draw_ms",
                                  "frame_ms")) > 0
    off, on = frames[0], frames[2]
    assert off["per_level"][1:] == [0] * (len(off["per_level"]) - 1)
    assert on["vertices_skinned"] < off["vertices_skinned"]   # 160x90: nobody at level 0
    assert on["per_level"][0] < on["in_view"]
    against = report["against_off"]["on"]
    assert against["speedup"] > 0 and 0 <= against["mean_abs_difference"] < 10
    assert {p.name for p in tmp_path.iterdir()} == {"lod_off.png", "lod_on.png"}
