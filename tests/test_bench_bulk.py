"""``bench bulk``: its figures are consistent (not timed: the speeds are not asserted)."""
from __future__ import annotations

import pytest


@pytest.mark.slow
def test_bench_bulk_reports_sgbms_rate_beside_the_engines():
    pytest.importorskip("ray")
    from pipeline.bench import bulk

    r = bulk.run_bench(frames=16, clip_size=(256, 64), log=lambda m: None)
    assert r["statuses"]["local"] == ["done"] * bulk.RECORDINGS and r["ssim_csv_identical"]
    assert r["sgbm_frames_per_s"] == pytest.approx(bulk.RECORDINGS * 16 / r["sgbm_s"])
    assert r["ratio_vs_sgbm"] == pytest.approx(r["local_frames_per_s"] / r["sgbm_frames_per_s"])
    assert "network / SGBM frames/s" in bulk.format_table(r)
