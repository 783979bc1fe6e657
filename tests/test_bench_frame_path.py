"""bench.frame_path runs the composed robot's frame path and reports every stage (figures not checked:
timing belongs to the bench, not the tests)."""

from __future__ import annotations

from bench import frame_path


def test_frame_path_bench_reports_every_stage() -> None:
    result = frame_path.run(fps=0.0, frames=20)
    for stage in frame_path.STAGES:
        assert result[stage]["wall_median_us"] > 0
        assert result[stage]["cpu_median_us"] >= 0
