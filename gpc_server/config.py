"""The one typed config tree: sections sim, graph, model, server, eval.

Sources, highest priority first: keyword arguments, `GPC_` environment variables (nested with
`__`, e.g. `GPC_SIM__AGENTS=8`, `GPC_GRAPH__PRIOR_SIGMA_XY_M=0.05`), an optional YAML file
(`GPC_CONFIG=path.yaml` or `load_config(yaml_path=...)`), then the defaults below.
`gpc config dump` prints the effective tree; every result folder carries a copy.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    YamlConfigSettingsSource,
)

from api.errors import InputError
from api.schemas import Lidar2DParams, Lidar3DParams, OdometryNoise, ScanOdometryNoise
from frontend_model.config import ModelConfig
from gpc_server.frontend.settings import FrontEndSettings
from graph.config import GraphConfig

WorldKind = Literal["indoor", "outdoor", "mixed"]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class SimConfig(_Section):
    """The fleet simulator (a dataset named `sim`). Default noise levels follow real hardware.

    - 2D lidar range sigma 0.025 m (`lidar2d.range_sigma_m`): Hokuyo UTM-30LX datasheet, +-30 mm
      at 0.1-10 m; SICK LMS1xx +-30 mm typical. 1 % dropouts.
    - 3D lidar range sigma 0.03 m: Velodyne VLP-16 datasheet, +-3 cm typical.
    - Wheel odometry (`odometry_noise`): 5 % of speed and turn rate plus a 0.02 rad/s turn-rate
      floor per 0.1 s step; heading drift dominates and dead reckoning ends a few percent of the
      distance travelled off, as differential-drive odometry does (Borenstein & Feng, UMBmark,
      1996). `gpc replay RUN --method dead-reckoning --json` measures it on any run.
    - UWB range sigma 0.133 m (`range_sigma_m`): the std measured on the MURP UWB log in the
      data directory (`murp_uwb/SOURCE.md`), in line with 0.10-0.14 m for DW1000 modules.
    - Radio RSSI: log-distance path loss at -40 dBm at 1 m, exponent 2.0, 3.4 dB per wall
      (Seidel & Rappaport 1992, plasterboard), 4 dB log-normal shadowing, -100 dBm floor.
    """

    world: WorldKind = "indoor"
    agents: int = Field(6, gt=0, le=1000)
    steps: int = Field(500, gt=0)
    dt_s: float = Field(0.1, gt=0)
    seed: int = 0
    sensor: Literal["lidar2d", "lidar3d", "radio"] = "lidar2d"
    scan_every: int = Field(1, gt=0, description="a scan in every n-th packet")
    scan_dtype: Literal["float32", "float16"] = "float32"
    known_start: Literal["all", "first", "none"] = Field(
        "all", description="which agents register their start pose (eq. 4 assumes all)"
    )
    # what the agents that register a start pose declare for it (`AgentSpec.start_sigma_*`):
    # the simulator's starts are its truth, exact; 1 mm and 1 mrad say so and keep the prior
    # well-conditioned. The graph's default (`graph.prior_sigma_*`, 1 cm and 10 mrad, for a
    # start measured by hand) let a known-start fleet turn about its starts, which its UWB
    # ranges then did: 3001 / 3002 (lidar2d, 6 agents, 600 steps, known_start=all) read gpc's
    # RMSE 0.0124 / 0.0122 m with 10 mrad and 0.0057 / 0.0085 m with 1 mrad (session 25)
    # None (`sim:...,start_sigma_xy_m=none`): the agents declare nothing, as for a start measured
    # by hand, and the server's `graph.prior_sigma_*` applies; the packets are the same
    start_sigma_xy_m: float | None = Field(0.001, gt=0)
    start_sigma_theta_rad: float | None = Field(0.001, gt=0)
    speed_mps: float = Field(0.5, gt=0)
    max_turn_rate_radps: float = Field(0.8, gt=0)
    odometry_noise: OdometryNoise = OdometryNoise()
    # what the lidar2d agents declare for their scan odometry (`fusion.odometry_source`
    # scan-icp): per packet, the random walk that matches its error over 3 s (30 packets).
    # `python -m gpc_server.lidar_odometry sim2d WORLD` (seeds 3, 4) reads 0.80 / 1.16 / 0.79 mm
    # and 0.175 / 0.065 / 0.126 mrad there (indoor / outdoor / mixed), against 4.2-6.2 mm and
    # 0.37-0.96 mrad for one packet: the error hardly grows. 1.5 mm is above all three, 0.1 mrad
    # between them; the Intel laser's (`fusion.scan_odometry_sigma_*`) would be 7x / 40x loose.
    scan_odometry_noise: ScanOdometryNoise = ScanOdometryNoise(
        sigma_xy_m=0.0015, sigma_theta_rad=0.0001
    )
    lidar2d: Lidar2DParams = Lidar2DParams()
    lidar3d: Lidar3DParams = Lidar3DParams()
    lidar_dropout_prob: float = Field(0.01, ge=0, le=1)
    radio_beacons: int = Field(12, gt=0)
    radio_p0_dbm: float = -40.0
    radio_path_loss_exponent: float = 2.0
    radio_wall_attenuation_db: float = 3.4
    radio_shadowing_sigma_db: float = 4.0
    range_sigma_m: float = Field(0.133, gt=0)
    comm_range_m: float = Field(20.0, gt=0)
    threads: int = Field(0, ge=0, description="ray-casting threads, 0 = all cores")

    @field_validator("start_sigma_xy_m", "start_sigma_theta_rad", mode="before")
    @classmethod
    def _none_from_text(cls, value: Any) -> Any:
        """The text "none" (a `sim:` option or an environment variable) declares nothing."""
        if isinstance(value, str) and value.strip().lower() in ("none", "null"):
            return None
        return value


class FusionConfig(_Section):
    """How packets become factors in the graph methods (`gpc_server/methods/graph_method.py`)."""

    sync_window_s: float = Field(
        1.0, gt=0, description="apply a stamp once the newest stamp is this much later"
    )
    batch: Literal["none", "lm", "gnc"] = Field(
        "none", description="final estimate: iSAM2 (none), or a batch LM / GNC solve"
    )
    icp_keyframe_distance_m: float = Field(1.0, gt=0)
    icp_radius_m: float = Field(4.0, gt=0, description="match scans stored this close")
    icp_loop_min_age_s: float = Field(20.0, ge=0, description="intra-agent loops: older scans")
    # 4 since session 22 (2 before): on the 62 lidar development runs of `gpc` (three worlds,
    # `known_start=first`) mean RMSE 0.1403 -> 0.1090 m indoor, 0.1224 -> 0.0951 mixed, 0.1565
    # -> 0.1124 outdoor, the same merges, 7-10 % more ms per packet (docs/frontend.md)
    icp_max_matches_per_scan: int = Field(
        4, ge=0, description="ICP matches of a new scan keyframe against stored ones, at most"
    )
    icp_cov_inflation: float = Field(10.0, ge=1, description="ICP's covariance is optimistic")
    icp_min_sigma_xy_m: float = Field(0.02, gt=0)
    icp_min_sigma_rad: float = Field(0.005, gt=0)
    icp_submap_scans: int = Field(
        0, ge=0, description="loop ICP target: the old scan and this many stored scans each side"
    )
    icp_refresh_every: int = Field(
        0, ge=0, description="re-read stored scans' poses from the graph every N stored scans"
    )
    icp_cross_frame: bool = Field(
        False, description="lidar2d: Scan Context + ICP between scans of unmerged frames"
    )
    icp_cross_max_distance: float = Field(
        0.3, gt=0, description="largest Scan Context distance of a cross-frame candidate"
    )
    icp_cross_min_fitness: float = Field(0.7, gt=0, le=1)
    batch_rejected_loops: bool = Field(
        False, description="the final batch also gets the loops the online gate rejected"
    )
    icp_loop_verify_sigma_m: float | None = Field(
        None,
        gt=0,
        description="a loop back into the map after a stretch on odometry alone this uncertain "
        "(1-sigma, m) needs icp_cross_min_fitness and a consistent second loop (PCM) before the "
        "gate; None: every loop goes straight to the gate",
    )
    false_factor_fraction: float = Field(0.0, ge=0, lt=1, description="robustness tests only")
    false_factor_seed: int = 0
    # scan-icp is the default since session 23: on the 62 lidar development runs and the fresh
    # 24001-24004 it reads lower RMSE in every world and removes 24002's false merges, for about
    # 2-3x the ms per packet (README, docs/frontend.md session 23); `wheel` is the cheap choice
    odometry_source: Literal["wheel", "kiss-icp", "scan-icp"] = Field(
        "scan-icp",
        description="wheel: every agent's wheels; kiss-icp: lidar3d agents take odometry from "
        "their scans; scan-icp: lidar2d agents from scan-to-local-map ICP seeded by the wheels "
        "(the other agents keep their wheels)",
    )
    # scan-icp's per-packet sigmas for an agent that declares none (`AgentSpec.
    # scan_odometry_noise`); the defaults are the Intel log's laser
    # (`python -m gpc_server.lidar_odometry intel` measures a log against its relations, `... sim2d
    # WORLD` the simulator's lidar2d against its truth)
    scan_odometry_sigma_xy_m: float = Field(0.01, gt=0, description="scan-icp, per packet")
    scan_odometry_sigma_theta_rad: float = Field(0.004, gt=0, description="scan-icp, per packet")
    window_s: float | None = Field(
        None, gt=0, description="re-anchor the graph every window (bounded memory); None: never"
    )
    # The known map M of eq. (17): the run's walls (`RunMeta.map_walls_xy_m`) and the radio
    # agents' beacons (`RadioParams.beacon_xy_m`). "radio", the default since session 24: a radio
    # agent's scans are RSSI factors against its beacons, the wall loss counted, once the fleet's
    # world frame is the map's (a registered start pose or known landmarks: a fleet anchored at
    # its first agent has its own frame, in which the beacons are nowhere) and the run carries a
    # wall map (None: the walls are unknown, and an uncounted wall biases every reading through
    # it, docs/frontend.md, session 16). It is what holds a long radio fleet's heading, which the
    # anchor's wheels alone let drift (docs/frontend.md, session 24). "all" adds scan-to-map ICP
    # on lidar2d and makes the map a world reference by itself; true and false read as "all"
    # and "off", as they did when the setting was a bool.
    use_map: Literal["off", "radio", "all"] = Field(
        "radio",
        description="the known map M: off; radio (RSSI factors against the known beacons, when "
        "the run has a wall map and a world frame from start poses or landmarks); all (also "
        "scan-to-map ICP on lidar2d, and the map alone gives a world frame). true/false: all/off",
    )
    map_every_s: float = Field(1.0, gt=0, description="per agent, one map factor this often")
    map_point_spacing_m: float = Field(0.05, gt=0)
    rssi_model_sigma_db: float = Field(
        2.0, ge=0, description="added to shadowing: the wall count at a drifted estimate can be off"
    )
    # A beacon a radio scan did not hear (its reading at or below the receiver's floor_dbm) is a
    # censored reading, not a missing one. "censored" gives it its likelihood P(h + noise <=
    # floor) in the scan's RSSI factor (`graph.factors.unheard_residuals`); "drop" leaves it
    # out, and the heard readings near the floor then read as beacons nearer than they are.
    # Measured on 34 radio fleet runs with the map it is a wash (8 better and 9 worse by more
    # than 0.5 mm; the 30 s mixed dev runs' mean 0.1909 -> 0.1957 m), so "drop" stays the
    # default (docs/frontend.md, session 26).
    rssi_below_floor: Literal["drop", "censored"] = Field(
        "drop",
        description="RSSI factors: beacons a scan did not hear (at or below the floor) are left "
        "out (drop) or enter as censored readings (censored)",
    )
    # Two-way ranging: each agent of a pair ranges the other, and the simulator's d_ij and d_ji
    # (and two-way UWB) carry independent noise. Until session 28 the graph kept the first of a
    # stamp's pair and thinned the second (one range per pair per interval), so half of every
    # pair's range information went unused (`gpc bench placement`: radio mixed 10001's a4, a
    # median sigma of 0.544 m with one, 0.481 m with both). "combine" makes them one range of
    # the inverse-variance mean when they agree within `TWO_WAY_AGREE_SIGMAS` of their
    # difference's sigma, and keeps the first alone when they do not (an outlier is not
    # averaged in). "combine_after_fit", the default since session 28, commits that mean but
    # lets the range-merge fits read the first direction, the sigma their gates were tuned on
    # (`FleetGraph.add_range`'s `fit`), so the merges stay those of "first".
    # Measured on 112 fleet runs against "first" (docs/frontend.md, session 28): the aligned
    # RMSE better on 48, worse on 19, the RMSE better on 42, worse on 26, the same 379 agents
    # merged. One agent's world-frame error passes `FALSE_MERGE_M` (radio indoor 17002's a4,
    # 1.84 -> 2.08 m); after the fleet's alignment it is 0.094 -> 0.086 m off: the anchor's
    # heading. "combine" (session 27): 49 / 21 and 40 / 30, and it changes merges.
    two_way_ranges: Literal["first", "combine", "combine_after_fit"] = Field(
        "combine_after_fit",
        description="a stamp's ranges of one pair in both directions: the first only (first), "
        "one range of their inverse-variance mean when they agree (combine), or that mean as "
        "the factor while the range-merge fits read the first (combine_after_fit)",
    )
    landmark_attach_s: float = Field(
        0.0,
        ge=0,
        description="a landmark sighting within this long after the agent's last sighting "
        "keyframe attaches to it through the odometry between (0: every sighting a keyframe)",
    )
    range_bearing_sigma_range_m: float = Field(0.1, gt=0)
    range_bearing_sigma_bearing_rad: float = Field(0.05, gt=0)
    world_anchor: Literal["auto", "start_poses", "first_agent"] = Field(
        "auto",
        description="what defines the world frame. start_poses: the agents' registered start "
        "poses (a fleet without one has no world frame, and nothing merges into it); "
        "first_agent: the first agent to start, if it registered no start pose, starts at the "
        "world origin, and every world-frame input is read in that frame; auto: first_agent when "
        "the fleet has no world reference at its first packet (no registered start pose, no "
        "known landmarks, use_map not all, frontend.radio_factors off), else start_poses; a "
        "start pose registered after such a first packet is then refused",
    )

    @field_validator("use_map", mode="before")
    @classmethod
    def _use_map_from_bool(cls, value: Any) -> Any:
        """`use_map` was a bool until session 24: true (or "true" from the environment) is
        "all", false "off"."""
        if isinstance(value, bool):
            return "all" if value else "off"
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return "all" if value.lower() == "true" else "off"
        return value


class BaselineConfig(_Section):
    """The paper's eight comparison methods (`gpc_server/methods/baselines/`, sect. 5.2)."""

    seed: int = Field(0, description="seed of the particle filter (SI-LoT)")
    gate_prob: float = Field(0.997, gt=0, lt=1, description="chi-square gate of EKF updates")
    particles: int = Field(200, gt=0, description="SI-LoT: particles per agent")
    shared_particles: int = Field(32, gt=0, description="SI-LoT: particles sent to neighbours")
    outlier_weight: float = Field(0.05, ge=0, lt=1, description="SI-LoT: uniform mixture part")
    window_s: float = Field(3.0, gt=0, description="VIO-UWB-CLSR: fixed lag of the smoother")
    keyframe_every: int = Field(5, gt=0, description="VIO-UWB-CLSR: packets per keyframe")
    consensus_rounds: int = Field(3, gt=0, description="CDC-CL: consensus rounds per stamp")
    nlos_sigma_db: float = Field(6.0, ge=0, description="3DMA-GNSS-DCL: added on NLOS links")
    fix_min_anchors: int = Field(3, ge=3, description="MS/AE-CL: anchors for a fix")
    target_speed_mps: float = Field(1.0, gt=0, description="MAS-RDI: tracked agents' speed bound")
    place_distance_max: float = Field(0.15, gt=0, description="CCM-SLAM: Scan Context accept")


class EvalConfig(_Section):
    """Metrics and `gpc eval` (sect. 5). `alignment` is the default APE policy; both are
    always reported. Episodes are `sim` runs of every world x sensor, seeds 0..runs-1."""

    alignment: Literal["fleet", "per_agent"] = "fleet"
    rpe_delta_m: float = Field(1.0, gt=0)
    worlds: list[WorldKind] = ["indoor", "outdoor", "mixed"]
    sensors: list[Literal["lidar2d", "radio"]] = ["lidar2d", "radio"]
    agents: int = Field(6, gt=0, description="six agents, as in the paper")
    steps: int = Field(300, gt=0, description="packets per agent per episode")
    quick_agents: int = Field(3, gt=0)
    quick_steps: int = Field(60, gt=0)
    frontend_known_start: Literal["all", "first", "none"] = Field(
        "first",
        description="sim.known_start of the front-end experiments (ablation, gestalt-weights): "
        "first = one anchored agent, the others start in unknown frames",
    )
    frontend_steps: int = Field(
        600,
        gt=0,
        description="packets per agent of the front-end experiments (ablation, gestalt-weights):"
        " long enough for unknown-frame agents to meet and merge (300 merged none)",
    )
    baselines: BaselineConfig = BaselineConfig()


class ServerConfig(_Section):
    """The HTTP service (`gpc serve`, docs/service.md): one process, one uvicorn worker.

    `method` picks the estimator of new fleets; left unset, the first registered name of
    `method_preference` (the full GPC pipeline first). A fleet keeps the method it was created
    with across restarts.
    """

    host: str = "127.0.0.1"
    port: int = Field(8000, gt=0, lt=65536)
    store_dir: Path = Field(Path("gpc-store"), description="SQLite store (`gpc serve --data-dir`)")
    method: str | None = None
    method_preference: list[str] = ["gpc", "odom-range-icp", "odom-range", "dead-reckoning"]
    queue_max_packets: int = Field(4096, gt=0, description="per fleet; 429 beyond")
    retry_after_s: int = Field(1, gt=0, description="Retry-After of a 429")
    max_body_bytes: int = Field(4 << 20, gt=0, description="measurement requests; 413 beyond")
    max_batch_bytes: int = Field(256 << 20, gt=0, description="uploaded run logs; 413 beyond")
    max_packets_per_request: int = Field(2000, gt=0)
    reorder_window: int = Field(8, ge=1, description="packets of one agent held for a gap")
    snapshot_every: int = Field(500, gt=0, description="applied events between snapshots")
    sqlite_synchronous: Literal["FULL", "NORMAL"] = Field(
        "FULL", description="FULL survives power loss; NORMAL only process crashes"
    )
    admin_token: SecretStr | None = Field(
        None,
        description="bearer token that creates fleets and runs /v1/batch; unset: `gpc serve` "
        "generates one per start and prints it (GPC_SERVER__ADMIN_TOKEN)",
    )
    snapshot_restore: bool = Field(
        True, description="restart from the estimator snapshot where the method allows it"
    )


def _default_data_dir() -> Path:
    return Path("../shared/data")


class GPCConfig(BaseSettings):
    """Root of the config tree."""

    model_config = SettingsConfigDict(
        env_prefix="GPC_", env_nested_delimiter="__", extra="forbid", yaml_file=None
    )

    data_dir: Path = Field(default_factory=_default_data_dir)
    sim: SimConfig = SimConfig()
    graph: GraphConfig = GraphConfig()
    model: ModelConfig = ModelConfig()
    frontend: FrontEndSettings = FrontEndSettings()  # the front-end's stages (frontend/settings)
    fusion: FusionConfig = FusionConfig()
    server: ServerConfig = ServerConfig()
    eval: EvalConfig = EvalConfig()

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        sources: list[PydanticBaseSettingsSource] = [init_settings, env_settings]
        yaml_path = os.environ.get("GPC_CONFIG")
        if yaml_path:
            sources.append(YamlConfigSettingsSource(settings_cls, yaml_file=yaml_path))
        return tuple(sources)


def load_config(yaml_path: str | Path | None = None, **overrides: Any) -> GPCConfig:
    """Build the effective config: overrides > `GPC_` env > YAML file > defaults."""
    if yaml_path is None:
        return GPCConfig(**overrides)
    path = Path(yaml_path)
    if not path.is_file():
        raise InputError(f"config file {path} does not exist: pass the path of a YAML file")
    if not isinstance(yaml.safe_load(path.read_text()) or {}, dict):
        raise InputError(f"{path}: a config file must be a YAML mapping of sections")
    old = os.environ.get("GPC_CONFIG")
    os.environ["GPC_CONFIG"] = str(path)
    try:
        return GPCConfig(**overrides)
    finally:
        if old is None:
            del os.environ["GPC_CONFIG"]
        else:
            os.environ["GPC_CONFIG"] = old


def dump_config(cfg: GPCConfig) -> str:
    """The effective config as YAML (what `gpc config dump` prints and result folders keep)."""
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
