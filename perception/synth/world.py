"""The procedural urban world: streets, blocks, objects; its drives and its truth BEVs.

``World.generate(config, seed)`` builds, deterministically for (config, seed):
- a street network (``streets.py``) painted into a ground raster (``ground.py``),
- block contents (``blocks.py``): parcels with buildings, lawns, driveways, fences, hedges,
  trees, parked cars, poles and signs,
- one ``SemanticMesh`` of everything (raw SemanticKITTI classes per triangle),
- a top-down truth raster of train ids (``truth``) at ``RASTER_RES`` metres.

World frame: metres, x east, y north, z up, road surface at z = 0, the world is the square
[0, size_m]^2. Velodyne poses from ``drive`` put the sensor 1.73 m above the road.

Truth BEV rule (the project's ``perception.bev`` rule, ``BevConfig.z_max``): a cell takes the
class of the highest thing in its column below the height ceiling (``CEILING_M`` = 1.73 m +
z_max above the road, 2.73 m by default); what lies wholly above it is ignored. So a crown
that hangs below the ceiling shows as vegetation (only the part of the ellipsoid below the
ceiling, which hides the trunk), a higher crown shows its trunk and the ground under it,
buildings show as building, fences as fence, sign panels only where they reach below the
ceiling. Thin things are drawn at least 0.2 m wide. ``truth_bev`` samples the truth raster at twice the grid's resolution and keeps,
per cell, the highest-priority class of its four samples (obstacles over free space) so thin
obstacles never break up.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import cv2
import numpy as np

from perception.bev import BevConfig
from perception.grid import GridSpec
from perception.labels import raw_to_train
from perception.synth.ground import GroundLayers, marking_mesh, paint_ground
from perception.synth.mesh import SemanticMesh
from perception.synth.objects import Footprint, Scene
from perception.synth.raster import RasterFrame, ground_mesh
from perception.synth.streets import RoadNetwork, StreetStyle, generate_network, plan_route

__all__ = ["WorldConfig", "PRESETS", "WORLD_V2_PRESETS", "WORLD_V3_PRESETS", "wander", "World", "SENSOR_HEIGHT_M", "CEILING_M", "RASTER_RES"]

SENSOR_HEIGHT_M = 1.73
CEILING_M = SENSOR_HEIGHT_M + BevConfig().z_max  # the BEV's height ceiling, above the road
RASTER_RES = 0.1

# Priority for the 2x2 pooling in truth_bev: free classes lowest, tall obstacles highest.
_PRIORITY_ORDER = [0, 9, 10, 12, 11, 17, 1, 4, 5, 2, 3, 6, 7, 8, 14, 18, 16, 19, 15, 13]
_RANK = np.zeros(256, np.uint8)
_RANK[_PRIORITY_ORDER] = np.arange(len(_PRIORITY_ORDER), dtype=np.uint8)
_UNRANK = np.array(_PRIORITY_ORDER, np.uint8)

GROUND_ALBEDO = {
    40: (0.28, 0.28, 0.3),
    44: (0.36, 0.35, 0.36),
    48: (0.62, 0.6, 0.57),
    49: (0.5, 0.46, 0.4),
    72: (0.35, 0.5, 0.22),
}


@dataclass(frozen=True)
class WorldConfig:
    """Style of a world. Ranges are (min, max) sampled per street, parcel or object."""

    name: str = "suburb"
    # Streets
    block_m: tuple[float, float] = (90.0, 140.0)
    grid_jitter_m: float = 10.0
    drop_prob: float = 0.25
    curve_prob: float = 0.4
    curve_frac: float = 0.14
    culdesac_prob: float = 0.25
    lane_width_m: tuple[float, float] = (2.9, 3.4)
    four_lane_prob: float = 0.05
    parking_prob: float = 0.25
    parking_width_m: float = 2.3
    sidewalk_prob: float = 0.7
    sidewalk_width_m: tuple[float, float] = (1.4, 2.2)
    verge_prob: float = 0.6
    verge_width_m: tuple[float, float] = (1.0, 3.5)
    corner_radius_m: float = 6.0
    curb_height_m: float = 0.13
    margin_m: float = 45.0
    layout: str = "grid"  # or "organic": oblique junctions (streets.StreetStyle)
    min_junction_deg: float = 35.0
    s_curve_prob: float = 0.0
    # Parcels and buildings
    parcel_width_m: tuple[float, float] = (10.0, 18.0)
    setback_m: tuple[float, float] = (2.5, 7.0)
    building_depth_m: tuple[float, float] = (8.0, 14.0)
    building_width_frac: tuple[float, float] = (0.45, 0.7)
    building_height_m: tuple[float, float] = (4.5, 9.0)
    building_prob: float = 0.8
    attached_prob: float = 0.0
    park_prob: float = 0.1
    wood_prob: float = 0.22
    lot_prob: float = 0.03
    paved_yard_prob: float = 0.1
    parcel_depth_m: float = 45.0  # deeper land is back land
    backland_wood_prob: float = 0.6
    backland_building_prob: float = 0.0
    passage_prob: float = 0.08  # per street: a footpath / alley into the block
    # Vegetation
    yard_tree_density: float = 4.0  # trees per 100 m^2 of open yard
    bush_density: float = 15.0  # bushes per 100 m^2 of open yard
    street_tree_prob: float = 0.7  # share of street sides with a row of trees
    street_tree_spacing_m: tuple[float, float] = (8.0, 14.0)
    tree_height_m: tuple[float, float] = (5.0, 14.0)
    crown_radius_m: tuple[float, float] = (2.0, 4.5)
    conifer_prob: float = 0.2
    # Lowest point of deciduous crowns above the ground: yard, park and wood trees hang low
    # (real BEVs show them as vegetation below the 2.73 m ceiling); street trees keep clearance.
    crown_base_m: tuple[float, float] = (1.0, 2.2)
    street_crown_base_m: tuple[float, float] = (2.2, 3.5)
    wood_crown_base_m: tuple[float, float] = (0.5, 1.8)
    bush_radius_m: tuple[float, float] = (0.6, 1.6)
    bush_height_m: tuple[float, float] = (0.9, 2.4)
    hedge_height_m: tuple[float, float] = (1.2, 2.8)  # many hedges hide what lies behind
    hedge_thickness_m: tuple[float, float] = (0.7, 1.5)
    edge_shrub_density: float = 20.0  # bushes / 100 m^2 along woods', parks', fields' street edge
    field_shrub_density: float = 1.5  # bushes per 100 m^2 of open back land (fields)
    undergrowth_density: float = 12.0  # bushes per 100 m^2 in woods
    front_shrub_density: float = 25.0  # bushes per 100 m^2 of front garden
    side_hedge_share: float = 0.6  # side / back lot lines that are hedges, not fences
    hedge_prob: float = 0.85  # front line of a parcel is a hedge
    front_fence_prob: float = 0.15  # ... or a fence / low wall (else open)
    side_fence_prob: float = 1.0  # side and back lot lines
    # Street furniture and objects
    parked_car_rate: float = 0.5  # occupied share of parking-strip length
    driveway_car_prob: float = 0.5
    truck_share: float = 0.05
    bicycle_rate: float = 0.01  # per metre of sidewalk
    person_rate: float = 0.006  # per metre of sidewalk
    pole_spacing_m: tuple[float, float] = (25.0, 40.0)
    sign_prob: float = 0.6  # per junction arm
    # World v3: roadside vegetation masses, meadows, a drive that wanders in its lane.
    roadside_veg_prob: float = 0.0  # share of street sides lined by a continuous thicket
    roadside_veg_depth_m: tuple[float, float] = (1.5, 4.0)
    roadside_veg_height_m: tuple[float, float] = (1.5, 4.0)
    roadside_veg_gap_prob: float = 0.12  # per 2-6 m piece of the thicket: a gap
    meadow_prob: float = 0.0  # share of parcels left as open meadow (terrain, a few shrubs)
    # World v3.4: fences and guard rails right behind the kerb (blocks.roadside_fences). A field
    # added later must default to "off": synth.json files written before it read its default.
    roadside_fence_prob: float = 0.0  # share of street sides lined by one
    roadside_fence_height_m: tuple[float, float] = (0.7, 1.3)
    roadside_fence_gap_prob: float = 0.1  # per 3-12 m piece: a 2-6 m gap
    wander_m: float = 0.0  # amplitude of the car's slow drift across its lane (metres)

    def street_style(self) -> StreetStyle:
        return StreetStyle(
            block_m=self.block_m, jitter_m=self.grid_jitter_m, drop_prob=self.drop_prob,
            curve_prob=self.curve_prob, curve_frac=self.curve_frac,
            culdesac_prob=self.culdesac_prob, lane_width_m=self.lane_width_m,
            four_lane_prob=self.four_lane_prob, parking_prob=self.parking_prob,
            parking_width_m=self.parking_width_m, sidewalk_prob=self.sidewalk_prob,
            sidewalk_width_m=self.sidewalk_width_m, verge_prob=self.verge_prob,
            verge_width_m=self.verge_width_m, margin_m=self.margin_m, layout=self.layout,
            min_junction_deg=self.min_junction_deg, s_curve_prob=self.s_curve_prob,
        )  # fmt: skip

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, WorldConfig] = {
    # Green, low density: detached houses with lawns, hedges and many trees, curvy streets,
    # cul-de-sacs, woods and parks (like SemanticKITTI sequence 10).
    "suburb": WorldConfig(),
    # Dense grid: continuous rows of tall buildings at the sidewalk, wide sidewalks, parking
    # strips, few trees, many parked cars, poles and signs.
    "downtown": WorldConfig(
        name="downtown", block_m=(70.0, 110.0), grid_jitter_m=3.0, drop_prob=0.08,
        curve_prob=0.08, curve_frac=0.06, culdesac_prob=0.03, lane_width_m=(3.1, 3.6),
        four_lane_prob=0.3, parking_prob=0.7, sidewalk_prob=1.0, sidewalk_width_m=(2.5, 5.0),
        verge_prob=0.05, verge_width_m=(1.0, 2.0), corner_radius_m=4.0, curb_height_m=0.15,
        parcel_width_m=(12.0, 30.0), setback_m=(0.0, 0.6), building_depth_m=(14.0, 30.0),
        building_width_frac=(1.0, 1.0), building_height_m=(10.0, 40.0), building_prob=0.92,
        attached_prob=0.85, park_prob=0.03, wood_prob=0.0, lot_prob=0.05,
        paved_yard_prob=0.8, yard_tree_density=0.15, bush_density=0.05,
        street_tree_prob=0.35, street_tree_spacing_m=(7.0, 12.0), conifer_prob=0.0,
        hedge_prob=0.02, front_fence_prob=0.05, side_fence_prob=0.3, parked_car_rate=0.75,
        undergrowth_density=1.0, side_hedge_share=0.1, front_shrub_density=0.3,
        parcel_depth_m=40.0, backland_wood_prob=0.05, backland_building_prob=0.8,
        passage_prob=0.25,
        driveway_car_prob=0.2, truck_share=0.08, bicycle_rate=0.02, person_rate=0.02,
        pole_spacing_m=(18.0, 30.0), sign_prob=0.9, crown_base_m=(2.0, 4.0),
        bush_radius_m=(0.5, 1.4), bush_height_m=(0.7, 1.8), hedge_height_m=(0.9, 2.0),
        hedge_thickness_m=(0.6, 1.2), edge_shrub_density=2.0, field_shrub_density=0.3,
    ),  # fmt: skip
    # Between the two: row houses and small apartment blocks with front gardens, fences and
    # street trees, a regular but not rigid grid.
    "residential": WorldConfig(
        name="residential", block_m=(80.0, 120.0), grid_jitter_m=6.0, drop_prob=0.15,
        curve_prob=0.2, curve_frac=0.1, culdesac_prob=0.1, lane_width_m=(2.9, 3.3),
        four_lane_prob=0.08, parking_prob=0.45, sidewalk_prob=0.95, sidewalk_width_m=(1.8, 3.0),
        verge_prob=0.35, verge_width_m=(1.0, 2.5), corner_radius_m=5.0, curb_height_m=0.14,
        parcel_width_m=(10.0, 18.0), setback_m=(1.5, 5.0), building_depth_m=(10.0, 16.0),
        building_width_frac=(0.7, 1.0), building_height_m=(6.0, 16.0), building_prob=0.85,
        attached_prob=0.45, park_prob=0.06, wood_prob=0.03, lot_prob=0.06,
        paved_yard_prob=0.15, yard_tree_density=2.5, bush_density=8.0,
        street_tree_prob=0.6, street_tree_spacing_m=(7.0, 12.0), conifer_prob=0.1,
        hedge_prob=0.5, front_fence_prob=0.5, side_fence_prob=1.0, parked_car_rate=0.6,
        undergrowth_density=4.0, side_hedge_share=0.4, front_shrub_density=15.0,
        parcel_depth_m=38.0, backland_wood_prob=0.3, backland_building_prob=0.2,
        passage_prob=0.12,
        driveway_car_prob=0.4, truck_share=0.05, bicycle_rate=0.015, person_rate=0.01,
        pole_spacing_m=(20.0, 35.0), sign_prob=0.7, hedge_height_m=(1.0, 2.4),
        edge_shrub_density=8.0, field_shrub_density=0.8,
    ),  # fmt: skip
    # --- World v3: streets that look like real ones (oblique junctions, bends, narrow roads
    # without parking lanes, thickets at the road edge, meadows, houses near the road) and a
    # drive that is not on the lane's axis. v3.1 (session 9): more woods and fewer meadows in
    # rural, roadside thickets and houses nearer the road in village, narrower streets with
    # attached houses at the kerb and more parked cars in town, tuned with bench/realism.py
    # against the real maps' obstacle share (docs/DATA.md, *World v3.1*); the data sets also
    # turn porous foliage on (imagine synth --porous-foliage). v3.2 (session 10): roadside
    # thickets lower (1.0-2.5 m, the scan sees over them: a wider hull) and deeper (4-10 m) in
    # all three, which raises the obstacle share of the truth in the mask from 38 to 44 %
    # (real 50-53 %; docs/DATA.md, *World v3.2*). v3.3 (session 11): thickets 0.9-2.3 m. With
    # the synthetic scans drawn as the real maps are (0.29 m squares), every realism row is
    # inside the real range or within 5 points of it (docs/DATA.md, *World v3.3*). v3.4
    # (session 12): fences and guard rails right behind the kerb on a third to a half of the
    # street sides; the real sequence has them along most of its roads (docs/DATA.md,
    # *World v3.4*).
    # Country roads: a single narrow carriageway through hedgerows, woods and meadows, with
    # scattered houses and farms.
    "rural": WorldConfig(
        name="rural", layout="organic", block_m=(110.0, 160.0), drop_prob=0.3, curve_prob=0.7,
        curve_frac=0.16, s_curve_prob=0.4, culdesac_prob=0.1, lane_width_m=(1.8, 2.3),
        four_lane_prob=0.0, parking_prob=0.0, sidewalk_prob=0.08, sidewalk_width_m=(1.0, 1.6),
        verge_prob=0.5, verge_width_m=(0.3, 1.5), corner_radius_m=5.0, curb_height_m=0.08,
        parcel_width_m=(14.0, 30.0), setback_m=(2.0, 12.0), building_depth_m=(8.0, 14.0),
        building_height_m=(4.0, 8.0), building_prob=0.5, park_prob=0.03, wood_prob=0.4,
        lot_prob=0.01, paved_yard_prob=0.05, meadow_prob=0.15, backland_wood_prob=0.6,
        street_tree_prob=0.25, hedge_prob=0.6, front_fence_prob=0.2, side_fence_prob=0.6,
        parked_car_rate=0.3, driveway_car_prob=0.5, bicycle_rate=0.002, person_rate=0.002,
        pole_spacing_m=(35.0, 60.0), sign_prob=0.4, roadside_veg_prob=0.85,
        roadside_veg_depth_m=(4.0, 10.0), roadside_veg_height_m=(0.9, 2.3), roadside_fence_prob=0.75,
        wander_m=0.45,
    ),  # fmt: skip
    # Villages and old suburbs: narrow streets meeting at odd angles, houses near the road
    # behind hedges and front gardens, few sidewalks, cars in driveways.
    "village": WorldConfig(
        name="village", layout="organic", block_m=(80.0, 120.0), drop_prob=0.2, curve_prob=0.5,
        curve_frac=0.12, s_curve_prob=0.25, culdesac_prob=0.15, lane_width_m=(2.0, 2.5),
        four_lane_prob=0.0, parking_prob=0.05, sidewalk_prob=0.45, sidewalk_width_m=(1.2, 2.0),
        verge_prob=0.4, verge_width_m=(0.5, 2.0), corner_radius_m=5.0, curb_height_m=0.1,
        parcel_width_m=(11.0, 20.0), setback_m=(0.0, 3.0), building_height_m=(5.0, 10.0),
        building_prob=0.85, attached_prob=0.15, park_prob=0.05, wood_prob=0.25, meadow_prob=0.05,
        hedge_prob=0.7, street_tree_prob=0.4, parked_car_rate=0.4, driveway_car_prob=0.5,
        roadside_veg_prob=0.85, roadside_veg_depth_m=(4.0, 10.0),
        roadside_veg_height_m=(0.9, 2.3), roadside_fence_prob=0.7, wander_m=0.4,
    ),  # fmt: skip
    # Small towns: denser, two-lane streets with sidewalks, some parking, a few thickets.
    "town": WorldConfig(
        name="town", layout="organic", block_m=(70.0, 100.0), drop_prob=0.15, curve_prob=0.35,
        curve_frac=0.1, s_curve_prob=0.2, culdesac_prob=0.1, lane_width_m=(2.2, 2.7),
        four_lane_prob=0.0, parking_prob=0.35, sidewalk_prob=0.6, sidewalk_width_m=(1.2, 1.8),
        verge_prob=0.1, verge_width_m=(0.5, 2.0), corner_radius_m=5.0, curb_height_m=0.13,
        parcel_width_m=(10.0, 18.0), setback_m=(0.0, 2.0), building_height_m=(6.0, 15.0),
        building_prob=0.9, attached_prob=0.7, park_prob=0.05, wood_prob=0.05, meadow_prob=0.03,
        hedge_prob=0.8, street_tree_prob=0.5, parked_car_rate=0.8, roadside_veg_prob=0.7,
        roadside_veg_depth_m=(4.0, 10.0), roadside_veg_height_m=(0.9, 2.3), roadside_fence_prob=0.6,
        wander_m=0.35,
    ),  # fmt: skip
}
WORLD_V2_PRESETS: tuple[str, ...] = ("suburb", "downtown", "residential")
WORLD_V3_PRESETS: tuple[str, ...] = ("rural", "village", "town")


@dataclass
class World:
    """A generated world. ``ground`` (n, n) raw ground classes, ``raised`` (n, n) bool (on top
    of the curb), ``truth`` (n, n) train ids top-down, all on ``frame`` (RASTER_RES m)."""

    mesh: SemanticMesh
    config: WorldConfig
    seed: int
    size_m: float
    frame: RasterFrame
    network: RoadNetwork
    ground: np.ndarray
    raised: np.ndarray
    truth: np.ndarray
    footprints: list[Footprint] = field(default_factory=list)
    stats: dict = field(default_factory=dict)

    # -- generation ---------------------------------------------------------------------------
    @staticmethod
    def generate(config: WorldConfig | str, seed: int, size_m: float = 500.0) -> World:
        """Build the world for (config, seed); ``size_m`` is the side of the square world."""
        from perception.synth.blocks import fill_blocks, street_furniture

        if isinstance(config, str):
            if config not in PRESETS:
                raise ValueError(f"unknown world preset {config!r}; known: {sorted(PRESETS)}")
            config = PRESETS[config]
        if size_m < 2 * config.margin_m + 80:
            raise ValueError(f"size_m={size_m} too small for margin {config.margin_m} m")
        t0 = time.perf_counter()
        rng = np.random.default_rng([int(seed), _name_key(config.name)])
        frame = RasterFrame(float(size_m), RASTER_RES)
        net = generate_network(config.street_style(), rng, float(size_m))
        layers = paint_ground(net, frame, config.corner_radius_m, config.parking_width_m)
        scene = Scene(frame, rng)
        fill_blocks(net, layers, scene, config, rng)
        street_furniture(net, layers, scene, config, rng)
        t1 = time.perf_counter()
        ground_m = ground_mesh(layers.ground, layers.raised, frame, config.curb_height_m,
                               GROUND_ALBEDO, rng=rng)  # fmt: skip
        mesh = SemanticMesh.concat([ground_m, marking_mesh(net, rng, float(size_m))] + scene.meshes)
        truth = paint_truth(layers, scene.footprints, frame, config.curb_height_m)
        t2 = time.perf_counter()
        stats = {
            "n_triangles": mesh.n_triangles,
            "n_ground_triangles": ground_m.n_triangles,
            "seconds_layout": round(t1 - t0, 3),
            "seconds_mesh_truth": round(t2 - t1, 3),
            "objects": dict(scene.counts),
            "n_edges": len(net.edges),
            "n_dead_ends": len(net.bulbs),
        }
        return World(mesh, config, int(seed), float(size_m), frame, net, layers.ground,
                     layers.raised, truth, scene.footprints, stats)  # fmt: skip

    # -- driving ------------------------------------------------------------------------------
    def drive(self, n_frames: int, rng: np.random.Generator | int, speed_mps: float = 10.0,
              dt: float = 0.1) -> np.ndarray:  # fmt: skip
        """(n_frames, 4, 4) float64 velodyne poses (world <- velodyne) of a drive through the
        streets at ``speed_mps``, one every ``dt`` seconds: x forward, y left, z up, origin
        ``SENSOR_HEIGHT_M`` above the road; right-hand traffic; U-turns at dead ends."""
        if n_frames < 1:
            raise ValueError(f"n_frames must be >= 1, got {n_frames}")
        if speed_mps <= 0 or dt <= 0:
            raise ValueError(f"speed_mps and dt must be > 0, got {speed_mps}, {dt}")
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(int(rng))
        step = speed_mps * dt
        path = plan_route(self.network, gen, (n_frames - 1) * step + 5.0, self.config.corner_radius_m)
        if self.config.wander_m > 0:
            path = wander(path, gen, self.config.wander_m)
        s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
        t = np.arange(n_frames) * step + 2.0
        x = np.interp(t, s, path[:, 0])
        y = np.interp(t, s, path[:, 1])
        # Heading from a centred difference over +-1 m of path.
        xa, ya = np.interp(t - 1.0, s, path[:, 0]), np.interp(t - 1.0, s, path[:, 1])
        xb, yb = np.interp(t + 1.0, s, path[:, 0]), np.interp(t + 1.0, s, path[:, 1])
        yaw = np.arctan2(yb - ya, xb - xa)
        poses = np.zeros((n_frames, 4, 4))
        c, sn = np.cos(yaw), np.sin(yaw)
        poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -sn, sn, c
        poses[:, 2, 2] = 1.0
        poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3] = x, y, SENSOR_HEIGHT_M
        poses[:, 3, 3] = 1.0
        return poses

    # -- truth --------------------------------------------------------------------------------
    def truth_bev(self, velo_pose: np.ndarray, grid: GridSpec) -> np.ndarray:
        """(grid.rows, grid.cols) uint8 train ids of the complete world around the velodyne
        pose (world <- velodyne, (4, 4)); 0 outside the world. See the module doc for the
        top-down rule."""
        pose = np.asarray(velo_pose, np.float64)
        if pose.shape != (4, 4):
            raise ValueError(f"velo_pose must be (4, 4), got {pose.shape}")
        k = 2
        h, w = grid.rows * k, grid.cols * k
        r = grid.resolution / k
        # Oversampled cell (col c, row q) centre in velodyne metres, then world, then raster px.
        ax = np.array([[r, 0.0, grid.x_min + 0.5 * r], [0.0, -r, grid.y_max - 0.5 * r]])
        rot, tr = pose[:2, :2], pose[:2, 3]
        world = np.vstack([rot @ ax[:, :2], rot @ ax[:, 2] + tr])  # columns: dc, dq, offset
        fr = self.frame
        to_px = np.array([[1.0 / fr.res, 0.0], [0.0, -1.0 / fr.res]])
        px_off = np.array([-0.5, fr.size_m / fr.res - 0.5])
        m = np.zeros((2, 3))
        m[:, 0] = to_px @ world[0]
        m[:, 1] = to_px @ world[1]
        m[:, 2] = to_px @ world[2] + px_off
        fine = cv2.warpAffine(self.truth, m, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)  # fmt: skip
        ranks = _RANK[fine].reshape(grid.rows, k, grid.cols, k).max(axis=(1, 3))
        return _UNRANK[ranks]

    def on_road(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bool: which world points lie on road (class road, lane markings included)."""
        return self.frame.lookup(self.ground, x, y) == 40


def wander(path: np.ndarray, rng: np.random.Generator, amplitude_m: float,
           wavelength_m: tuple[float, float] = (40.0, 160.0)) -> np.ndarray:  # fmt: skip
    """The dense drive ``path`` (M, 2) metres shifted sideways by a slow random drift of at most
    ``amplitude_m``: three sinusoids of random wavelength and phase along the arc length, so
    the car is seldom on the lane's axis and its heading turns a little against the road's."""
    d = np.gradient(path, axis=0)
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    left = np.column_stack([-d[:, 1], d[:, 0]])
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
    lam = rng.uniform(*wavelength_m, 3)
    phase = rng.uniform(0.0, 2 * np.pi, 3)
    w = rng.uniform(0.5, 1.0, 3)
    off = (w[:, None] * np.sin(2 * np.pi * s[None, :] / lam[:, None] + phase[:, None])).sum(0)
    off *= amplitude_m / w.sum()
    return path + left * off[:, None]


def _name_key(name: str) -> int:
    return int.from_bytes(name.encode()[:8].ljust(8, b"\0"), "little") & 0x7FFFFFFF


def paint_truth(layers: GroundLayers, footprints: list[Footprint], frame: RasterFrame,
                curb_m: float) -> np.ndarray:  # fmt: skip
    """Top-down train-id raster: ground classes, then footprints from low to high tops (each
    clipped to ``CEILING_M``; footprints wholly above it are skipped)."""
    truth = raw_to_train(layers.ground.astype(np.int64)).astype(np.uint8)
    order = sorted(
        (fp for fp in footprints if fp.z0 < CEILING_M), key=lambda fp: min(fp.z1, CEILING_M)
    )
    for fp in order:
        tid = int(raw_to_train(np.array([fp.raw]))[0])
        if fp.kind == "poly":
            frame.fill_polygon(truth, fp.xy, tid)
        elif fp.kind == "disc":
            frame.fill_disc(truth, fp.xy[0], fp.size, tid)
        elif fp.kind == "crown":
            frame.fill_polygon(truth, fp.clipped(CEILING_M), tid)
        elif fp.kind == "line":
            frame.draw_polyline(truth, fp.xy, tid, fp.size)
        else:  # pragma: no cover - internal
            raise ValueError(f"unknown footprint kind {fp.kind!r}")
    return truth


def with_overrides(config: WorldConfig, **kw: Any) -> WorldConfig:
    """A copy of ``config`` with some fields replaced (validated by name)."""
    return replace(config, **kw)
