import io

import gtsam
import numpy as np
import pytest
from graph_scenarios import Scenario, feed

from graph.batch import BatchProblem, solve_gnc, solve_lm
from graph.config import GraphConfig
from graph.fleet_graph import FleetGraph
from graph.g2o import is_3d_g2o, load_g2o, poses_xyt, save_g2o
from graph.keys import pose_key

TINY_G2O = """VERTEX_SE2 0 0 0 0
VERTEX_SE2 1 1.1 0.1 0.05
VERTEX_SE2 2 2.0 -0.1 1.6
EDGE_SE2 0 1 1 0 0 100 0 0 100 0 400
EDGE_SE2 1 2 1 0 1.5708 100 0 0 100 0 400
EDGE_SE2 0 2 2 0 1.5708 100 0 0 100 0 400
"""


def test_g2o_round_trips_in_memory(tmp_path) -> None:
    problem = load_g2o(io.StringIO(TINY_G2O))
    assert problem.initial.size() == 3 and problem.graph.size() == 4  # 3 edges + gauge prior
    save_g2o(problem.graph, problem.initial, tmp_path / "tiny.g2o")
    again = load_g2o(tmp_path / "tiny.g2o")
    np.testing.assert_allclose(poses_xyt(again.initial), poses_xyt(problem.initial), atol=1e-6)
    np.testing.assert_allclose(
        again.graph.error(again.initial), problem.graph.error(problem.initial)
    )


@pytest.mark.parametrize("name", ["intel", "M3500"])
def test_g2o_pose_graphs_of_the_data_directory_load_and_solve(data_dir, name: str) -> None:
    path = data_dir / "pose_graphs" / f"{name}.g2o.gz"
    if not path.is_file():
        pytest.skip(f"{path} missing: set GPC_DATA_DIR")
    assert not is_3d_g2o(path)
    problem = load_g2o(path)
    result = solve_lm(problem)
    assert result.chi2 < result.initial_chi2
    bare = gtsam.LevenbergMarquardtOptimizer(problem.graph, problem.initial).optimize()
    assert result.chi2 == pytest.approx(2 * problem.graph.error(bare), rel=1e-6)


def test_gnc_rejects_a_planted_false_loop_closure_that_lm_absorbs(
    two_agent_square: Scenario, noisy_odometry: np.ndarray
) -> None:
    """Same factors in batch: GNC weighs a false inter-agent factor to zero, keeps inliers."""
    graph = FleetGraph(GraphConfig(robust_kernel="none"))
    for agent_id, truth in two_agent_square.truth.items():
        graph.add_agent(agent_id, truth[0])
    rng = np.random.default_rng(3)
    feed(graph, two_agent_square, odom_sigmas=noisy_odometry, range_sigma_m=0.1, rng=rng)
    problem = graph.batch_problem()
    false = gtsam.BetweenFactorPose2(
        pose_key(0, 3),
        pose_key(1, 20),
        gtsam.Pose2(3.0, -2.0, 1.0),
        gtsam.noiseModel.Diagonal.Sigmas(np.array([0.05, 0.05, 0.02])),
    )
    planted = BatchProblem(
        graph=problem.graph.clone(), initial=problem.initial, known_inliers=problem.known_inliers
    )
    planted.graph.add(false)
    gnc = solve_gnc(planted)
    assert gnc.weights is not None and gnc.weights[-1] < 0.01
    assert min(gnc.weights[i] for i in problem.known_inliers) == 1.0
    lm_clean, lm_planted = solve_lm(problem), solve_lm(planted)
    truth_error = gnc.chi2 - 2 * planted.graph.at(planted.graph.size() - 1).error(gnc.values)
    assert truth_error == pytest.approx(lm_clean.chi2, rel=1e-3)
    assert lm_planted.chi2 > 10 * lm_clean.chi2
