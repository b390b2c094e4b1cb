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
