"""Back-end benchmarks: the promises of the graph issue, measured by the same code as the CLI."""

from __future__ import annotations

import pytest

from gpc_server.bench.graph import consistency, g2o, robustness, speed


@pytest.mark.slow
def test_anees_of_fifty_matched_noise_runs_is_inside_the_95_bounds() -> None:
    result = consistency(50)
    lo, hi = result["bounds"]
    assert lo <= result["anees"] <= hi
    assert result["n_poses"] == 200


def test_consistency_keys_and_a_quick_run() -> None:
    result = consistency(4, agents=2, steps=60)
    assert set(result) >= {"anees", "bounds", "inside_7815_frac"}
    assert 0.5 < result["anees"] < 10.0


def test_speed_reports_ours_bare_ratio_marginals_and_memory() -> None:
    (row,) = speed([3], steps=30, with_rebase=True)
    assert set(row) >= {
        "ours_ms_median",
        "bare_ms_median",
        "ratio",
        "marginals_ms_median",
        "peak_rss_mb",
    }
    assert row["ratio"] > 0 and row["peak_rss_mb"] > 0
    assert set(row["gc_ms"]) == {"ours", "per_packet", "bare_loop", "update_only"}
    assert row["ratio_per_packet"] > 0 and row["per_packet_ms_median"] >= 0
    # where our side's time goes: the parts add up to the pass's total, iSAM2 the largest here
    phases = row["ours_phases"]
    parts = ("step_ms", "update_python_ms", "isam2_update_ms")
    assert abs(sum(phases[k] for k in parts) - phases["total_ms"]) < 1e-9 * phases["total_ms"]
    assert all(phases[k] >= 0 for k in parts) and phases["isam2_update_ms"] > 0
    assert phases["odometry_packets"] == 3 * row["steps"]
    # the default config rebases (snapshots): measured apart, the interleaved loop has none
    assert row["ratio_default_config"] > 0 and row["rebases_default_config"] >= 0


def test_g2o_matches_bare_gtsam(data_dir) -> None:  # type: ignore[no-untyped-def]
    for row in g2o(["intel", "M3500"], data_dir):
        assert row["rel_diff"] < 1e-6


@pytest.mark.slow
def test_false_factors_keep_rmse_within_ten_percent() -> None:
    result = robustness(1, steps=300)
    assert result["rmse_vs_dead_reckoning"] < 0.5
    for ratio in result["false_factor_rmse_ratio"].values():
        assert ratio <= 1.10
