"""Real-data slices through the HTTP service (a real uvicorn on 127.0.0.1, the public client)
end exactly where `gpc replay` of the same slice ends (issue 7)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from api.client import GPCClient
from api.server import ServerProcess
from gpc_server.config import GPCConfig
from gpc_server.datasets import load_dataset
from gpc_server.replay import replay
from gpc_server.runlog import RunLog

SLICES = {
    # 3 s of MRCLAM Dataset 6: 5 robots, odometry, landmark and robot-to-robot range-bearings
    "mrclam:6,duration=3": "odom-range",
    # the first 60 pose indices of TIERS: 4 robots, odometry and UWB ranges
    "cora:tiers,count=60": "odom-range",
}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    proc = ServerProcess(tmp_path_factory.mktemp("store"), env={"GPC_SERVER__METHOD": "odom-range"})
    proc.start()
    yield proc
    proc.stop()


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SLICES))
def test_real_slice_over_http_equals_replay(
    server: ServerProcess, data_cfg: GPCConfig, name: str
) -> None:
    run: RunLog = load_dataset(name, data_cfg)
    method = SLICES[name]
    assert len(run.packets) > 50
    expected = replay(run, method, data_cfg).result.estimates
    with GPCClient(server.url, admin_token=server.admin_token) as client:
        fleet = client.create_fleet(method=method, meta=run.header.meta.model_dump(mode="json"))
        client.register_agents(fleet.fleet_id, run.header.agents)
        acks = client.post_packets(fleet.fleet_id, run.packets, batch_size=200)
        assert sum(a.accepted for a in acks) == len(run.packets)
        client.wait_idle(fleet.fleet_id)
        assert set(expected) == set(run.agents)
        for agent, traj in expected.items():
            got = client.trajectory(fleet.fleet_id, agent)
            np.testing.assert_array_equal(got.stamps_s, traj.stamps_s)
            np.testing.assert_allclose(np.asarray(got.xyt), traj.xyt, rtol=0, atol=1e-9)
            assert got.frame == traj.frame
